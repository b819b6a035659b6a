"""A route's session state and its snapshot bytes (ARCHITECTURE.md §5).

``SessionState`` holds everything carried from frame t−1 to t and nothing else; ``to_bytes`` is a
versioned, pickle-free snapshot (npz of the arrays plus a JSON header) that also names what
produced it (``StateIdentity``: calibrator, prior, matcher and map hashes), so that a runtime with
other weights or another map refuses to continue it (``Runtime.check_state``).
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass

import numpy as np

from ride.calibrate.calibrator import CalibratorStateArrays
from ride.errors import InvalidInputError
from ride.prior.base import PriorState
from ride.reloc.anchors import Anchors
from ride.runtime.identity import StateIdentity

STATE_FORMAT = "ride.session_state"
STATE_VERSION = 3  # 2: the header names what produced the state (identity); 3: tracked anchors
READS_VERSIONS = (2, 3)  # a version-2 state continues with nothing tracked (the next frame relocalizes)
_HEADER_FIELDS = ("map_id", "width", "height", "frame_index", "last_timestamp_ns", "identity")
_TRACK_ARRAYS = ("track_gray",) + tuple(f"{n}_{a}" for n in ("track", "map") for a in ("uv", "z", "score", "p_w"))


@dataclass(frozen=True, slots=True)
class SessionState:
    """Everything a route carries from one frame to the next (ARCHITECTURE.md §5)."""

    map_id: str | None  # None only on a runtime without maps (frames bring anchors)
    K: np.ndarray  # [3, 3] intrinsics of the session's frames
    width: int
    height: int
    identity: StateIdentity  # what produced this state (Runtime.identity.for_session)
    frame_index: int = 0  # frames processed so far
    last_timestamp_ns: int | None = None
    T_cw_last: np.ndarray | None = None  # [4, 4] last refined world → camera
    prev_image: np.ndarray | None = None  # [h, w, 3] uint8 previous frame at the working size (flow)
    prior_state: PriorState | None = None
    calibrator: CalibratorStateArrays | None = None
    # between relocalizations (ride.reloc.tracking): the last frame at full size as the tracker
    # reads it, its anchors (tracked into the next frame), frames since the last relocalization
    # and how many anchors that one gave
    track_gray: np.ndarray | None = None  # [H, W] uint8
    track_points: Anchors | None = None  # the points tracked into the next frame (pixels in track_gray)
    map_points: Anchors | None = None  # the last relocalization's anchors, warped into tracked frames
    since_reloc: int = 0
    reloc_points: int = 0  # points the last relocalization gave the tracker

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays this state holds (what a replica keeps per session)."""
        n = self.K.nbytes + (0 if self.T_cw_last is None else self.T_cw_last.nbytes)
        n += 0 if self.prev_image is None else self.prev_image.nbytes
        n += 0 if self.prior_state is None else sum(a.nbytes for a in self.prior_state.tensors.values())
        n += 0 if self.track_gray is None else self.track_gray.nbytes
        for a in (self.track_points, self.map_points):
            n += 0 if a is None else a.uv.nbytes + a.z.nbytes + a.score.nbytes + a.p_w.nbytes
        return n + (0 if self.calibrator is None else self.calibrator.nbytes)

    def to_bytes(self) -> bytes:
        """Versioned, pickle-free snapshot: npz of the arrays plus a JSON header with the identity."""
        header = {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "map_id": self.map_id,
            "width": self.width,
            "height": self.height,
            "frame_index": self.frame_index,
            "last_timestamp_ns": self.last_timestamp_ns,
            "identity": self.identity.to_dict(),
            "since_reloc": self.since_reloc,
            "reloc_points": self.reloc_points,
        }
        arrays: dict[str, np.ndarray] = {"header": np.frombuffer(json.dumps(header).encode(), np.uint8), "K": self.K}
        if self.T_cw_last is not None:
            arrays["T_cw_last"] = self.T_cw_last
        if self.prev_image is not None:
            arrays["prev_image"] = self.prev_image
        if self.prior_state is not None:
            arrays["prior_state"] = np.frombuffer(self.prior_state.to_bytes(), np.uint8)
        if self.calibrator is not None:
            arrays["calibrator"] = np.frombuffer(self.calibrator.to_bytes(), np.uint8)
        if self.track_gray is not None and self.track_points is not None and self.map_points is not None:
            arrays["track_gray"] = self.track_gray
            for name, a in (("track", self.track_points), ("map", self.map_points)):
                arrays |= {f"{name}_uv": a.uv, f"{name}_z": a.z, f"{name}_score": a.score, f"{name}_p_w": a.p_w}
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> SessionState:
        """Inverse of ``to_bytes``; InvalidInputError naming the problem for anything else. Whether
        this runtime may continue the state is ``Runtime.check_state``'s question."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise InvalidInputError(f"session state bytes cannot be decoded ({e})") from None
        try:
            header = json.loads(arrays.pop("header").tobytes().decode())
        except (KeyError, ValueError, UnicodeDecodeError):
            raise InvalidInputError("session state bytes have no valid header") from None
        if not isinstance(header, dict) or header.get("format") != STATE_FORMAT:
            got = header.get("format") if isinstance(header, dict) else type(header).__name__
            raise InvalidInputError(f"not a RIDE session state (format {got!r})")
        version = header.get("version")
        if isinstance(version, int) and not isinstance(version, bool) and version < min(READS_VERSIONS):
            raise InvalidInputError(
                f"session state version {version} comes from an older RIDE that did not record "
                f"which weights and map produced it; this runtime reads versions "
                f"{', '.join(map(str, READS_VERSIONS))}: start a new session"
            )
        if version not in READS_VERSIONS or isinstance(version, bool):
            raise InvalidInputError(
                f"session state version {version!r} is not supported (this runtime reads versions "
                f"{', '.join(map(str, READS_VERSIONS))})"
            )
        if "K" not in arrays or not set(_HEADER_FIELDS) <= set(header):
            raise InvalidInputError(f"session state bytes lack K or a header field (need {list(_HEADER_FIELDS)})")
        _check_header_types(header)
        prior = arrays.get("prior_state")
        calib = arrays.get("calibrator")
        gray, track, points = _track_arrays(arrays, header)
        return cls(
            map_id=header["map_id"],
            K=arrays["K"],
            width=header["width"],
            height=header["height"],
            identity=StateIdentity.from_dict(header["identity"]),
            frame_index=header["frame_index"],
            last_timestamp_ns=header["last_timestamp_ns"],
            T_cw_last=arrays.get("T_cw_last"),
            prev_image=arrays.get("prev_image"),
            prior_state=None if prior is None else PriorState.from_bytes(prior.tobytes()),
            calibrator=None if calib is None else CalibratorStateArrays.from_bytes(calib.tobytes()),
            track_gray=gray,
            track_points=track,
            map_points=points,
            since_reloc=header.get("since_reloc", 0),
            reloc_points=header.get("reloc_points", 0),
        )


def _track_arrays(arrays: dict, header: dict) -> tuple[np.ndarray | None, Anchors | None, Anchors | None]:
    """The tracker's part of a snapshot, checked against the header's frame size; all None when
    absent (a version-2 state, or nothing tracked)."""
    present = [k for k in _TRACK_ARRAYS if k in arrays]
    if not present:
        return None, None, None
    if len(present) != len(_TRACK_ARRAYS):
        raise InvalidInputError(f"session state has {present} but not all of {list(_TRACK_ARRAYS)}")
    gray = arrays["track_gray"]
    if gray.dtype != np.uint8 or gray.shape != (header["height"], header["width"]):
        raise InvalidInputError(
            f"session state track_gray is {gray.dtype} {gray.shape}, the frames are "
            f"{header['height']}x{header['width']} uint8"
        )
    sets = []
    for name in ("track", "map"):
        uv, z, score, p_w = (arrays[f"{name}_{a}"] for a in ("uv", "z", "score", "p_w"))
        m = z.shape[0] if z.ndim == 1 else -1
        if m > 4096 or z.shape != (m,) or uv.shape != (m, 2) or score.shape != (m,) or p_w.shape != (m, 3):
            raise InvalidInputError(
                f"session state {name} points disagree in shape (at most 4096): uv {uv.shape}, z {z.shape}, "
                f"score {score.shape}, p_w {p_w.shape}"
            )
        arrs = [np.asarray(a, np.float32) for a in (uv, z, score, p_w)]
        if not all(np.all(np.isfinite(a)) for a in arrs):
            raise InvalidInputError(f"session state {name} points are not finite")
        sets.append(Anchors(uv=arrs[0], z=arrs[1], score=arrs[2], p_w=arrs[3]))
    return gray, sets[0], sets[1]


def _check_header_types(header: dict) -> None:
    def is_int(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    bad = [
        k
        for k, ok in (
            ("map_id", header["map_id"] is None or isinstance(header["map_id"], str)),
            ("width", is_int(header["width"])),
            ("height", is_int(header["height"])),
            ("frame_index", is_int(header["frame_index"]) and header["frame_index"] >= 0),
            ("last_timestamp_ns", header["last_timestamp_ns"] is None or is_int(header["last_timestamp_ns"])),
            ("since_reloc", is_int(header.get("since_reloc", 0)) and 0 <= header.get("since_reloc", 0) < 2**31),
            ("reloc_points", is_int(header.get("reloc_points", 0)) and 0 <= header.get("reloc_points", 0) <= 4096),
        )
        if not ok
    ]
    if bad:
        raise InvalidInputError("session state header has invalid " + ", ".join(f"{k}={header.get(k)!r}" for k in bad))
