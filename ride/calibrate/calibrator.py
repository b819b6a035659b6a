"""The learned calibrator served with onnxruntime: ``CalibratorRuntime(model_dir).step(...)``.

``model_dir`` holds what ``export.calibrator`` writes: ``calibrator.onnx`` (one causal step of
``models.calibrator.RideCalibrator`` with the recurrent state as explicit inputs and outputs)
and ``manifest.json`` (format version, working size, every input/output with shape and dtype,
the sha256 of the graph, the checkpoint it came from and the parity measured at export time).
This module is core: numpy and onnxruntime only, never torch (ARCHITECTURE.md §2).

The graph's contract, batch 1, H×W the working size, M = max_anchors (``INPUT_NAMES`` order):

    image [1, 3, H, W] f32 in [0, 1]   prior [1, 1, H, W] f32 P_t > 0   floor_mask [1, 1, H, W] bool
    uv [1, M, 2] f32 px   z [1, M] f32 m   pad [1, M] bool (True = padding slot)
    flow_backward [1, 2, H, W] f32 px   flow_confidence [1, 1, H, W] f32   flow_in_bounds [1, 1, H, W] bool
    state_alpha_global [1] f32   state_initialised [1] bool   state_g_prev [1, 16] f32
    state_hidden [1, 16, H/8, W/8] f32   state_has_prev [1] bool   state_depth_prev [1, 2, H/8, W/8] f32

Missing flow is zero flow, zero confidence and in_bounds False: Eq. 13 multiplies the warped
history by c_t and the GRU's flow cues are the pooled c_t and m_b, so this is exactly the
torch step's ``flow=None`` (tests/export/test_calibrator_export.py proves it bit for bit).
The session state (``CalibratorStateArrays``) is plain data owned by the caller; one runtime
serves any number of sessions.
"""

from __future__ import annotations

import hashlib
import json
import logging
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ride.errors import ConfigError, InvalidInputError, ModelUnavailableError
from ride.flow import FlowResult
from ride.onnx_session import file_sha256, open_session

log = logging.getLogger(__name__)

MANIFEST_FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
ONNX_NAME = "calibrator.onnx"
STATE_FIELDS = ("alpha_global", "initialised", "g_prev", "hidden", "has_prev", "depth_prev")
INPUT_NAMES = (
    "image",
    "prior",
    "floor_mask",
    "uv",
    "z",
    "pad",
    "flow_backward",
    "flow_confidence",
    "flow_in_bounds",
) + tuple(f"state_{f}" for f in STATE_FIELDS)
OUTPUT_NAMES = (
    "depth",
    "valid",
    "alpha_global",
    "alpha_obs",
    "obs_valid",
    "gain",
    "drift",
    "eta",
    "anchor_valid",
    "delta_sp",
    "delta_tmp",
    "gate",
) + tuple(f"state_out_{f}" for f in STATE_FIELDS)
MANIFEST_KEYS = frozenset(
    {
        "format_version",
        "opset",
        "exporter",
        "versions",
        "working_size",
        "max_anchors",
        "inputs",
        "outputs",
        "checkpoint",
        "onnx_sha256",
        "parity",
    }
)

STATE_FORMAT_VERSION = 2  # 2: depth_prev added (the temporal depth-history cue)
_STATE_MAGIC = b"RIDECST\x00"  # 8 bytes, then u32 version, u32 header length (little endian)
_STATE_PREFIX = struct.Struct("<8sII")
_STATE_DTYPES = {
    "alpha_global": np.dtype("<f4"),
    "initialised": np.dtype(bool),
    "g_prev": np.dtype("<f4"),
    "hidden": np.dtype("<f4"),
    "has_prev": np.dtype(bool),
    "depth_prev": np.dtype("<f4"),
}
_DTYPES = {"float32": np.dtype(np.float32), "bool": np.dtype(bool)}


