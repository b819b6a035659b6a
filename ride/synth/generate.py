"""Synthetic sequences: a seeded world, a route through it, moving objects, a degraded map,
rendered query frames with sensor effects and ground-truth depth, written as a TUM RGB-D
folder plus ``map.ply`` and ``synth.json``.

Everything is a function of (seed, config): the same pair gives byte-identical images, depth
and map. ``synth.json`` records the generator version and every config value.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

import ride
from ride.data.sequence import Camera, SequenceWriter
from ride.errors import ConfigError
from ride.geometry import invert_pose, make_K
from ride.hints import unknown_name_error
from ride.render.gaussians import GaussianMap
from ride.render.ply import write_ply
from ride.render.renderer import RenderConfig, render
from ride.synth.degrade import DegradeConfig, DegradedMap, degrade_map
from ride.synth.movers import MoverConfig, MovingObject, place_movers
from ride.synth.route import ROUTE_STYLES, Route, RouteConfig, make_route
from ride.synth.sensor import SensorConfig, apply_sensor, exposure_gain
from ride.synth.world import World, WorldConfig, build_world, gaussians_from_surfaces, stream

log = logging.getLogger(__name__)

GENERATOR_VERSION = "1"  # bump whenever the same (seed, config) would give different output
_OBJECT_LAMPS = np.array([[0.8, 0.5, 2.5], [-0.6, -0.9, 2.2]])  # object-frame lamps for baked shading


@dataclass(frozen=True, slots=True, kw_only=True)
class SynthConfig:
    n_frames: int = 200
    width: int = 640
    height: int = 480
    fps: float = 15.0
    n_gaussians: int = 300_000  # static world size (the map differs by holes and floaters)
    focal_px_at_640: float = 525.0  # focal length at 640 px width, scaled with the image
    depth_alpha_min: float = 0.5  # ground-truth depth is 0 where the render's alpha is below
    depth_scale: float = 5000.0  # PNG value per metre (TUM)
    world: WorldConfig = field(default_factory=WorldConfig)
    route: RouteConfig = field(default_factory=RouteConfig)
    movers: MoverConfig = field(default_factory=MoverConfig)
    degrade: DegradeConfig = field(default_factory=DegradeConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self) -> None:
        if self.n_frames < 1:
            raise ConfigError(f"synth.n_frames must be ≥ 1, got {self.n_frames}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ConfigError(f"synth image size must be 16-4096 px, got {self.width}x{self.height}")
        if not 10.0 <= self.fps <= 30.0:
            raise ConfigError(f"synth.fps must be in [10, 30] Hz, got {self.fps}")
        if self.n_gaussians < 1000:
            raise ConfigError(f"synth.n_gaussians must be ≥ 1000, got {self.n_gaussians}")
        if self.focal_px_at_640 <= 0 or not 0 < self.depth_alpha_min < 1 or self.depth_scale <= 0:
            raise ConfigError("synth: focal_px_at_640 > 0, depth_alpha_min in (0, 1), depth_scale > 0")

    @property
    def K(self) -> np.ndarray:
        """Intrinsics [3, 3] for width × height: square pixels, principal point at the centre."""
        f = self.focal_px_at_640 * self.width / 640.0
        return make_K(f, f, (self.width - 1) / 2.0, (self.height - 1) / 2.0)


def config_from_dict(d: dict, cls: type = SynthConfig):
    """Rebuild a (nested) frozen config from its ``asdict`` / JSON form, e.g. ``synth.json``'s
    "config". Unknown keys are rejected with a did-you-mean hint; missing keys take defaults."""
    if not isinstance(d, dict):
        raise ConfigError(f"{cls.__name__}: expected a mapping, got {type(d).__name__}")
    names = [f.name for f in fields(cls)]
    for key in d:
        if key not in names:
            raise unknown_name_error(f"{cls.__name__} key", key, names)
    defaults = cls()
    kw = {}
    for key, value in d.items():
        default = getattr(defaults, key)
        if is_dataclass(default):
            kw[key] = config_from_dict(value, type(default))
        elif isinstance(default, tuple):
            kw[key] = tuple(value)
        else:
            kw[key] = value
    return cls(**kw)


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything a sequence is rendered from."""

    seed: int
    config: SynthConfig
    world: World
    route: Route
    movers: tuple[MovingObject, ...]
    degraded: DegradedMap
    exposure_phase_rad: float

    def gaussians_at(self, t_s: float) -> GaussianMap:
        """The full world at time t_s: static Gaussians plus the moving objects' (not the map)."""
        if not self.movers:
            return self.world.gaussians
        return GaussianMap.concat([self.world.gaussians] + [m.gaussians_at(t_s) for m in self.movers])


