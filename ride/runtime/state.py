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
from ride.robot.camera import CameraModel
from ride.runtime.identity import StateIdentity
from ride.validation import validate_frame_size, validate_timestamp_ns

STATE_FORMAT = "ride.session_state"
STATE_VERSION = 4  # 2: the header names what produced the state (identity); 3: tracked anchors; 4: lens distortion
READS_VERSIONS = (2, 3, 4)  # a version-2 state continues with nothing tracked (the next frame relocalizes)
_HEADER_FIELDS = ("map_id", "width", "height", "frame_index", "last_timestamp_ns", "identity")
_TRACK_ARRAYS = ("track_gray",) + tuple(f"{n}_{a}" for n in ("track", "map") for a in ("uv", "z", "score", "p_w"))
# the members a snapshot may hold; anything else is refused before it is inflated
_MEMBERS = frozenset(
    {"header", "K", "distortion", "T_cw_last", "prev_image", "prior_state", "calibrator", *_TRACK_ARRAYS}
)
MAX_HEADER_BYTES = 64 * 1024
# Beyond the full-size grey frame the tracker keeps (width × height bytes), a state holds the
# working-size previous image, the prior's and the calibrator's states and at most 2 × 4096
# points: a few MB. A snapshot declaring more is refused before anything is inflated.
STATE_SLACK_BYTES = 32 * 2**20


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
    # lens distortion of the frames (ride.robot.camera, CameraInfo's names): "" and None = none;
    # with it every frame is undistorted to K before the step, and results are in that camera
    distortion_model: str = ""
    distortion: np.ndarray | None = None  # [n] coefficients in distortion_model's order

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
            "distortion_model": self.distortion_model,
        }
        arrays: dict[str, np.ndarray] = {"header": np.frombuffer(json.dumps(header).encode(), np.uint8), "K": self.K}
        if self.distortion is not None:
            arrays["distortion"] = self.distortion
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
        header, arrays = _read_bounded(data)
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
            **_distortion(arrays, header),
        )


def _read_bounded(data: bytes) -> tuple[object, dict[str, np.ndarray]]:
    """(header, arrays) of snapshot bytes, every size checked before anything is inflated: only
    known members, a header of at most MAX_HEADER_BYTES, the frame size from it within the limits
    of ``ride.validation``, and each member's declared array (npy header: dtype, shape) within its
    own declared size and all of them within width × height + STATE_SLACK_BYTES. A forged body
    cannot make this allocate more than that bound."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = {i.filename: i for i in zf.infolist()}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise InvalidInputError(f"session state bytes cannot be decoded ({e})") from None
    names = {n.removesuffix(".npy"): n for n in infos}
    unknown = sorted(n for n in names if n not in _MEMBERS or not names[n].endswith(".npy"))
    if unknown:
        shown = ", ".join(repr(n[:40]) for n in unknown[:5])
        raise InvalidInputError(f"session state bytes hold unknown members ({shown}); known: {sorted(_MEMBERS)}")
    if "header" not in names or infos[names["header"]].file_size > MAX_HEADER_BYTES:
        raise InvalidInputError(f"session state bytes have no header of at most {MAX_HEADER_BYTES} bytes")
    try:
        raw = _load_member(zf, infos[names["header"]], MAX_HEADER_BYTES)
        header = json.loads(raw.tobytes().decode())
    except (ValueError, UnicodeDecodeError, zipfile.BadZipFile, OSError, EOFError):
        raise InvalidInputError("session state bytes have no valid header") from None
    if not isinstance(header, dict):
        return header, {}
    w, h = header.get("width"), header.get("height")
    validate_frame_size(w, h, "session state")
    budget = w * h + STATE_SLACK_BYTES
    declared = sum(infos[n].file_size for n in names.values())
    if declared > budget:
        raise InvalidInputError(
            f"session state bytes declare {declared} bytes of arrays; a {w}x{h} session holds at most {budget}"
        )
    arrays: dict[str, np.ndarray] = {}
    try:
        for member, name in names.items():
            if member != "header":
                arrays[member] = _load_member(zf, infos[name], infos[name].file_size)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise InvalidInputError(f"session state bytes cannot be decoded ({e})") from None
    return header, arrays


def _load_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, limit: int) -> np.ndarray:
    """One npy member, its declared dtype and shape checked against ``limit`` bytes before the
    array is allocated (a header claiming 2^40 elements is refused, not attempted)."""
    with zf.open(info) as f:
        major, _ = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(f, max_header_size=10_000)
        if dtype.hasobject:
            raise ValueError(f"member {info.filename!r} holds Python objects")
        if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize > limit or any(d < 0 for d in shape):
            raise ValueError(f"member {info.filename!r} declares {dtype} {shape}, over its {limit} bytes")
    with zf.open(info) as f:
        return np.lib.format.read_array(f, allow_pickle=False)


def _distortion(arrays: dict, header: dict) -> dict:
    """The lens distortion fields of a snapshot, checked as CameraInfo's (ride.robot.camera)."""
    model, D = header.get("distortion_model", ""), arrays.get("distortion")
    if not isinstance(model, str) or len(model) > 32:
        raise InvalidInputError(f"session state header has invalid distortion_model={str(model)[:40]!r}")
    if D is None:
        return {"distortion_model": "", "distortion": None}
    if D.ndim != 1 or D.dtype != np.float64 or len(D) > 16:
        raise InvalidInputError(f"session state distortion is {D.dtype} {D.shape}, not float64 [n ≤ 16]")
    CameraModel(K=arrays["K"], D=D, distortion_model=model, width=header["width"], height=header["height"])
    return {"distortion_model": model, "distortion": D}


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
            (
                "map_id",
                header["map_id"] is None or (isinstance(header["map_id"], str) and len(header["map_id"]) <= 256),
            ),
            ("width", is_int(header["width"])),
            ("height", is_int(header["height"])),
            ("frame_index", is_int(header["frame_index"]) and 0 <= header["frame_index"] < 2**63),
            ("last_timestamp_ns", header["last_timestamp_ns"] is None or _is_int64(header["last_timestamp_ns"])),
            ("since_reloc", is_int(header.get("since_reloc", 0)) and 0 <= header.get("since_reloc", 0) < 2**31),
            ("reloc_points", is_int(header.get("reloc_points", 0)) and 0 <= header.get("reloc_points", 0) <= 4096),
        )
        if not ok
    ]
    if bad:
        shown = ", ".join(f"{k}={str(header.get(k))[:40]!r}" for k in bad)
        raise InvalidInputError("session state header has invalid " + shown)


def _is_int64(v) -> bool:
    try:
        validate_timestamp_ns(v)
    except InvalidInputError:
        return False
    return True