@dataclass(frozen=True, slots=True)
class CalibratorStateArrays:
    """One session's recurrent state (ARCHITECTURE.md §5), batch 1 as the graph takes it:

    alpha_global [1] f32 nepers (Eq. 9), initialised [1] bool, g_prev [1, Cg] f32 (GAP(F¹_{t−1})),
    hidden [1, C, H/8, W/8] f32 (H_{t−1}, Eq. 13), has_prev [1] bool, depth_prev [1, 2, H/8, W/8] f32
    (D_{t−1} pooled for the depth-history cue, models/state.py). Arrays are read-only copies.
    """

    alpha_global: np.ndarray
    initialised: np.ndarray
    g_prev: np.ndarray
    hidden: np.ndarray
    has_prev: np.ndarray
    depth_prev: np.ndarray

    def __post_init__(self) -> None:
        for f in STATE_FIELDS:
            a = getattr(self, f)
            if not isinstance(a, np.ndarray) or a.dtype != _STATE_DTYPES[f]:
                raise InvalidInputError(
                    f"calibrator state {f} must be a {_STATE_DTYPES[f]} array, got "
                    f"{getattr(a, 'dtype', type(a).__name__)}"
                )
            a = np.array(a, order="C")  # a private copy: the caller's array can change, this cannot
            a.setflags(write=False)
            object.__setattr__(self, f, a)
        shapes = {f: getattr(self, f).shape for f in STATE_FIELDS}
        ok = (
            shapes["alpha_global"] == shapes["initialised"] == shapes["has_prev"] == (1,)
            and len(shapes["g_prev"]) == 2
            and shapes["g_prev"][0] == 1
            and len(shapes["hidden"]) == 4
            and shapes["hidden"][0] == 1
            and shapes["depth_prev"] == (1, 2) + shapes["hidden"][2:]
        )
        if not ok:
            raise InvalidInputError(
                f"calibrator state: expected alpha_global/initialised/has_prev [1], "
                f"g_prev [1, Cg], hidden [1, C, h, w], depth_prev [1, 2, h, w]; got {shapes}"
            )

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays (86,470 at 320×240 with the default sizes)."""
        return sum(getattr(self, f).nbytes for f in STATE_FIELDS)

    def to_bytes(self) -> bytes:
        """Magic, version, a JSON header (name, dtype, shape per field), then the raw arrays."""
        header = json.dumps(
            [[f, getattr(self, f).dtype.str, list(getattr(self, f).shape)] for f in STATE_FIELDS], separators=(",", ":")
        ).encode()
        body = b"".join(getattr(self, f).tobytes() for f in STATE_FIELDS)
        return _STATE_PREFIX.pack(_STATE_MAGIC, STATE_FORMAT_VERSION, len(header)) + header + body

    @classmethod
    def from_bytes(cls, data: bytes) -> CalibratorStateArrays:
        """The exact inverse of ``to_bytes``; InvalidInputError on any other version, layout or length."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise InvalidInputError(f"calibrator state bytes: expected bytes, got {type(data).__name__}")
        data = bytes(data)
        if len(data) < _STATE_PREFIX.size:
            raise InvalidInputError(
                f"calibrator state bytes: need at least {_STATE_PREFIX.size} bytes, got {len(data)}"
            )
        magic, version, n_header = _STATE_PREFIX.unpack_from(data)
        if magic != _STATE_MAGIC:
            raise InvalidInputError(f"calibrator state bytes: bad magic {magic!r}")
        if version != STATE_FORMAT_VERSION:
            raise InvalidInputError(
                f"calibrator state bytes: version {version}, this build reads {STATE_FORMAT_VERSION}"
            )
        start = _STATE_PREFIX.size + n_header
        try:
            header = json.loads(data[_STATE_PREFIX.size : start].decode())
            names = [h[0] for h in header]
            specs = [(np.dtype(h[1]), tuple(int(d) for d in h[2])) for h in header]
        except (ValueError, TypeError, IndexError, KeyError) as e:  # UnicodeDecodeError is a ValueError
            raise InvalidInputError(f"calibrator state bytes: bad header ({e})") from None
        if names != list(STATE_FIELDS) or any(d != _STATE_DTYPES[n] for n, (d, _) in zip(names, specs)):
            raise InvalidInputError(
                f"calibrator state bytes: fields {names} with dtypes "
                f"{[d.str for d, _ in specs]}, expected {list(STATE_FIELDS)}"
            )
        sizes = [d.itemsize * int(np.prod(s)) for d, s in specs]
        if len(data) != start + sum(sizes):
            raise InvalidInputError(
                f"calibrator state bytes: {len(data) - start} payload bytes, header says {sum(sizes)}"
            )
        arrays, off = {}, start
        for name, (dtype, shape), n in zip(names, specs, sizes):
            raw = np.frombuffer(data, np.uint8, n, off)
            if dtype == np.dtype(bool) and (raw > 1).any():
                raise InvalidInputError(f"calibrator state bytes: {name} holds values other than 0/1")
            arrays[name] = raw.view(dtype).reshape(shape)
            off += n
        return cls(**arrays)