@dataclass(frozen=True, slots=True)
class FrameRender:
    rgb: np.ndarray  # [H, W, 3] uint8, with sensor effects
    rgb_clean: np.ndarray  # [H, W, 3] float32 in [0, 1], the plain render
    depth: np.ndarray  # [H, W] float32 m, ground truth, 0 where alpha < depth_alpha_min
    alpha: np.ndarray  # [H, W] float32


def _slice_route(r: Route, n: int) -> Route:
    return Route(r.timestamps_s[:n], r.T_wc[:n], r.s_m[:n], r.direction, r.mean_speed_mps)


def build_scene(seed: int, config: SynthConfig | None = None) -> Scene:
    """World, route, moving objects and degraded map of ``seed`` (no rendering)."""
    cfg = config or SynthConfig()
    world = build_world(seed, n_gaussians=cfg.n_gaussians, config=cfg.world)
    # Moving objects are checked against a route of at least check_horizon_s, so routes up to
    # that long share the same objects; the route itself is a prefix of the checked one.
    n_check = max(cfg.n_frames, math.ceil(cfg.movers.check_horizon_s * cfg.fps))
    long_route = make_route(world.layout, n_check, cfg.fps, stream(seed, "route"), cfg.route)

    def build(surfaces, spacing_m):
        return gaussians_from_surfaces(surfaces, spacing_m, _OBJECT_LAMPS, cfg.world, stream(seed, "surfels", 1))

    movers = place_movers(stream(seed, "movers"), world.layout, long_route, world.spacing_m, build, cfg.movers)
    degraded = degrade_map(world.gaussians, world.layout, stream(seed, "degrade"), cfg.degrade)
    phase = float(stream(seed, "sensor").uniform(0, 2 * math.pi))
    log.info(
        "scene seed=%d: %d moving objects, map %d Gaussians (%d dropped, %d floaters)",
        seed,
        len(movers),
        len(degraded.gmap),
        degraded.n_dropped,
        degraded.n_floaters,
    )
    return Scene(int(seed), cfg, world, _slice_route(long_route, cfg.n_frames), tuple(movers), degraded, phase)


def render_frame(scene: Scene, k: int, *, sensor: bool = True) -> FrameRender:
    """Render frame k of the scene's route from the full world (static + moving objects)."""
    cfg = scene.config
    t = float(scene.route.timestamps_s[k])
    out = render(scene.gaussians_at(t), invert_pose(scene.route.T_wc[k]), cfg.K, cfg.width, cfg.height)
    depth = np.where(out.alpha >= cfg.depth_alpha_min, out.depth, 0.0).astype(np.float32)
    rgb = np.clip(np.round(out.rgb * 255.0), 0, 255).astype(np.uint8)
    if sensor:
        rng = stream(scene.seed, "sensor", k)
        rgb = apply_sensor(out.rgb, exposure_gain(t, scene.exposure_phase_rad, rng, cfg.sensor), rng, cfg.sensor)
    return FrameRender(rgb, out.rgb, depth, out.alpha)


