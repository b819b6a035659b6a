"""A learned relative-depth prior served by onnxruntime: ``onnx:PATH``.

The model file says nothing about its preprocessing, so every model travels with a sidecar
JSON (schema in docs/method.md). The sidecar of ``model.onnx`` is looked up, first hit wins:

1. the ``sidecar=`` option of ``make_prior`` (an explicit path);
2. ``model.onnx.json`` beside the model (the model's file name + ``.json``);
3. a sidecar packaged with RIDE, ``ride/prior/sidecars/model.onnx.json`` (same rule), for the
   models this project was developed with; a packaged sidecar carries the model's sha256 and
   refuses any other file of that name.

The session is created once per backend with explicitly chosen providers; a requested provider
that onnxruntime does not deliver is an error, never a quiet fallback to CPU.

Quantized (QDQ) models run one of three ways (``OnnxPriorConfig.qdq``, or the spec flags
``#exact``, ``#float``, ``#fused``; docs/method.md, "Quantized graphs"):

- ``exact`` (the backend's default): QDQ pairs stay unfused, so the graph computes in float on
  the dequantized tensors, its own definition, the same on every CPU. onnxruntime's default
  fuses QuantizeLinear/DequantizeLinear around Conv and MatMul into integer kernels; on x86 CPUs
  without VNNI (AVX2 only) its u8s8 kernels add pairwise products in 16 bits and saturate
  (VPMADDUBSW), so the fused int8 FastDepth prior differs between CPUs with and without VNNI,
  and on AVX2-only CPUs is badly wrong on some frames (ICL frame 200, uniform-median AbsRel 0.50
  instead of 0.19).
- ``float`` (the runtime's realtime preset): the weights are dequantized once at load
  (``float_activations``) and the activations' Quantize/Dequantize pairs are dropped: the float
  network the int8 one was quantized from, up to the rounding of its weights. No saturation, no
  per-run weight dequantization, and onnxruntime's float convolution kernels: FastDepth 224×224
  in about a quarter of the exact graph's time (docs/RESULTS.md, "Prior").
- ``fused``: onnxruntime's integer kernels, for a CPU known to have VNNI.

Test-time flip (``onnx:PATH#flip``, or ``OnnxPriorConfig(flip_average=True)``): the network also
runs on the mirrored input and R_t is the mean of the two inverse depths, un-mirrored, at the
network resolution (a pixel valid in only one of them takes that one). Twice the network time.
With FastDepth on the validation worlds it lowers the uniform-median AbsRel by 2–6 % on three
of four worlds (2 % higher on the fourth) and RIDE's TGE by 11–17 % on all (docs/HISTORY.md).
A stateful model cannot be flipped (its caches would mix two views).

Multiscale (``onnx:PATH#multiscale``, or ``OnnxPriorConfig(multiscale=True)``): the network also
runs at each of the sidecar's ``multiscale_sizes`` and R_t is the mean inverse depth over the
sizes, each upsampled to the image first (a pixel takes the sizes valid there). A fully
convolutional graph exported at one size is rebound to the others (``rebind_input_size``),
checked by one run at start-up. FastDepth's sidecar adds 256 × 320, the frame's own aspect
ratio, which the 224 × 224 input squashes (docs/RESULTS.md, "Prior"). Combines with
the flip (``#flip,multiscale``); a stateful model cannot take it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ride.errors import ConfigError, InvalidInputError, ModelUnavailableError
from ride.hints import did_you_mean, unknown_name, unknown_name_error
from ride.onnx_session import file_sha256, no_spinning
from ride.prior.base import FrameContext, PriorOutput, PriorState, check_options, make_output
from ride.validation import validate_rgb

log = logging.getLogger(__name__)

SIDECAR_DIR = Path(__file__).resolve().parent / "sidecars"
SIDECAR_FORMAT_VERSION = 1
LAYOUTS = ("nchw", "nhwc")
OUTPUTS = ("depth", "inverse_depth", "disparity")
STATE_DTYPES = ("float32", "float16", "int64", "int32")
_REQUIRED = ("format_version", "input_name", "output_name", "input_size", "layout", "mean", "std", "output")
_OPTIONAL = (
    "multiple_of",
    "long_side",
    "batch_dims",
    "state_inputs",
    "state_outputs",
    "sha256",
    "multiscale_sizes",
    "description",
    "provenance",
)
_STATE_KEYS = ("name", "shape", "dtype")
_VALID_WEIGHT_MIN = 0.5  # upsampling: a pixel is valid where ≥ half its bilinear weight is valid
# the onnxruntime graph transformer that fuses QDQ pairs into (saturating) integer kernels
QDQ_FUSION_OPTIMIZERS = ("QDQSelectorActionTransformer",)
QDQ_MODES = ("exact", "float", "fused")  # OnnxPriorConfig.qdq (module docstring)
LAYOUT_OPS = ("Transpose", "Reshape")  # move values without arithmetic: the same on floats as on int8


@dataclass(frozen=True, slots=True, kw_only=True)
class OnnxPriorConfig:
    providers: tuple[str, ...] = ("CPUExecutionProvider",)  # onnxruntime providers, in order
    intra_op_threads: int = 0  # 0 = onnxruntime's default
    qdq: str = "exact"  # how a quantized (QDQ) graph runs: exact | float | fused (module docstring)
    flip_average: bool = False  # test-time flip: mean inverse depth of the frame and its mirror
    multiscale: bool = False  # also run at the sidecar's multiscale_sizes and average (module docstring)

    def __post_init__(self) -> None:
        if (
            isinstance(self.providers, str)
            or not self.providers
            or not all(isinstance(p, str) and p for p in self.providers)
        ):
            raise ConfigError(f"prior.providers must be a non-empty sequence of provider names, got {self.providers!r}")
        if not isinstance(self.intra_op_threads, int) or self.intra_op_threads < 0:
            raise ConfigError(f"prior.intra_op_threads must be an int ≥ 0, got {self.intra_op_threads!r}")
        for name in ("flip_average", "multiscale"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"prior.{name} must be a bool, got {getattr(self, name)!r}")
        if self.qdq not in QDQ_MODES:
            raise unknown_name_error("prior.qdq mode", str(self.qdq), QDQ_MODES)


@dataclass(frozen=True, slots=True)
class StateSpec:
    """One recurrent tensor: fed as ``input``, read back from ``output``; zeros at route start."""

    input: str
    output: str
    shape: tuple[int, ...]
    dtype: str = "float32"


@dataclass(frozen=True, slots=True, kw_only=True)
class Sidecar:
    """A model's preprocessing and I/O contract (parsed from its sidecar JSON)."""

    input_name: str
    output_name: str
    input_size: tuple[int, int] | None  # (h, w) px fixed, or None = dynamic
    multiple_of: int = 1  # dynamic: both sides rounded to a multiple of this
    long_side: int | None = None  # dynamic: longer side resized to about this (None = keep)
    layout: str = "nchw"
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)  # on RGB in [0, 1]
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    output: str = "inverse_depth"
    batch_dims: int = 1  # leading singleton dims before C,H,W (2 for [1, T=1, 3, h, w])
    state: tuple[StateSpec, ...] = ()
    multiscale_sizes: tuple[tuple[int, int], ...] = ()  # extra (h, w) network sizes for #multiscale
    sha256: str | None = None
    source: str = ""  # where the sidecar was read from
    description: str = field(default="", compare=False)

    def net_size(self, H: int, W: int) -> tuple[int, int]:
        """(h, w) of the network input for an H × W image."""
        if self.input_size is not None:
            return self.input_size
        s = 1.0 if self.long_side is None else self.long_side / max(H, W)
        m = self.multiple_of
        return max(m, int(round(H * s / m)) * m), max(m, int(round(W * s / m)) * m)