@dataclass(frozen=True, slots=True)
class CalibratorResult:
    """One frame's calibrator output at the working size H×W; N = the number of given anchors.

    depth [H, W] f32 m (Eq. 15), 0 where not valid; valid [H, W] bool; eta [N] f32 and
    anchor_valid [N] bool per given anchor (0 / False for anchors beyond max_anchors);
    alpha_global (Eq. 9) and alpha_obs (Eq. 7, 0 unless obs_valid) nepers; gain K_t; drift
    (Eq. 8) nepers; delta_sp, delta_tmp [H, W] f32 nepers (Eq. 10, 14).
    """

    depth: np.ndarray
    valid: np.ndarray
    eta: np.ndarray
    anchor_valid: np.ndarray
    alpha_global: float
    initialised: bool
    alpha_obs: float
    obs_valid: bool
    gain: float
    drift: float
    delta_sp: np.ndarray
    delta_tmp: np.ndarray


def load_manifest(model_dir: str | Path) -> dict[str, Any]:
    """Read and validate ``model_dir/manifest.json`` against ``model_dir/calibrator.onnx``
    (format version, keys, input/output names, working size, sha256). ModelUnavailableError for
    missing files, ConfigError for a manifest that does not describe this graph."""
    model_dir = Path(model_dir)
    path, onnx_path = model_dir / MANIFEST_NAME, model_dir / ONNX_NAME
    for p in (path, onnx_path):
        if not p.is_file():
            raise ModelUnavailableError(f"calibrator model: {p} does not exist (export one with `ride export`)")
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: cannot be read as JSON ({e})") from None
    if not isinstance(m, dict) or m.get("format_version") != MANIFEST_FORMAT_VERSION:
        got = m.get("format_version") if isinstance(m, dict) else type(m).__name__
        raise ConfigError(f"{path}: format_version {got!r}, this build reads {MANIFEST_FORMAT_VERSION}")
    if set(m) != MANIFEST_KEYS:
        raise ConfigError(
            f"{path}: unknown keys {sorted(set(m) - MANIFEST_KEYS)}, missing keys {sorted(MANIFEST_KEYS - set(m))}"
        )
    for key, names in (("inputs", INPUT_NAMES), ("outputs", OUTPUT_NAMES)):
        got = [e.get("name") if isinstance(e, dict) else None for e in m[key]] if isinstance(m[key], list) else None
        if got != list(names):
            raise ConfigError(f"{path}: {key} are {got}, expected {list(names)}")
        for e in m[key]:
            if e.get("dtype") not in _DTYPES or not isinstance(e.get("shape"), list):
                raise ConfigError(f"{path}: {key} entry {e!r} needs a shape list and dtype in {sorted(_DTYPES)}")
    size, n_anchors = m["working_size"], m["max_anchors"]
    if (
        not isinstance(size, dict)
        or set(size) != {"height", "width"}
        or not all(isinstance(v, int) and v > 0 and v % 16 == 0 for v in size.values())
        or not isinstance(n_anchors, int)
        or n_anchors < 1
    ):
        raise ConfigError(
            f"{path}: working_size must be {{height, width}} multiples of 16 and max_anchors an "
            f"int >= 1; got {size!r}, {n_anchors!r}"
        )
    digest = file_sha256(onnx_path)
    if digest != m["onnx_sha256"]:
        raise ConfigError(
            f"{path}: onnx_sha256 {str(m['onnx_sha256'])[:12]}… does not match {onnx_path} "
            f"(sha256 {digest[:12]}…); the graph and its manifest come from different exports"
        )
    return m


def _shape_str(shape) -> list:
    return [d if isinstance(d, int) else str(d) for d in shape]


