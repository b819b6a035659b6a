"""Timed poses: one pose track per source, the TF tree of a log, and matching them to image stamps.

Matching (``PoseMatching``): an image at time t takes, with ``method="interpolate"`` (default),
the pose interpolated between the two poses around it (translation linear, rotation slerp) when
they are at most ``max_gap_s`` apart; otherwise, and always with ``method="nearest"``, the
nearest pose when it is within ``max_dt_s``. A frame with neither has no pose and is reported and
skipped. Time is the message header stamp in integer nanoseconds throughout; a pose at exactly
the image's stamp is returned unchanged (no slerp rounding). TF chains are composed per edge at
the image's stamp, each dynamic edge matched by the same rule (as tf2 interpolates each edge).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ride.errors import ConfigError, InvalidInputError
from ride.geometry import invert_pose, make_pose

MATCH_METHODS = ("interpolate", "nearest")


@dataclass(frozen=True, slots=True, kw_only=True)
class PoseMatching:
    method: str = "interpolate"  # interpolate | nearest
    max_dt_s: float = 0.02  # nearest pose: at most this far from the image stamp (TUM's association uses 20 ms)
    max_gap_s: float = 0.2  # interpolation: the two poses around the stamp at most this far apart

    def __post_init__(self) -> None:
        if self.method not in MATCH_METHODS:
            raise ConfigError(f"pose matching method must be one of {MATCH_METHODS}, got {self.method!r}")
        if not self.max_dt_s >= 0 or not self.max_gap_s >= 0:
            raise ConfigError(f"max_dt_s and max_gap_s must be ≥ 0, got {self.max_dt_s}, {self.max_gap_s}")


@dataclass(slots=True)
class PoseTrack:
    """Poses T_parent_child [N, 4, 4] of one frame over time (sorted, unique stamps)."""

    stamps_ns: np.ndarray  # [N] int64
    T: np.ndarray  # [N, 4, 4] float64

    @classmethod
    def from_samples(cls, samples: list[tuple[int, np.ndarray]]) -> PoseTrack:
        if not samples:
            raise InvalidInputError("pose track has no samples")
        by_t = dict(samples)  # a repeated stamp keeps its last pose
        t = np.array(sorted(by_t), np.int64)
        return cls(t, np.stack([by_t[int(s)] for s in t]))

    def at(self, t_ns: int, matching: PoseMatching) -> tuple[np.ndarray | None, str]:
        """(T [4, 4] at ``t_ns`` or None, how it was matched or why not)."""
        s = self.stamps_ns
        i = int(np.searchsorted(s, t_ns))
        if i < len(s) and s[i] == t_ns:
            return self.T[i], "exact"
        if matching.method == "interpolate" and 0 < i < len(s):
            t0, t1 = int(s[i - 1]), int(s[i])
            if (t1 - t0) * 1e-9 <= matching.max_gap_s:
                return interpolate_pose(self.T[i - 1], self.T[i], (t_ns - t0) / (t1 - t0)), "interpolated"
        cand = [j for j in (i - 1, i) if 0 <= j < len(s)]
        j = min(cand, key=lambda j: abs(int(s[j]) - t_ns))
        dt = abs(int(s[j]) - t_ns) * 1e-9
        if dt <= matching.max_dt_s:
            return self.T[j], "nearest"
        return None, f"nearest pose {dt * 1e3:.1f} ms away (tolerance {matching.max_dt_s * 1e3:.1f} ms)"


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, a: float) -> np.ndarray:
    """(1 − a)·T0 + a·T1 on SE(3) as tf2 does: translation linear, rotation slerp."""
    r = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    rel = (r[0].inv() * r[1]).as_rotvec()
    R = (r[0] * Rotation.from_rotvec(a * rel)).as_matrix()
    return make_pose(R, (1 - a) * T0[:3, 3] + a * T1[:3, 3])


@dataclass(slots=True)
class _Edge:
    parent: str
    static: bool
    T: np.ndarray | None = None  # static: T_parent_child
    samples: list[tuple[int, np.ndarray]] = field(default_factory=list)
    track: PoseTrack | None = None


class TfTree:
    """Transforms of ``/tf`` and ``/tf_static``: each child frame has one parent (tf2's rule)."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}

    def add(self, parent: str, child: str, t_ns: int, T_parent_child: np.ndarray, *, static: bool) -> None:
        parent, child = parent.strip("/"), child.strip("/")
        e = self._edges.get(child)
        if e is None:
            e = self._edges[child] = _Edge(parent, static)
        elif e.parent != parent:
            raise InvalidInputError(f"TF frame {child!r} has two parents, {e.parent!r} and {parent!r} (tf2 allows one)")
        if static:
            e.static, e.T = True, T_parent_child
        else:
            e.samples.append((int(t_ns), T_parent_child))
            e.track = None

    @property
    def frames(self) -> list[str]:
        return sorted(set(self._edges) | {e.parent for e in self._edges.values()})

    def describe(self) -> str:
        """Parent → child edges, one per line (for error messages)."""
        rows = [
            f"{e.parent} → {c} ({'static' if e.static else f'{len(e.samples)} transforms'})"
            for c, e in sorted(self._edges.items())
        ]
        return "\n".join(rows) if rows else "(no transforms)"

    def _chain(self, frame: str) -> list[str]:
        """``frame`` and its ancestors up to the root."""
        out = [frame]
        while out[-1] in self._edges:
            out.append(self._edges[out[-1]].parent)
            if len(out) > 256:
                raise InvalidInputError(f"TF tree has a cycle through {frame!r}")
        return out

    def root(self, frame: str) -> str:
        return self._chain(frame)[-1]

    def has_dynamic_edge(self, ancestor: str, frame: str) -> bool:
        """Whether the chain ``frame`` → ``ancestor`` has a non-static edge (a localization, not only extrinsics)."""
        chain = self._chain(frame)
        if ancestor not in chain:
            return False
        return any(not self._edges[f].static for f in chain[: chain.index(ancestor)])

    def can_transform(self, target: str, source: str) -> bool:
        return bool(set(self._chain(target.strip("/"))) & set(self._chain(source.strip("/"))))

    def lookup(self, target: str, source: str, t_ns: int, matching: PoseMatching) -> tuple[np.ndarray | None, str]:
        """(T_target_source [4, 4] at ``t_ns`` or None, why not), the chain through the common ancestor."""
        target, source = target.strip("/"), source.strip("/")
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            raise InvalidInputError(
                f"TF has no chain between {target!r} and {source!r}; its transforms:\n{self.describe()}"
            )
        T_common_source, why = self._to_ancestor(up_s[: up_s.index(common)], t_ns, matching)
        if T_common_source is None:
            return None, why
        T_common_target, why = self._to_ancestor(up_t[: up_t.index(common)], t_ns, matching)
        if T_common_target is None:
            return None, why
        return invert_pose(T_common_target) @ T_common_source, "ok"

    def _to_ancestor(self, frames: list[str], t_ns: int, matching: PoseMatching) -> tuple[np.ndarray | None, str]:
        T = np.eye(4)
        for f in frames:  # from the frame up: T_ancestor_frame = … T_grandparent_parent · T_parent_frame
            e = self._edges[f]
            if e.static:
                T_e = e.T
            else:
                if e.track is None:
                    e.track = PoseTrack.from_samples(e.samples)
                T_e, why = e.track.at(t_ns, matching)
                if T_e is None:
                    return None, f"TF {e.parent} → {f}: {why}"
            T = T_e @ T
        return T, "ok"