def metadata(scene: Scene) -> dict:
    """What ``synth.json`` holds: enough to regenerate the folder and to evaluate on it."""
    cfg, w, d = scene.config, scene.world, scene.degraded
    return {
        "generator": "ride.synth",
        "generator_version": GENERATOR_VERSION,
        "ride_version": ride.__version__,
        "seed": scene.seed,
        "config": asdict(cfg),
        "render_config": asdict(RenderConfig()),
        "world_gaussians": len(w.gaussians),
        "map_gaussians": len(d.gmap),
        "spacing_m": w.spacing_m,
        "room_m": list(w.layout.room_m),
        "furniture": [o.to_json() for o in w.layout.obstacles],
        "posters": list(w.layout.posters),
        "moving_objects": [m.to_json() for m in scene.movers],
        "degradation": {
            "holes": [h.to_json() for h in d.holes],
            "n_kept": d.n_kept,
            "n_dropped": d.n_dropped,
            "n_floaters": d.n_floaters,
            "colour_gain": d.colour_gain.tolist(),
            "colour_offset": d.colour_offset.tolist(),
        },
        "route": {
            "direction": scene.route.direction,
            "mean_speed_mps": scene.route.mean_speed_mps,
            "duration_s": float(scene.route.timestamps_s[-1]),
        },
        "exposure_phase_rad": scene.exposure_phase_rad,
        "camera": {"K": cfg.K.tolist(), "width": cfg.width, "height": cfg.height},
        "files": {"map": "map.ply", "rgb": "rgb.txt", "depth": "depth.txt", "poses": "groundtruth.txt"},
    }


def write_sequence(scene: Scene, out_dir: str | Path, *, progress: bool = True) -> Path:
    """Render the scene's route and write the TUM folder, ``map.ply`` and ``synth.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = scene.config
    K = cfg.K
    cam = Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), cfg.width, cfg.height, cfg.depth_scale)
    writer = SequenceWriter(out, cam, comment=f"ride synth seed {scene.seed} (generator {GENERATOR_VERSION})")
    for k in tqdm(range(cfg.n_frames), desc=f"synth seed {scene.seed}", disable=not progress, unit="frame"):
        fr = render_frame(scene, k)
        writer.add(float(scene.route.timestamps_s[k]), fr.rgb, fr.depth, scene.route.T_wc[k])
    writer.close()
    write_ply(out / "map.ply", scene.degraded.gmap)
    (out / "synth.json").write_text(json.dumps(metadata(scene), indent=2) + "\n")
    return out


def generate_sequence(
    seed: int,
    out_dir: str | Path,
    *,
    n_frames: int = 200,
    width: int = 640,
    height: int = 480,
    fps: float = 15.0,
    n_gaussians: int = 300_000,
    route: str = "robot",
    focal_px_at_640: float = 525.0,
    progress: bool = True,
) -> Path:
    """Generate the synthetic sequence of ``seed`` into ``out_dir`` and return its path.

    out_dir gets a TUM RGB-D sequence (rgb/ with sensor effects, depth/ ground truth from the
    full world incl. moving objects, groundtruth.txt camera-to-world, camera.json), ``map.ply``
    (the degraded static map) and ``synth.json`` (version, seed, config, counts, objects).
    ``route``: how the camera is carried (``ride.synth.route.ROUTE_STYLES``: robot, head).
    ``focal_px_at_640``: the focal length in pixels at 640 px width (scaled with ``width``).
    """
    if route not in ROUTE_STYLES:
        raise ConfigError(f"unknown route style {route!r}; one of {sorted(ROUTE_STYLES)}")
    cfg = SynthConfig(
        n_frames=n_frames,
        width=width,
        height=height,
        fps=fps,
        n_gaussians=n_gaussians,
        route=ROUTE_STYLES[route],
        focal_px_at_640=focal_px_at_640,
    )
    return write_sequence(build_scene(seed, cfg), out_dir, progress=progress)