class CalibratorRuntime:
    """One onnxruntime session for the exported calibrator; ``step`` runs one frame of one session.

    providers: onnxruntime execution providers, in priority order; every one must be active.
    intra_op_threads: onnxruntime intra-op threads (inter-op is 1: the graph is one chain).
    """

    def __init__(
        self,
        model_dir: str | Path,
        *,
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
        intra_op_threads: int = 2,
    ):
        if isinstance(intra_op_threads, bool) or not isinstance(intra_op_threads, int) or intra_op_threads < 1:
            raise ConfigError(f"calibrator intra_op_threads must be an int >= 1, got {intra_op_threads!r}")
        if isinstance(providers, str) or not providers:
            raise ConfigError(f"calibrator providers must be a non-empty sequence of names, got {providers!r}")
        self.model_dir = Path(model_dir)
        self.manifest = load_manifest(self.model_dir)
        self.height = self.manifest["working_size"]["height"]
        self.width = self.manifest["working_size"]["width"]
        self.max_anchors = self.manifest["max_anchors"]
        self.working_size = (self.width, self.height)  # (W, H), the frame size the graph takes
        self._session = open_session(self.model_dir / ONNX_NAME, tuple(providers), intra_op_threads)
        self.providers = tuple(self._session.get_providers())
        self._specs = {e["name"]: (tuple(e["shape"]), _DTYPES[e["dtype"]]) for e in self.manifest["inputs"]}
        self._check_session()
        log.info(
            "calibrator %s: %dx%d, %d anchors, via %s",
            self.model_dir,
            self.width,
            self.height,
            self.max_anchors,
            self.providers,
        )

    def _check_session(self) -> None:
        """The graph's inputs and outputs are the manifest's, in order, with the same shapes."""
        for what, got, declared in (
            ("inputs", self._session.get_inputs(), self.manifest["inputs"]),
            ("outputs", self._session.get_outputs(), self.manifest["outputs"]),
        ):
            g = [(a.name, _shape_str(a.shape)) for a in got]
            d = [(e["name"], e["shape"]) for e in declared]
            if g != d:
                raise ConfigError(f"{self.model_dir / ONNX_NAME}: {what} {g} differ from the manifest's {d}")

    def init_state(self) -> CalibratorStateArrays:
        """The route-boundary state: α = 0, not initialised, no previous frame, zero history."""
        return CalibratorStateArrays(**{f: np.zeros(*self._specs[f"state_{f}"]) for f in STATE_FIELDS})

    @staticmethod
    def _frame(name: str, a: Any, shape: tuple[int, ...], dtypes: tuple[type, ...]) -> np.ndarray:
        if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype not in dtypes:
            want = "/".join(np.dtype(d).name for d in dtypes)
            raise InvalidInputError(
                f"calibrator {name}: expected {shape} {want}, got "
                f"{getattr(a, 'shape', type(a).__name__)} {getattr(a, 'dtype', '')}"
            )
        return a

    def _anchor_feeds(self, uv: Any, z: Any) -> tuple[dict[str, np.ndarray], int]:
        """uv [N, 2] px and z [N] m → padded [1, M] feeds (pad True on unused slots) and N."""
        if (
            not isinstance(uv, np.ndarray)
            or not isinstance(z, np.ndarray)
            or uv.ndim != 2
            or uv.shape[1] != 2
            or z.shape != (uv.shape[0],)
            or uv.dtype.kind != "f"
            or z.dtype.kind != "f"
        ):
            raise InvalidInputError(
                f"calibrator anchors: uv [N, 2] and z [N] float, got "
                f"{getattr(uv, 'shape', type(uv).__name__)} {getattr(uv, 'dtype', '')}, "
                f"{getattr(z, 'shape', type(z).__name__)} {getattr(z, 'dtype', '')}"
            )
        M, n = self.max_anchors, min(len(z), self.max_anchors)
        uv_p, z_p, pad = np.zeros((1, M, 2), np.float32), np.zeros((1, M), np.float32), np.ones((1, M), bool)
        uv_p[0, :n], z_p[0, :n], pad[0, :n] = uv[:n], z[:n], False
        return {"uv": uv_p, "z": z_p, "pad": pad}, len(z)

    def _flow_feeds(self, flow: FlowResult | None) -> dict[str, np.ndarray]:
        H, W = self.height, self.width
        if flow is None:  # the zero convention (module docstring)
            return {
                "flow_backward": np.zeros((1, 2, H, W), np.float32),
                "flow_confidence": np.zeros((1, 1, H, W), np.float32),
                "flow_in_bounds": np.zeros((1, 1, H, W), bool),
            }
        b = self._frame("flow.backward", flow.backward, (H, W, 2), (np.float32,))
        c = self._frame("flow.confidence", flow.confidence, (H, W), (np.float32,))
        m = self._frame("flow.in_bounds", flow.in_bounds, (H, W), (np.bool_,))
        return {
            "flow_backward": np.ascontiguousarray(b.transpose(2, 0, 1))[None],
            "flow_confidence": c[None, None],
            "flow_in_bounds": m[None, None],
        }

    def _state_feeds(self, state: CalibratorStateArrays) -> dict[str, np.ndarray]:
        if not isinstance(state, CalibratorStateArrays):
            raise InvalidInputError(
                f"calibrator state must be a CalibratorStateArrays (init_state() or the "
                f"previous step), got {type(state).__name__}"
            )
        feeds = {f"state_{f}": getattr(state, f) for f in STATE_FIELDS}
        for k, a in feeds.items():
            if a.shape != self._specs[k][0]:
                raise InvalidInputError(f"calibrator state {k[6:]} is {a.shape}, this model takes {self._specs[k][0]}")
        return feeds

    def step(
        self,
        image: np.ndarray,  # [H, W, 3] RGB, uint8 or float32 in [0, 1]
        prior: np.ndarray,  # [H, W] f32 P_t > 0 (Eq. 3)
        floor_mask: np.ndarray,  # [H, W] bool, M_floor
        uv: np.ndarray,  # [N, 2] px anchors (N may be 0; beyond max_anchors dropped)
        z: np.ndarray,  # [N] m
        flow: FlowResult | None,  # b_t, c_t, m_b of frame t; None = missing
        state: CalibratorStateArrays,  # from init_state() or the previous step
    ) -> tuple[CalibratorResult, CalibratorStateArrays]:
        """One causal frame at the working size: (result, new state). ``state`` is not modified."""
        H, W = self.height, self.width
        image = self._frame("image", image, (H, W, 3), (np.uint8, np.float32))
        if image.dtype == np.float32 and not np.all(np.isfinite(image)):
            raise InvalidInputError("calibrator image (float32) must be finite")
        img = image.astype(np.float32) / np.float32(255.0) if image.dtype == np.uint8 else image
        prior = self._frame("prior", prior, (H, W), (np.float32,))
        if not np.all(np.isfinite(prior) & (prior > 0)):
            raise InvalidInputError("calibrator prior must be finite and > 0 everywhere (Eq. 3)")
        floor_mask = self._frame("floor_mask", floor_mask, (H, W), (np.bool_,))
        anchors, n = self._anchor_feeds(uv, z)
        feeds = {
            "image": np.ascontiguousarray(img.transpose(2, 0, 1))[None],
            "prior": prior[None, None],
            "floor_mask": floor_mask[None, None],
            **anchors,
            **self._flow_feeds(flow),
            **self._state_feeds(state),
        }
        out = dict(zip(OUTPUT_NAMES, self._session.run(list(OUTPUT_NAMES), feeds)))
        k = min(n, self.max_anchors)
        eta, anchor_valid = np.zeros(n, np.float32), np.zeros(n, bool)
        eta[:k], anchor_valid[:k] = out["eta"][0, :k], out["anchor_valid"][0, :k]
        result = CalibratorResult(
            depth=out["depth"][0, 0],
            valid=out["valid"][0, 0],
            eta=eta,
            anchor_valid=anchor_valid,
            alpha_global=float(out["alpha_global"][0]),
            initialised=bool(out["state_out_initialised"][0]),
            alpha_obs=float(out["alpha_obs"][0]),
            obs_valid=bool(out["obs_valid"][0]),
            gain=float(out["gain"][0]),
            drift=float(out["drift"][0]),
            delta_sp=out["delta_sp"][0, 0],
            delta_tmp=out["delta_tmp"][0, 0],
        )
        new_state = CalibratorStateArrays(**{f: out[f"state_out_{f}"] for f in STATE_FIELDS})
        return result, new_state