def _fail(source: str, msg: str) -> ConfigError:
    return ConfigError(f"sidecar {source}: {msg}")


def _unknown(source: str, key: str, known: tuple[str, ...], where: str = "") -> ConfigError:
    return _fail(source, unknown_name("key", key, known, where))


def _choice(source: str, key: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise _fail(
            source,
            f"{key!r} must be one of {', '.join(map(repr, allowed))}, got {value!r}" + did_you_mean(value, allowed),
        )
    return value


def _pos_int(source: str, key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise _fail(source, f"{key!r} must be an integer ≥ 1, got {value!r}")
    return value


def _triple(source: str, key: str, value: Any, positive: bool) -> tuple[float, float, float]:
    ok = (
        isinstance(value, list)
        and len(value) == 3
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in value)
    )
    if not ok or (positive and min(value) <= 0):
        raise _fail(source, f"{key!r} must be 3 finite numbers (R, G, B){' > 0' if positive else ''}, got {value!r}")
    return tuple(float(x) for x in value)


def _name(source: str, key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(source, f"{key!r} must be a non-empty string, got {value!r}")
    return value


def parse_sidecar(d: Any, source: str = "<dict>") -> Sidecar:
    """Validate a sidecar mapping strictly: unknown keys (did-you-mean), missing required keys
    and bad values raise ConfigError naming the key and ``source``."""
    if not isinstance(d, dict):
        raise _fail(source, f"expected a JSON object, got {type(d).__name__}")
    for key in d:
        if key not in _REQUIRED + _OPTIONAL:
            raise _unknown(source, key, _REQUIRED + _OPTIONAL)
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        raise _fail(source, f"missing required key(s) {', '.join(map(repr, missing))}")
    if d["format_version"] != SIDECAR_FORMAT_VERSION:
        raise _fail(source, f"'format_version' must be {SIDECAR_FORMAT_VERSION}, got {d['format_version']!r}")
    size = d["input_size"]
    if size == "dynamic":
        input_size = None
        if "multiple_of" not in d:
            raise _fail(source, "'input_size' \"dynamic\" needs 'multiple_of'")
    elif isinstance(size, list) and len(size) == 2:
        input_size = (_pos_int(source, "input_size", size[0]), _pos_int(source, "input_size", size[1]))
        for k in ("multiple_of", "long_side"):
            if k in d:
                raise _fail(source, f"{k!r} applies only to 'input_size' \"dynamic\"")
    else:
        raise _fail(source, f"'input_size' must be [h, w] or \"dynamic\", got {size!r}")
    states = _parse_state(d, source)
    extra = _parse_sizes(
        source, d.get("multiscale_sizes", []), input_size, _pos_int(source, "multiple_of", d.get("multiple_of", 1))
    )
    if extra and states:
        raise _fail(source, "'multiscale_sizes' is not defined for a stateful model (its caches are for one size)")
    sha = d.get("sha256")
    if sha is not None and not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise _fail(source, f"'sha256' must be 64 lowercase hex digits, got {sha!r}")
    for k in ("description", "provenance"):
        if k in d and not isinstance(d[k], str):
            raise _fail(source, f"{k!r} must be a string")
    return Sidecar(
        input_name=_name(source, "input_name", d["input_name"]),
        output_name=_name(source, "output_name", d["output_name"]),
        input_size=input_size,
        multiple_of=_pos_int(source, "multiple_of", d.get("multiple_of", 1)),
        long_side=None if d.get("long_side") is None else _pos_int(source, "long_side", d["long_side"]),
        layout=_choice(source, "layout", d["layout"], LAYOUTS),
        mean=_triple(source, "mean", d["mean"], positive=False),
        std=_triple(source, "std", d["std"], positive=True),
        output=_choice(source, "output", d["output"], OUTPUTS),
        batch_dims=_pos_int(source, "batch_dims", d.get("batch_dims", 1)),
        state=states,
        multiscale_sizes=extra,
        sha256=sha,
        source=source,
        description=d.get("description", ""),
    )


def _parse_sizes(source: str, v: Any, base: tuple[int, int] | None, multiple_of: int) -> tuple[tuple[int, int], ...]:
    """'multiscale_sizes': a list of distinct [h, w] pairs, none equal to input_size; for a
    dynamic model each side a multiple of 'multiple_of'."""
    if not isinstance(v, list) or not all(isinstance(x, list) and len(x) == 2 for x in v):
        raise _fail(source, f"'multiscale_sizes' must be a list of [h, w] pairs, got {v!r}")
    sizes = tuple((_pos_int(source, "multiscale_sizes", h), _pos_int(source, "multiscale_sizes", w)) for h, w in v)
    if len(set(sizes)) != len(sizes) or (base is not None and base in sizes):
        raise _fail(source, f"'multiscale_sizes' {[list(x) for x in sizes]} repeats a size (or 'input_size' {base})")
    if base is None and any(h % multiple_of or w % multiple_of for h, w in sizes):
        raise _fail(
            source,
            f"'multiscale_sizes' {[list(x) for x in sizes]}: each side must be a multiple of "
            f"'multiple_of' ({multiple_of})",
        )
    return sizes


def _parse_state(d: dict, source: str) -> tuple[StateSpec, ...]:
    ins, outs = d.get("state_inputs", []), d.get("state_outputs", [])
    if not isinstance(ins, list) or not isinstance(outs, list):
        raise _fail(source, "'state_inputs' and 'state_outputs' must be lists")
    if len(ins) != len(outs):
        raise _fail(source, f"'state_inputs' ({len(ins)}) and 'state_outputs' ({len(outs)}) must pair up one to one")
    specs = []
    for i, (si, so) in enumerate(zip(ins, outs)):
        where = f"state_inputs[{i}]"
        if not isinstance(si, dict):
            raise _fail(source, f"{where} must be an object with 'name' and 'shape'")
        for key in si:
            if key not in _STATE_KEYS:
                raise _unknown(source, key, _STATE_KEYS, f" in {where}")
        if "name" not in si or "shape" not in si:
            raise _fail(source, f"{where} needs 'name' and 'shape'")
        shape = si["shape"]
        if not isinstance(shape, list) or not shape:
            raise _fail(source, f"{where}.shape must be a non-empty list of integers ≥ 1, got {shape!r}")
        specs.append(
            StateSpec(
                _name(source, f"{where}.name", si["name"]),
                _name(source, f"state_outputs[{i}]", so),
                tuple(_pos_int(source, f"{where}.shape", s) for s in shape),
                _choice(source, f"{where}.dtype", si.get("dtype", "float32"), STATE_DTYPES),
            )
        )
    names = [s.input for s in specs]
    if len(set(names)) != len(names):
        raise _fail(source, f"duplicate state input names {names}")
    return tuple(specs)


def load_sidecar(path: str | Path) -> Sidecar:
    """Read and validate a sidecar JSON file."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        raise ConfigError(f"sidecar {path}: cannot be read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"sidecar {path}: not valid JSON ({e})") from None
    return parse_sidecar(d, str(path))


def find_sidecar(model_path: Path) -> Path:
    """The sidecar of ``model_path`` by the lookup order in the module docstring (2, then 3)."""
    candidates = [model_path.with_name(model_path.name + ".json"), SIDECAR_DIR / (model_path.name + ".json")]
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(
        f"no sidecar JSON for {model_path}; looked at {', '.join(map(str, candidates))} "
        "(see docs/method.md for the schema)"
    )


def upsample_bilinear(
    x: np.ndarray,  # [h, w] float
    valid: np.ndarray,  # [h, w] bool
    H: int,
    W: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear resize to [H, W] with the pixel-centre convention (u' = s(u + 0.5) − 0.5, what
    cv2.INTER_LINEAR does), normalised by the valid weight so invalid pixels do not bleed in.
    Returns (float32 [H, W] with 0 where invalid, bool [H, W] valid)."""
    x = np.where(valid, x, 0.0).astype(np.float32)
    if x.shape == (H, W):
        return x, valid.copy()
    num = cv2.resize(x, (W, H), interpolation=cv2.INTER_LINEAR)
    if valid.all():
        return num, np.ones((H, W), bool)
    den = cv2.resize(valid.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
    ok = den >= _VALID_WEIGHT_MIN
    return np.where(ok, num / np.maximum(den, 1e-6), 0.0).astype(np.float32), ok


class OnnxPrior:
    """A relative-depth network in ONNX; stateful when its sidecar declares state tensors."""

    kind = "learned"

    def __init__(
        self, model_path: str | Path, *, sidecar: str | Path | None = None, config: OnnxPriorConfig | None = None
    ):
        self.config = config or OnnxPriorConfig()
        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise ModelUnavailableError(f"prior model {self.model_path} does not exist")
        side_path = Path(sidecar) if sidecar is not None else find_sidecar(self.model_path)
        self.sidecar = load_sidecar(side_path)
        if self.sidecar.sha256 is not None and file_sha256(self.model_path) != self.sidecar.sha256:
            raise ConfigError(
                f"sidecar {side_path} is for a different model (sha256 {self.sidecar.sha256[:12]}…), "
                f"not {self.model_path}"
            )
        # a QDQ graph run other than exactly is another function of the image: its name says how
        self.quantized = _has_qdq(self.model_path)
        flags = [f for f, on in (("flip", self.config.flip_average), ("multiscale", self.config.multiscale)) if on]
        if self.quantized and self.config.qdq != "exact":
            flags.append(self.config.qdq)
        self.name = f"onnx:{self.model_path.stem}" + (f"#{','.join(flags)}" if flags else "")
        if self.config.flip_average and self.sidecar.state:
            raise ConfigError(
                f"prior {self.name}: test-time flip is not defined for a stateful model "
                f"(sidecar {side_path} declares state tensors)"
            )
        if self.config.multiscale and not self.sidecar.multiscale_sizes:
            raise ConfigError(f"prior {self.name}: #multiscale needs 'multiscale_sizes' in sidecar {side_path}")
        self._graph: str | bytes = (
            float_activations(self.model_path)
            if self.quantized and self.config.qdq == "float"
            else str(self.model_path)
        )
        self._session = self._open_session(self._graph)
        self._check_io()
        # (size, session) of the extra #multiscale runs; a fixed-size graph is rebound to each size
        self._extra: list[tuple[tuple[int, int], Any]] = []
        if self.config.multiscale:
            base = (
                None
                if self.sidecar.input_size is None
                else self._zeros_output_shape(self._session, self.sidecar.input_size)
            )
            self._extra = [
                (size, self._session if base is None else self._rebound_session(size, base))
                for size in self.sidecar.multiscale_sizes
            ]
        self._mean = np.asarray(self.sidecar.mean, np.float32)
        self._inv_std = 1.0 / np.asarray(self.sidecar.std, np.float32)
        self._fetch = [self.sidecar.output_name] + [s.output for s in self.sidecar.state]
        log.info(
            "prior %s: %s via %s, sidecar %s", self.name, self.model_path, self._session.get_providers(), side_path
        )

    def _open_session(self, model: str | bytes):
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise ModelUnavailableError(
                f"onnxruntime is not installed ({e}); it serves the {self.model_path} prior"
            ) from None
        available = ort.get_available_providers()
        missing = [p for p in self.config.providers if p not in available]
        if missing:
            raise ModelUnavailableError(
                f"onnxruntime provider(s) {missing} unavailable for {self.model_path} (available: {available})"
            )
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.config.intra_op_threads
        no_spinning(opts)
        try:
            sess = ort.InferenceSession(
                model,
                sess_options=opts,
                providers=list(self.config.providers),
                disabled_optimizers=list(QDQ_FUSION_OPTIMIZERS) if self.config.qdq == "exact" else None,
            )
        except Exception as e:  # onnxruntime raises its own pybind exception types
            raise ModelUnavailableError(f"prior model {self.model_path} cannot be loaded by onnxruntime: {e}") from None
        got = sess.get_providers()
        lost = [p for p in self.config.providers if p not in got]
        if lost:
            raise ModelUnavailableError(
                f"onnxruntime did not enable {lost} for {self.model_path} (got {got}); refusing to fall back"
            )
        return sess

    def _check_io(self) -> None:
        sc = self.sidecar
        ins = {i.name: i for i in self._session.get_inputs()}
        outs = {o.name for o in self._session.get_outputs()}
        declared_in = [sc.input_name] + [s.input for s in sc.state]
        for name in declared_in:
            if name not in ins:
                raise ConfigError(
                    f"sidecar {sc.source}: model {self.model_path} has no input {name!r} (inputs: {sorted(ins)})"
                )
        extra = sorted(set(ins) - set(declared_in))
        if extra:
            raise ConfigError(
                f"sidecar {sc.source}: model inputs {extra} are not declared (as input_name or state_inputs)"
            )
        for name in [sc.output_name] + [s.output for s in sc.state]:
            if name not in outs:
                raise ConfigError(
                    f"sidecar {sc.source}: model {self.model_path} has no output {name!r} (outputs: {sorted(outs)})"
                )
        for s in sc.state:
            shape = ins[s.input].shape
            # dims the model leaves symbolic (str/None) match anything; fixed ones must agree
            if len(shape) != len(s.shape) or any(isinstance(a, int) and a != b for a, b in zip(shape, s.shape)):
                raise ConfigError(f"sidecar {sc.source}: state {s.input!r} declared {list(s.shape)}, model has {shape}")

    def _rebound_session(self, size: tuple[int, int], base_shape: tuple[int, ...]):
        """A session of the fixed-size graph rebound to the network size ``size`` (h, w), checked
        by one run on zeros: its output must scale with the input as the original's
        (``base_shape``, squeezed) does."""
        sess = self._open_session(rebind_input_size(self._graph, self.sidecar, size))
        shape = self._zeros_output_shape(sess, size)
        (h0, w0), (h, w) = self.sidecar.input_size, size
        expect = (round(base_shape[0] * h / h0), round(base_shape[1] * w / w0)) if len(base_shape) == 2 else None
        if len(shape) != 2 or shape != expect:
            raise ConfigError(
                f"prior {self.name}: {self.model_path} rebound to {list(size)} gives output shape "
                f"{list(shape)}, expected {list(expect or ())} (the graph has a size that "
                f"cannot be rebound; sidecar {self.sidecar.source}, 'multiscale_sizes')"
            )
        return sess

    def _zeros_output_shape(self, sess, hw: tuple[int, int]) -> tuple[int, ...]:
        """The squeezed output shape of ``sess`` on a zero input of network size ``hw``."""
        try:
            out = sess.run(
                [self.sidecar.output_name], {self.sidecar.input_name: np.zeros(self._input_shape(hw), np.float32)}
            )
        except Exception as e:  # onnxruntime's own exception types
            raise ConfigError(
                f"prior {self.name}: {self.model_path} cannot run at multiscale size "
                f"{list(hw)} (sidecar {self.sidecar.source}): {e}"
            ) from None
        return np.squeeze(out[0]).shape

    def _input_shape(self, hw: tuple[int, int]) -> tuple[int, ...]:
        chw = (3, *hw) if self.sidecar.layout == "nchw" else (*hw, 3)
        return (1,) * self.sidecar.batch_dims + chw

    @property
    def stateful(self) -> bool:
        return bool(self.sidecar.state)

    def init_state(self) -> PriorState | None:
        """Zeros of the declared state shapes (None for a stateless model)."""
        if not self.stateful:
            return None
        return PriorState({s.input: np.zeros(s.shape, s.dtype) for s in self.sidecar.state})

    def preprocess(self, image: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
        """uint8 [H, W, 3] → the network input tensor (float32, sidecar layout; the sidecar's size,
        or ``size`` (h, w))."""
        return self._to_input(image.astype(np.float32) * np.float32(1.0 / 255.0), size)

    def _to_input(self, x: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
        """``preprocess`` from the image already as float32 RGB in [0, 1] (converted once per
        frame however many sizes it runs at)."""
        sc = self.sidecar
        h, w = size or sc.net_size(*x.shape[:2])
        if (h, w) != x.shape[:2]:
            x = cv2.resize(x, (w, h), interpolation=cv2.INTER_LINEAR)
        x = (x - self._mean) * self._inv_std
        if sc.layout == "nchw":
            x = x.transpose(2, 0, 1)
        return np.ascontiguousarray(x.reshape((1,) * sc.batch_dims + x.shape), dtype=np.float32)

    def _check_state(self, state: PriorState | None) -> None:
        if not self.stateful:
            if state is not None:
                raise InvalidInputError(f"prior {self.name} is stateless; pass state=None")
            return
        if not isinstance(state, PriorState):
            raise InvalidInputError(
                f"prior {self.name} is stateful; pass the state from init_state() "
                f"or the previous run(), got {type(state).__name__}"
            )
        extra = sorted(set(state.tensors) - {s.input for s in self.sidecar.state})
        if extra:
            raise InvalidInputError(f"prior state has tensors {extra} that {self.name} does not declare")
        for s in self.sidecar.state:
            a = state.tensors.get(s.input)
            if a is None or a.shape != s.shape or a.dtype != np.dtype(s.dtype):
                raise InvalidInputError(
                    f"prior state {s.input!r} must be {s.dtype} {list(s.shape)}, got "
                    f"{None if a is None else (str(a.dtype), list(a.shape))}"
                )

    def run(
        self, image: np.ndarray, state: PriorState | None = None, *, frame_ctx: FrameContext | None = None
    ) -> tuple[PriorOutput, PriorState | None]:
        """image uint8 [H, W, 3] → (PriorOutput at [H, W], next state). frame_ctx is unused."""
        image = validate_rgb(image)
        self._check_state(state)
        H, W = image.shape[:2]
        x01 = image.astype(np.float32) * np.float32(1.0 / 255.0)
        feeds = {self.sidecar.input_name: self._to_input(x01)}
        if state is not None:
            feeds.update(state.tensors)
        outs = self._session.run(self._fetch, feeds)
        inv, good = self._flip_mean(self._session, feeds[self.sidecar.input_name], *self._inverse(outs[0]))
        raw, ok = upsample_bilinear(inv, good, H, W)
        if self._extra:
            # #multiscale: the mean inverse depth over the sizes at the image resolution, each
            # pixel over the sizes valid there
            total, count = raw.astype(np.float64), ok.astype(np.float64)
            for size, sess in self._extra:
                x = self._to_input(x01, size)
                out = sess.run([self.sidecar.output_name], {self.sidecar.input_name: x})[0]
                r, v = upsample_bilinear(*self._flip_mean(sess, x, *self._inverse(out)), H, W)
                total += r
                count += v
            raw = np.where(count > 0, total / np.maximum(count, 1.0), 0.0).astype(np.float32)
        new_state = None
        if self.stateful:
            new_state = PriorState({})
            for s, a in zip(self.sidecar.state, outs[1:]):
                a = np.asarray(a)
                if a.shape != s.shape:
                    raise ConfigError(
                        f"sidecar {self.sidecar.source}: state output {s.output!r} has shape "
                        f"{list(a.shape)}, declared {list(s.shape)}"
                    )
                new_state.tensors[s.input] = a.astype(s.dtype, copy=False)
        return make_output(raw), new_state

    def _flip_mean(self, sess, x: np.ndarray, inv: np.ndarray, good: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """With the test-time flip, (inv, good) of input ``x`` averaged with its mirror's run
        (un-mirrored; a pixel valid in only one of them takes that one); otherwise unchanged."""
        if not self.config.flip_average:
            return inv, good
        mirrored = np.ascontiguousarray(x[..., ::-1] if self.sidecar.layout == "nchw" else x[..., ::-1, :])
        inv_m, good_m = self._inverse(sess.run([self.sidecar.output_name], {self.sidecar.input_name: mirrored})[0])
        inv_m, good_m = inv_m[:, ::-1], good_m[:, ::-1]
        both = good & good_m
        return np.where(both, 0.5 * (inv + inv_m), np.where(good, inv, inv_m)), good | good_m

    def _inverse(self, net: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network output → (relative inverse depth [h, w] float64, valid mask)."""
        net = np.asarray(net)
        squeezed = np.squeeze(net)
        if squeezed.ndim != 2:
            raise ConfigError(
                f"sidecar {self.sidecar.source}: output {self.sidecar.output_name!r} has shape "
                f"{list(net.shape)}, expected one [h, w] map"
            )
        r = squeezed.astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            good = np.isfinite(r) & (r > 0)
            # "depth" → relative inverse depth 1/d; d ≤ 0 or non-finite is invalid (0).
            inv = np.where(good, 1.0 / r, 0.0) if self.sidecar.output == "depth" else np.where(good, r, 0.0)
        return inv, good


# onnx:PATH#flip, #multiscale, #flip,multiscale; one QDQ mode (#exact, #float, #fused) may join them
SPEC_FLAGS = ("flip", "multiscale", *QDQ_MODES)


def _load_onnx(what: str):
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError as e:
        raise ModelUnavailableError(f"the onnx package is needed to {what} ({e})") from None
    return onnx, numpy_helper


def _has_qdq(model_path: Path) -> bool:
    """Whether the graph holds QuantizeLinear / DequantizeLinear nodes (a file onnx cannot parse
    counts as not: onnxruntime's own error names the problem when the session opens)."""
    try:
        onnx, _ = _load_onnx(f"inspect {model_path}")
        graph = onnx.load(str(model_path), load_external_data=False).graph
    except Exception:  # onnx raises DecodeError and friends for a file that is no model
        return False
    return any(n.op_type in ("QuantizeLinear", "DequantizeLinear") for n in graph.node)


def float_activations(model_path: Path) -> bytes:
    """The serialized float graph of a QDQ model (``qdq = "float"``): every DequantizeLinear of
    a constant (weights, biases) becomes that constant in float32, computed as onnxruntime does,
    ``(q − zero_point) · scale`` per tensor or per ``axis``; every QuantizeLinear → DequantizeLinear
    pair on an activation is dropped, its consumers reading the float tensor. A Quantize or
    Dequantize node of any other kind (the graph's own input or output conversion) stays."""
    onnx, numpy_helper = _load_onnx(f"run {model_path} with float activations")
    m = onnx.load(str(model_path))
    g = m.graph
    consts = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    readers: dict[str, set[str]] = {}  # tensor → the op types that read it
    for n in g.node:
        for i in n.input:
            readers.setdefault(i, set()).add(n.op_type)
    readers.update({o.name: readers.get(o.name, set()) | {"<output>"} for o in g.output})
    rename: dict[str, str] = {}
    relayout: dict[int, str] = {}  # layout node (by id) → the float tensor it reads instead of Q's output
    folded, kept = [], []
    for n in g.node:
        if n.op_type == "DequantizeLinear" and n.input[0] in consts:
            q = numpy_helper.to_array(consts[n.input[0]]).astype(np.int64)
            scale = numpy_helper.to_array(consts[n.input[1]]).astype(np.float32)
            zp = (
                numpy_helper.to_array(consts[n.input[2]]).astype(np.int64)
                if len(n.input) > 2 and n.input[2]
                else np.zeros(scale.shape, np.int64)
            )
            if scale.ndim == 1 and q.ndim > 1:  # per-axis
                axis = next((a.i for a in n.attribute if a.name == "axis"), 1)
                shape = [1] * q.ndim
                shape[axis] = -1
                scale, zp = scale.reshape(shape), zp.reshape(shape)
            folded.append(numpy_helper.from_array((q - zp).astype(np.float32) * scale, n.output[0]))
            continue
        src = producer.get(n.input[0]) if n.op_type == "DequantizeLinear" else None
        if src is not None and src.op_type == "QuantizeLinear":
            rename[n.output[0]] = src.input[0]
            continue
        layout = src is not None and src.op_type in LAYOUT_OPS and readers[src.output[0]] <= {"DequantizeLinear"}
        q = producer.get(src.input[0]) if layout else None
        if q is not None and q.op_type == "QuantizeLinear":  # Q → Transpose/Reshape → DQ: the layout op on floats
            relayout[id(src)] = q.input[0]
            rename[n.output[0]] = src.output[0]
            continue
        kept.append(n)

    def resolve(name: str) -> str:  # pairs chain (Q → DQ → Q → DQ): follow to the float tensor
        while name in rename:
            name = rename[name]
        return name

    for n in kept:
        if id(n) in relayout:
            n.input[0] = relayout[id(n)]
        for k, name in enumerate(n.input):
            n.input[k] = resolve(name)
    for o in g.output:  # an output that was Dequantize(Quantize(x)): x's producer writes it
        src = resolve(o.name)
        if src != o.name:
            for n in kept:
                n.output[:] = [o.name if t == src else t for t in n.output]
                n.input[:] = [o.name if t == src else t for t in n.input]
    used = {i for n in kept for i in n.input} | {o.name for o in g.output}
    kept = [n for n in kept if n.op_type != "QuantizeLinear" or any(o in used for o in n.output)]
    used = {i for n in kept for i in n.input}
    inits = [t for t in g.initializer if t.name in used] + [t for t in folded if t.name in used]
    del g.node[:]
    g.node.extend(kept)
    del g.initializer[:]
    g.initializer.extend(inits)
    del g.value_info[:]
    return m.SerializeToString()


def rebind_input_size(model: Path | str | bytes, sidecar: Sidecar, size: tuple[int, int]) -> bytes:
    """The serialized graph of a fixed-size model with its image input set to ``size`` (h, w).

    A fully convolutional network exported at one size keeps that size in its input type and in
    the shape constants of its Reshape nodes (FastDepth's output Reshape to [1, 224, 224, 1]).
    Each Reshape shape constant holding the old (h, w) as two consecutive entries gets the new
    one; output and intermediate shapes are dropped for onnxruntime to infer. Whether that was
    all the graph needed is checked by the caller with one run (``OnnxPrior._rebound_session``).
    ``model`` is a file or a serialized graph (``float_activations``)."""
    onnx, numpy_helper = _load_onnx("rebind a prior graph for #multiscale")
    m = onnx.load_from_string(model) if isinstance(model, bytes) else onnx.load(str(model))
    inp = next(i for i in m.graph.input if i.name == sidecar.input_name)
    dims = inp.type.tensor_type.shape.dim
    hi, wi = (-2, -1) if sidecar.layout == "nchw" else (-3, -2)
    h0, w0 = dims[hi].dim_value, dims[wi].dim_value
    dims[hi].dim_value, dims[wi].dim_value = size
    inits = {t.name: t for t in m.graph.initializer}
    for node in m.graph.node:
        if node.op_type != "Reshape" or len(node.input) < 2 or node.input[1] not in inits:
            continue
        t = inits[node.input[1]]
        a = numpy_helper.to_array(t).copy()
        hits = [k for k in range(a.size - 1) if a[k] == h0 and a[k + 1] == w0]
        for k in hits:
            a[k], a[k + 1] = size
        if hits:
            t.CopyFrom(numpy_helper.from_array(a, t.name))
    for o in m.graph.output:
        o.type.tensor_type.ClearField("shape")
    del m.graph.value_info[:]
    return m.SerializeToString()


def from_spec(arg: str | None, **ctx: Any) -> OnnxPrior:
    """``onnx:PATH``, with flags after ``#``: ``flip`` (test-time flip), ``multiscale`` (the
    sidecar's extra sizes), or both (``#flip,multiscale``); options ``providers``,
    ``intra_op_threads``, ``sidecar`` or ``config``."""
    check_options("onnx", ctx, ("providers", "intra_op_threads", "qdq", "sidecar", "config"))
    flags: set[str] = set()
    if arg and "#" in arg:
        arg, _, tail = arg.rpartition("#")
        for f in tail.split(","):
            if f not in SPEC_FLAGS:
                raise unknown_name_error("flag", f, SPEC_FLAGS, where=f" in onnx prior spec '#{tail}'")
            flags.add(f)
    if not arg:
        raise ConfigError("the onnx prior needs a model path: 'onnx:PATH'")
    config = ctx.get("config")
    if config is not None and ("providers" in ctx or "intra_op_threads" in ctx or "qdq" in ctx):
        raise ConfigError("pass either config= or providers=/intra_op_threads=/qdq=, not both")
    if config is None:
        kw = {}
        if "providers" in ctx:
            p = ctx["providers"]
            kw["providers"] = (p,) if isinstance(p, str) else tuple(p)
        if "intra_op_threads" in ctx:
            kw["intra_op_threads"] = ctx["intra_op_threads"]
        if "qdq" in ctx:
            kw["qdq"] = ctx["qdq"]
        config = OnnxPriorConfig(**kw)
    if "flip" in flags:
        config = replace(config, flip_average=True)
    if "multiscale" in flags:
        config = replace(config, multiscale=True)
    modes = [f for f in QDQ_MODES if f in flags]
    if len(modes) > 1:
        raise ConfigError(f"onnx prior spec '#{tail}' names {len(modes)} QDQ modes ({', '.join(modes)}); name one")
    if modes:  # the spec's own mode wins over qdq= (the runtime's pipeline.prior_qdq)
        config = replace(config, qdq=modes[0])
    return OnnxPrior(Path(arg).expanduser(), sidecar=ctx.get("sidecar"), config=config)
