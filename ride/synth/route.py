"""A smooth, robot-like camera route around the room's loop.

The camera moves along the loop (a centripetal Catmull-Rom spline, so position and heading are
smooth) at a walking speed that varies slowly, at a height of about 1-1.6 m, pitched slightly
down. It mostly looks along the direction of travel, with a slow sinusoidal look-around whose
yaw rate is limited. The loop keeps ``LayoutConfig.clearance_m`` from walls and furniture, and a
closed room means every view sees textured content.

Time is integrated on a fixed 10 ms grid, so the path does not depend on the frame rate and a
shorter route is a prefix of a longer one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ride.errors import ConfigError
from ride.geometry import axis_angle_to_rotmat, invert_pose, look_at, make_pose
from ride.synth.layout import Layout

INTEGRATION_STEP_S = 0.01


@dataclass(frozen=True, slots=True, kw_only=True)
class RouteConfig:
    speed_mps: tuple[float, float] = (0.4, 0.75)  # range of the mean speed
    speed_variation: float = 0.2  # ± fraction of the mean, slow sinusoid
    speed_bounds_mps: tuple[float, float] = (0.32, 0.95)
    speed_period_s: tuple[float, float] = (6.0, 12.0)
    height_m: tuple[float, float] = (1.05, 1.55)
    bob_m: float = 0.008  # vertical bob amplitude at bob_hz
    bob_hz: float = 1.6
    pitch_deg: tuple[float, float] = (-14.0, -4.0)  # negative looks down
    pitch_wobble_deg: float = 2.0
    roll_wobble_deg: float = 0.8
    look_around_deg: tuple[float, float] = (12.0, 32.0)  # yaw offset amplitude from the heading
    look_period_s: tuple[float, float] = (7.0, 14.0)
    yaw_rate_max_dps: float = 60.0

    def __post_init__(self) -> None:
        lo, hi = self.speed_bounds_mps
        if not (0 < lo <= self.speed_mps[0] <= self.speed_mps[1] <= hi):
            raise ConfigError(
                f"route speeds need 0 < bound_lo ≤ speed range ≤ bound_hi, got "
                f"{self.speed_mps} within {self.speed_bounds_mps}"
            )
        if not 0 <= self.speed_variation < 1:
            raise ConfigError(f"route.speed_variation must be in [0, 1), got {self.speed_variation}")
        if not (0.3 <= self.height_m[0] <= self.height_m[1] <= 2.0):
            raise ConfigError(f"route.height_m must lie in [0.3, 2] m, got {self.height_m}")
        if not (-60 <= self.pitch_deg[0] <= self.pitch_deg[1] <= 30):
            raise ConfigError(f"route.pitch_deg must lie in [-60, 30], got {self.pitch_deg}")
        if self.yaw_rate_max_dps <= 0 or min(self.speed_period_s + self.look_period_s) <= 0:
            raise ConfigError("route.yaw_rate_max_dps and periods must be > 0")


# Route styles (``ride synth --route``): how the camera is carried. ``robot`` (the default, the
# training and validation worlds) rolls at a walking pace and looks around slowly; ``head`` is a
# head-mounted camera on a walking person: faster (1.0-1.4 m/s), a stronger gait bob, wider and
# quicker looks around (yaw rate up to 120 °/s), more pitch and roll wobble.
ROUTE_STYLES: dict[str, RouteConfig] = {
    "robot": RouteConfig(),
    "head": RouteConfig(
        speed_mps=(1.0, 1.4),
        speed_variation=0.15,
        speed_bounds_mps=(0.8, 1.7),
        speed_period_s=(4.0, 8.0),
        height_m=(1.5, 1.75),
        bob_m=0.025,
        bob_hz=1.9,
        pitch_deg=(-18.0, -2.0),
        pitch_wobble_deg=5.0,
        roll_wobble_deg=2.5,
        look_around_deg=(25.0, 50.0),
        look_period_s=(3.0, 6.0),
        yaw_rate_max_dps=120.0,
    ),
}


@dataclass(frozen=True, eq=False)
class Route:
    """Camera poses at frame times."""

    timestamps_s: np.ndarray  # [F] seconds from the route start
    T_wc: np.ndarray  # [F, 4, 4] camera-to-world
    s_m: np.ndarray  # [F] arc length along the loop (m, unwrapped)
    direction: int  # +1: counter-clockwise along the loop, −1: clockwise
    mean_speed_mps: float

    @property
    def positions(self) -> np.ndarray:
        """Camera centres [F, 3] (m)."""
        return self.T_wc[:, :3, 3]


class LoopPath:
    """Arc-length parametrisation of a closed polyline [M, 2]."""

    def __init__(self, loop_xy: np.ndarray):
        closed = np.vstack([loop_xy, loop_xy[:1]])
        self.xy = closed
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        self.length_m = float(self.s[-1])

    def point(self, s_m: np.ndarray) -> np.ndarray:
        """Points [N, 2] at arc lengths s_m [N] (any real value; the loop wraps)."""
        q = np.mod(s_m, self.length_m)
        return np.stack([np.interp(q, self.s, self.xy[:, 0]), np.interp(q, self.s, self.xy[:, 1])], 1)

    def heading(self, s_m: np.ndarray, direction: int) -> np.ndarray:
        """Heading angle [N] (rad, about +z) of travel at s_m in ``direction``."""
        d = self.point(s_m + 0.05 * direction) - self.point(s_m - 0.05 * direction)
        return np.arctan2(d[:, 1], d[:, 0])


def _speed_profile(rng: np.random.Generator, cfg: RouteConfig, t: np.ndarray) -> tuple[np.ndarray, float]:
    v0 = rng.uniform(*cfg.speed_mps)
    period, phase = rng.uniform(*cfg.speed_period_s), rng.uniform(0, 2 * math.pi)
    v = v0 * (1.0 + cfg.speed_variation * np.sin(2 * math.pi * t / period + phase))
    return np.clip(v, *cfg.speed_bounds_mps), float(v0)


def _limit_rate(yaw: np.ndarray, max_step: float) -> np.ndarray:
    """Follow the unwrapped yaw [T] with at most ``max_step`` rad per step."""
    out = np.empty_like(yaw)
    out[0] = yaw[0]
    for k in range(1, len(yaw)):
        out[k] = out[k - 1] + np.clip(yaw[k] - out[k - 1], -max_step, max_step)
    return out


def _sines(rng: np.random.Generator, t: np.ndarray, amp: float, period: float) -> np.ndarray:
    """A smooth zero-mean wobble: two incommensurate sinusoids with seeded phases."""
    p1, p2 = rng.uniform(0, 2 * math.pi, 2)
    return amp * (0.75 * np.sin(2 * math.pi * t / period + p1) + 0.25 * np.sin(2 * math.pi * t / (0.43 * period) + p2))


def camera_pose(eye: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """T_wc [4, 4] of an OpenCV camera at eye [3] looking along (yaw, pitch), rolled about its axis."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    T_cw = look_at(eye, eye + f)
    T_cw = make_pose(axis_angle_to_rotmat([0.0, 0.0, roll]), np.zeros(3)) @ T_cw
    return invert_pose(T_cw)