SIZES_DIR = "sizes"  # model_dir/sizes/<W>x<H>/: the same calibrator exported at other working sizes
ASPECT_POLICIES = ("nearest", "fixed")


def graph_files(model_dir: str | Path) -> list[Path]:
    """The graph files of a calibrator folder: the primary, then each ``sizes/<W>x<H>/`` one."""
    model_dir = Path(model_dir)
    return [model_dir / ONNX_NAME] + sorted((model_dir / SIZES_DIR).glob(f"*/{ONNX_NAME}"))


def identity_sha256(graph_sha256s: list[str] | tuple[str, ...]) -> str:
    """What identifies a calibrator: its graph's sha256, or for several working sizes the sha256
    of their sorted sha256 list (so the same graphs in any order are one calibrator)."""
    if len(graph_sha256s) == 1:
        return graph_sha256s[0]
    return hashlib.sha256("\n".join(sorted(graph_sha256s)).encode()).hexdigest()


def _log_aspect(width: int, height: int) -> float:
    return float(np.log(width / height))


class CalibratorSet:
    """The calibrator of one checkpoint exported at several working sizes, one per aspect ratio.

    ``model_dir`` holds the primary graph (``calibrator.onnx`` + ``manifest.json``, e.g.
    320×240) and, in ``model_dir/sizes/<W>x<H>/``, the same weights traced at other sizes
    (``ride export --sizes``): the graph's geometry (the reliability features' max(H, W), the
    densified prompts' kernel width) is frozen at its traced size, so each size is its own graph.
    A session runs at the size whose aspect ratio is nearest its frame's (``policy="nearest"``,
    |log(W/H) − log(w/h)|, ties to the primary), or always at the primary size (``"fixed"``:
    every frame resized to it, the aspect squeezed; only the primary graph is loaded). Every graph
    must come from the same model
    (the manifests' config hash and weights sha256) with the same anchor slots; ConfigError
    names the one that does not.
    """

    def __init__(
        self,
        model_dir: str | Path,
        *,
        policy: str = "fixed",
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
        intra_op_threads: int = 2,
    ):
        if policy not in ASPECT_POLICIES:
            raise ConfigError(f"calibrator aspect policy must be one of {ASPECT_POLICIES}, got {policy!r}")
        self.model_dir = Path(model_dir)
        self.policy = policy
        self.primary = CalibratorRuntime(self.model_dir, providers=providers, intra_op_threads=intra_op_threads)
        graphs = {self.primary.working_size: self.primary}
        # "fixed" runs the primary graph alone: the others are neither loaded nor part of the identity
        extra = sorted(p for p in (self.model_dir / SIZES_DIR).glob("*") if p.is_dir()) if policy == "nearest" else []

        def model_of(g: CalibratorRuntime) -> tuple:
            ck = g.manifest["checkpoint"]
            return ck.get("config_hash"), ck.get("weights_sha256")

        want = model_of(self.primary)
        for d in extra:
            g = CalibratorRuntime(d, providers=providers, intra_op_threads=intra_op_threads)
            if d.name != f"{g.width}x{g.height}":
                raise ConfigError(f"{d}: its graph is {g.width}x{g.height}; the folder must be named so")
            if model_of(g) != want or g.max_anchors != self.primary.max_anchors:
                got = model_of(g)
                raise ConfigError(
                    f"{d}: another model or anchor count than {self.model_dir} (config hash / weights "
                    f"sha256 {str(got[0])[:12]}… / {str(got[1])[:12]}… vs {str(want[0])[:12]}… / "
                    f"{str(want[1])[:12]}…, {g.max_anchors} vs {self.primary.max_anchors} anchors)"
                )
            if g.working_size in graphs:
                raise ConfigError(f"{d}: working size {g.width}x{g.height} appears twice in {self.model_dir}")
            graphs[g.working_size] = g
        # (W, H) → graph: the primary first, the others by aspect ratio
        others = sorted((wh for wh in graphs if wh != self.primary.working_size), key=lambda wh: wh[0] / wh[1])
        self.graphs: dict[tuple[int, int], CalibratorRuntime] = {
            wh: graphs[wh] for wh in (self.primary.working_size, *others)
        }
        self.providers = self.primary.providers

    @property
    def sizes(self) -> list[tuple[int, int]]:
        """(W, H) of every graph, the primary first, the others by aspect ratio."""
        return list(self.graphs)

    def for_frame(self, width: int, height: int) -> CalibratorRuntime:
        """The graph a session with width×height frames runs (the same for every frame of it)."""
        if self.policy == "fixed" or len(self.graphs) == 1:
            return self.primary
        a = _log_aspect(width, height)
        # min keeps the first of equals, and the primary is first
        return min(self.graphs.values(), key=lambda g: round(abs(_log_aspect(*g.working_size) - a), 9))

    def describe(self) -> list[dict[str, Any]]:
        """Per graph: working size, aspect ratio and graph sha256 (for health, stats and docs)."""
        return [
            {"width": w, "height": h, "aspect": round(w / h, 4), "onnx_sha256": g.manifest["onnx_sha256"]}
            for (w, h), g in self.graphs.items()
        ]