def make_route(
    layout: Layout, n_frames: int, fps: float, rng: np.random.Generator, cfg: RouteConfig | None = None
) -> Route:
    """``n_frames`` camera poses at ``fps`` Hz along the layout's loop, starting at a seeded place."""
    cfg = cfg or RouteConfig()
    if n_frames < 1 or not 1.0 <= fps <= 120.0:
        raise ConfigError(f"route needs n_frames ≥ 1 and fps in [1, 120], got {n_frames}, {fps}")
    path = LoopPath(layout.loop_xy)
    s0, direction = rng.uniform(0, path.length_m), int(rng.choice([-1, 1]))
    h0, pitch0 = rng.uniform(*cfg.height_m), math.radians(rng.uniform(*cfg.pitch_deg))
    amp, look_T = math.radians(rng.uniform(*cfg.look_around_deg)), rng.uniform(*cfg.look_period_s)
    t_frames = np.arange(n_frames) / fps
    t = np.arange(0.0, t_frames[-1] + 2 * INTEGRATION_STEP_S, INTEGRATION_STEP_S)
    v, v0 = _speed_profile(rng, cfg, t)
    s = s0 + direction * np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * INTEGRATION_STEP_S)])
    yaw = np.unwrap(path.heading(s, direction)) + _sines(rng, t, amp, look_T)
    yaw = _limit_rate(yaw, math.radians(cfg.yaw_rate_max_dps) * INTEGRATION_STEP_S)
    pitch = pitch0 + _sines(rng, t, math.radians(cfg.pitch_wobble_deg), 5.0)
    roll = _sines(rng, t, math.radians(cfg.roll_wobble_deg), 4.0)
    bob_phase = rng.uniform(0, 2 * math.pi)
    s_f = np.interp(t_frames, t, s)
    xy = path.point(s_f)
    z = h0 + cfg.bob_m * np.sin(2 * math.pi * cfg.bob_hz * t_frames + bob_phase)
    yaw_f, pitch_f, roll_f = (np.interp(t_frames, t, a) for a in (yaw, pitch, roll))
    T_wc = np.stack(
        [camera_pose(np.array([xy[k, 0], xy[k, 1], z[k]]), yaw_f[k], pitch_f[k], roll_f[k]) for k in range(n_frames)]
    )
    return Route(t_frames, T_wc, s_f, direction, v0)
