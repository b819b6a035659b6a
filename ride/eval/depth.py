"""Depth evaluation harness: methods × frames → the paper's metrics (§4, Eq. 16–17).

The harness streams the sequence through the served path, ``Runtime.step`` (``ride.runtime``:
the ONNX calibrator at the serving configuration, one session, state carried by the runtime),
and every method then steps on what that step computed for the frame — its prior, its anchors,
its flow ("all methods share the precomputed flow and reference-validity masks"). Method
``ride`` is the runtime's own depth; the baselines calibrate the same prior with the same
anchors; the torch calibrator's ablations (``models.eval_method``) run on the same inputs.

Anchor protocols (``anchors=``):

- ``rgbd`` (public-data protocol): anchors sampled from the registered ground-truth depth at
  detected feature locations (Shi–Tomasi corners on the RGB); a seeded ``heldout_frac`` of them
  is withheld as clean held-out anchors, disjoint from the input, and the input is capped at
  ``max_anchors``; the runtime takes them as given anchors at the ground-truth pose (nothing is
  relocalized). The map prior, if used, renders at the ground-truth pose.
- ``reloc`` (robot protocol): the runtime relocalizes from a coarse pose = ground truth perturbed
  by ``perturb_pose`` seeded by (seed, i); its anchors are the input and there is no held-out set
  (held-out error is None). The map prior renders at the refined pose.

``outage=(start, length)`` removes every anchor of the frames with sequence index in
[start, start + length) (the runtime still relocalizes in reloc mode, its calibrator sees no
anchors): a per-frame baseline has no depth there, a method with memory may.

Metrics per method, each on Ω_t = the method's own valid output ∩ reference depth in 0.3–20 m:

- ``abs_rel``, ``delta1`` (Eq. 16): pooled over the scored pixels of all frames (a per-frame
  value weighted by its |Ω_t|), so frames with little valid output weigh little;
- ``coverage``: mean over frames of |Ω_t| / |reference-valid pixels|; ``outage_coverage`` the
  same over the outage frames only (None without an outage);
- ``heldout`` (rgbd only): mean over frames of the per-frame mean |log D − log z| at the held-out
  anchors (``ride.eval.metrics.heldout_error``);
- ``tge`` (Eq. 17): between consecutive evaluated frames, with correspondences from the
  reference depth and the ground-truth poses (``ride.flow.flow_from_depth``: unproject frame t,
  move by T_cw(t−1)·T_wc(t), project; valid only where the reference depth is valid, the point
  lands inside frame t−1 and is not occluded there — the same pixels for every method), and the
  methods' own valid masks in both frames; averaged over eligible pairs (the paper's
  aggregation). The DIS flow is what the methods see, never what scores them.

Metric values that are undefined (nothing scored) are None in the output, never NaN.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib.metadata import entry_points
from types import SimpleNamespace
from typing import Any, Literal, Protocol, runtime_checkable

import cv2
import numpy as np
from tqdm import tqdm

from ride.calibrate import run_baseline
from ride.calibrate.sampling import sample_bilinear
from ride.config import PipelineSettings
from ride.errors import ConfigError, InvalidInputError
from ride.eval.metrics import frame_metrics, heldout_error, pooled_mean, tge, valid_depth_mask
from ride.eval.reloc_eval import perturb_pose
from ride.flow import FlowResult, flow_from_depth
from ride.geometry import invert_pose, pose_error
from ride.hints import unknown_name_error
from ride.prior import DEFAULT_PRIOR, PriorOutput, resolve_prior_spec
from ride.reloc.matching import DEFAULT_MATCHER
from ride.runtime.pipeline import (
    FrameResult,
    PipelineConfig,
    QueryFrame,
    Runtime,
    anchors_to_working,
    apply_field,
    given_anchors,
    prior_to_working,
)

log = logging.getLogger(__name__)

AnchorMode = Literal["rgbd", "reloc"]
ANCHOR_MODES: tuple[str, ...] = ("rgbd", "reloc")
BASELINE_METHODS: tuple[str, ...] = ("robust_scale_spatial", "uniform_median", "robust_scale", "least_squares")
DEFAULT_METHODS: tuple[str, ...] = ("ride",) + BASELINE_METHODS
AGGREGATION = (
    "abs_rel/delta1 pooled over scored pixels of all frames; coverage and heldout averaged "
    "per frame; tge averaged over eligible consecutive pairs"
)


# ---------------------------------------------------------------- configuration


@dataclass(frozen=True, slots=True, kw_only=True)
class AnchorSamplerConfig:
    """rgbd-mode anchor sampling from registered ground-truth depth."""

    heldout_frac: float = 0.2  # share of the detected anchors withheld (clean, disjoint)
    max_anchors: int = 256  # cap on the input anchors (paper §3.1: |A_t| ≤ 256)
    max_features: int = 1000  # Shi–Tomasi corners detected per frame
    feature_quality: float = 0.01  # goodFeaturesToTrack qualityLevel (relative to the best corner)
    min_feature_distance_px: float = 4.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.heldout_frac < 1.0:
            raise ConfigError(f"depth_eval.heldout_frac must be in [0, 1), got {self.heldout_frac}")
        for name in ("max_anchors", "max_features"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"depth_eval.{name} must be an int >= 1, got {v!r}")
        if not 0.0 < self.feature_quality < 1.0:
            raise ConfigError(f"depth_eval.feature_quality must be in (0, 1), got {self.feature_quality}")
        if not self.min_feature_distance_px > 0:
            raise ConfigError(f"depth_eval.min_feature_distance_px must be > 0, got {self.min_feature_distance_px}")


@dataclass(frozen=True, slots=True, kw_only=True)
class DepthEvalConfig:
    """Settings of one ``evaluate_depth`` run (validated on construction)."""

    anchors: str = "rgbd"  # "rgbd" | "reloc"
    seed: int = 0
    noise_t_m: float = 0.05  # reloc: coarse-pose translation error
    noise_r_deg: float = 2.0  # reloc: coarse-pose rotation error
    sampler: AnchorSamplerConfig = field(default_factory=AnchorSamplerConfig)
    outage: tuple[int, int] | None = None  # (first sequence index, number of frames) without anchors
    tge_occlusion_rel_tol: float = 0.03  # TGE correspondences: |z_proj − z_prev| ≤ tol · z_proj

    def __post_init__(self) -> None:
        if self.anchors not in ANCHOR_MODES:
            raise unknown_name_error("anchor mode", self.anchors, ANCHOR_MODES)
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"depth_eval.seed must be an int >= 0, got {self.seed!r}")
        if not (self.noise_t_m >= 0 and self.noise_r_deg >= 0):
            raise ConfigError(
                f"depth_eval.noise_t_m and noise_r_deg must be >= 0, got {self.noise_t_m}, {self.noise_r_deg}"
            )
        if self.outage is not None:
            if (
                len(self.outage) != 2
                or any(not isinstance(v, (int, np.integer)) for v in self.outage)
                or self.outage[0] < 0
                or self.outage[1] < 1
            ):
                raise ConfigError(f"depth_eval.outage must be (start >= 0, length >= 1), got {self.outage!r}")
        if not 0.0 < self.tge_occlusion_rel_tol < 1.0:
            raise ConfigError(f"depth_eval.tge_occlusion_rel_tol must be in (0, 1), got {self.tge_occlusion_rel_tol}")

    def in_outage(self, index: int) -> bool:
        """True for a sequence frame index inside the outage window."""
        return self.outage is not None and self.outage[0] <= index < self.outage[0] + self.outage[1]


# ---------------------------------------------------------------- anchors (rgbd mode)


@dataclass(frozen=True, slots=True)
class RgbdAnchors:
    """Anchors sampled from registered depth: the input set and the disjoint held-out set.

    uv: [M, 2] float32 px (pixel-centre convention), z: [M] float32 m, for the input;
    uv_heldout: [L, 2], z_heldout: [L], the withheld clean anchors.
    """

    uv: np.ndarray
    z: np.ndarray
    uv_heldout: np.ndarray
    z_heldout: np.ndarray


def sample_rgbd_anchors(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    depth_gt: np.ndarray,  # [H, W] float32 m, registered depth, 0 = invalid
    rng: np.random.Generator,
    config: AnchorSamplerConfig = AnchorSamplerConfig(),
) -> RgbdAnchors:
    """Anchors at Shi–Tomasi corners with valid registered depth (0.3–20 m), read bilinearly (a
    read counts only if every positive-weight tap is valid). A seeded permutation withholds
    round(heldout_frac · n) of them; the rest, capped at max_anchors, is the input. The two sets
    never share a detection."""
    image, depth_gt = np.asarray(image), np.asarray(depth_gt)
    if image.ndim != 3 or image.shape[2] != 3 or depth_gt.shape != image.shape[:2]:
        raise InvalidInputError(
            f"image must be [H, W, 3] and depth_gt [H, W] of the same size, got {image.shape} and {depth_gt.shape}"
        )
    gray = cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_RGB2GRAY)
    pts = cv2.goodFeaturesToTrack(
        gray,
        maxCorners=int(config.max_features),
        qualityLevel=config.feature_quality,
        minDistance=config.min_feature_distance_px,
    )
    uv = np.zeros((0, 2), np.float64) if pts is None else pts.reshape(-1, 2).astype(np.float64)
    z, ok = sample_bilinear(depth_gt, uv, valid_depth_mask(depth_gt))
    uv, z = uv[ok], z[ok]
    order = rng.permutation(len(z))
    n_held = int(round(config.heldout_frac * len(z)))
    held, inp = order[:n_held], order[n_held:][: config.max_anchors]
    return RgbdAnchors(
        uv[inp].astype(np.float32), z[inp].astype(np.float32), uv[held].astype(np.float32), z[held].astype(np.float32)
    )


# ---------------------------------------------------------------- methods


@dataclass(frozen=True, slots=True)
class FrameInputs:
    """What every method sees for one frame (shared by all methods of a run).

    index:  sequence frame index.
    image:  [H, W, 3] uint8 RGB.
    prior:  the prior's PriorOutput (P_t, floor mask, raw R_t) at [H, W].
    uv:     [M, 2] float32 px input anchors; z: [M] float32 m (M may be 0: outage / failed reloc).
    flow:   the runtime's FlowResult to the previous evaluated frame (b_t: t → t−1) at the working
            size, None on the first frame and after a cut.
    K:      [3, 3] intrinsics; T_cw: [4, 4] the pose in use (ground truth in rgbd mode, the
            refined pose in reloc mode).
    served: the runtime's FrameResult for the frame; working_size: its calibrator's (W, H).
    """

    index: int
    image: np.ndarray
    prior: PriorOutput
    uv: np.ndarray
    z: np.ndarray
    flow: FlowResult | None
    K: np.ndarray
    T_cw: np.ndarray
    served: FrameResult | None = None  # the runtime's own result for this frame (method ``ride``)
    working_size: tuple[int, int] | None = None  # (W, H) of the runtime's calibrator graph
    runtime: Runtime | None = None  # the runtime that stepped the frame (its calibrator graph)


@runtime_checkable
class DepthMethod(Protocol):
    """A depth method under evaluation. ``reset`` starts a route; ``step`` returns
    (depth [H, W] float32 m, valid [H, W] bool) for one frame, in frame order."""

    def reset(self) -> None: ...

    def step(self, inputs: FrameInputs) -> tuple[np.ndarray, np.ndarray]: ...


MethodFactory = Callable[[], DepthMethod]


class BaselineMethod:
    """A stateless per-frame baseline of ``ride.calibrate.baselines`` as a DepthMethod."""

    def __init__(self, name: str):
        self.name = name

    def reset(self) -> None:
        pass

    def step(self, inputs: FrameInputs) -> tuple[np.ndarray, np.ndarray]:
        out = run_baseline(self.name, inputs.prior.prior, inputs.prior.floor_mask, inputs.uv, inputs.z)
        return out.depth, out.valid


class UnscaledPrior:
    """Reference row: the prior P_t itself as depth (no scale), valid off the floor. Shows how
    far the relative prior is from metric before calibration."""

    def reset(self) -> None:
        pass

    def step(self, inputs: FrameInputs) -> tuple[np.ndarray, np.ndarray]:
        valid = ~inputs.prior.floor_mask
        return np.where(valid, inputs.prior.prior, np.float32(0.0)).astype(np.float32), valid


class ServedRide:
    """RIDE as served: the depth ``Runtime.step`` returned for the frame (the ONNX calibrator at
    the serving configuration, state carried by the runtime's session)."""

    def reset(self) -> None:
        pass

    def step(self, inputs: FrameInputs) -> tuple[np.ndarray, np.ndarray]:
        if inputs.served is None:
            raise ConfigError("method 'ride' needs the runtime's result (FrameInputs.served)")
        return inputs.served.depth, inputs.served.valid


class ServedSpatialOnly:
    """The paper's "robust scale + spatial decoder" baseline through the served calibrator graph:
    every frame from a fresh calibrator state (α_global = α_obs, Eq. 7), field α + δ_sp (Eq. 10),
    no memory and no δ_tmp; at the runtime's working size and applied as the runtime applies its
    field. No depth on a frame without a valid scale observation."""

    def reset(self) -> None:
        pass

    def step(self, inputs: FrameInputs) -> tuple[np.ndarray, np.ndarray]:
        runtime = inputs.runtime
        if runtime is None:
            raise ConfigError("method 'robust_scale_spatial' needs the runtime (FrameInputs.runtime)")
        H, W = inputs.image.shape[:2]
        calibrator = runtime.calibrator_for(W, H)  # the session's graph (CalibratorSet.for_frame)
        w, h = calibrator.working_size
        small = cv2.resize(inputs.image, (w, h), interpolation=cv2.INTER_AREA)
        P, floor = prior_to_working(inputs.prior.prior, inputs.prior.floor_mask, w, h)
        uv = anchors_to_working(inputs.uv, W, H, w, h)
        cal, _ = calibrator.step(small, P, floor, uv, inputs.z, None, calibrator.init_state())
        field = SimpleNamespace(
            initialised=cal.initialised and cal.obs_valid,
            alpha_global=cal.alpha_global,
            delta_sp=cal.delta_sp,
            delta_tmp=np.zeros_like(cal.delta_sp),
        )
        return apply_field(inputs.prior.prior, inputs.prior.floor_mask, field, W, H)


METHODS: dict[str, MethodFactory] = {
    "ride": ServedRide,
    "robust_scale_spatial": ServedSpatialOnly,
    "uniform_median": lambda: BaselineMethod("uniform_median"),
    "robust_scale": lambda: BaselineMethod("robust_scale"),
    "least_squares": lambda: BaselineMethod("least_squares"),
    "unscaled_prior": UnscaledPrior,
}


def register_method(name: str, factory: MethodFactory, *, overwrite: bool = False) -> None:
    """Make ``factory`` (no arguments → a fresh DepthMethod) available as ``methods=[name]``,
    e.g. the learned RIDE calibrator from ``models/`` (which ``ride`` must not import)."""
    if not isinstance(name, str) or not name:
        raise ConfigError(f"method name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise ConfigError(f"method factory for {name!r} must be callable, got {type(factory).__name__}")
    if name in METHODS and not overwrite:
        raise ConfigError(f"method {name!r} is already registered; pass overwrite=True to replace it")
    METHODS[name] = factory


def register_checkpoint_methods(checkpoint: str) -> tuple[str, ...]:
    """Register the methods of a trained torch calibrator through the ``ride.eval_methods`` entry
    point (``models.eval_method``, which needs torch); returns their names."""
    eps = [ep for ep in entry_points(group="ride.eval_methods") if ep.name == "torch"]
    if not eps:
        raise ConfigError(
            "--checkpoint needs the torch calibrator's methods, which come with the install (pip install -e '.[xfeat]')"
        )
    try:
        register = eps[0].load()
    except ImportError as e:
        raise ConfigError(f"--checkpoint needs torch: pip install -e '.[xfeat]' ({e})") from None
    return tuple(register(checkpoint))


def make_method(name: str) -> DepthMethod:
    """A fresh instance of the registered method ``name``; ConfigError with a did-you-mean hint."""
    if name not in METHODS:
        raise unknown_name_error("method", name, sorted(METHODS))
    return METHODS[name]()


# ---------------------------------------------------------------- the run


def _json_float(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else None


class _ServedFront:
    """Per-frame shared inputs from the runtime's own step: the prior, anchors and flow that
    ``Runtime.step`` computed for the frame, and its depth (method ``ride``)."""

    def __init__(self, seq, runtime: Runtime, map_id: str | None, config: DepthEvalConfig):
        self.seq, self.runtime, self.config = seq, runtime, config
        cam = seq.camera
        self.K = cam.K
        self.state = runtime.new_session(map_id, cam.K, cam.width, cam.height)

    def frame(self, i: int) -> tuple[FrameInputs, np.ndarray, RgbdAnchors | None, dict]:
        cfg = self.config
        image, depth_gt = self.seq.load_rgb(i), self.seq.load_depth(i)
        T_gt = self.seq[i].T_cw
        ts = int(round(self.seq[i].timestamp * 1e9))
        info: dict[str, Any] = {"index": int(i), "outage": cfg.in_outage(i)}
        rgbd = None
        if cfg.anchors == "rgbd":
            rgbd = sample_rgbd_anchors(image, depth_gt, np.random.default_rng([cfg.seed, i]), cfg.sampler)
            uv, z = rgbd.uv, rgbd.z
            if info["outage"]:
                uv, z = np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
                rgbd = RgbdAnchors(uv, z, rgbd.uv_heldout, rgbd.z_heldout)
            res, self.state = self.runtime.step(
                QueryFrame(image, T_gt, ts), self.state, depth_gt=depth_gt, anchors=given_anchors(uv, z, self.K, T_gt)
            )
        else:
            T_coarse = perturb_pose(T_gt, cfg.noise_t_m, cfg.noise_r_deg, np.random.default_rng([cfg.seed, i]))
            res, self.state = self.runtime.step(
                QueryFrame(image, T_coarse, ts), self.state, depth_gt=depth_gt, drop_anchors=info["outage"]
            )
            info["reloc_status"] = res.status.value
            t_err, r_err = pose_error(res.T_cw, T_gt)
            info |= {"pose_source": res.pose_source, "t_err_cm": 100 * float(t_err), "r_err_deg": float(r_err)}
        info["n_anchors"] = int(len(res.anchors_z))
        info["n_heldout"] = int(len(rgbd.z_heldout)) if rgbd is not None else 0
        info["flow_used"] = bool(res.flow_used)
        inputs = FrameInputs(
            int(i),
            image,
            res.prior,
            res.anchors_uv,
            res.anchors_z,
            res.flow,
            self.K,
            res.T_cw,
            served=res,
            working_size=self.runtime.working_size_for(image.shape[1], image.shape[0]),
            runtime=self.runtime,
        )
        return inputs, depth_gt, rgbd, info


def evaluate_depth(
    seq,  # ride.data.sequence.Sequence with depth and poses
    *,
    prior_spec: str = DEFAULT_PRIOR,  # ride.prior spec: fastdepth | onnx:PATH | map | simulated[:SEED]
    anchors: AnchorMode = "rgbd",
    methods: list[str] | tuple[str, ...] = DEFAULT_METHODS,
    gmap=None,  # GaussianMap: reloc mode and the map prior
    frames: list[int] | None = None,  # sequence indices in order; None = all
    seed: int = 0,
    noise_t_m: float = 0.05,
    noise_r_deg: float = 2.0,
    heldout_frac: float = 0.2,
    max_anchors: int = 256,
    outage: tuple[int, int] | None = None,  # (start, length) in sequence indices
    matcher: str = DEFAULT_MATCHER,  # reloc mode only
    pipeline_config: PipelineConfig | None = None,  # None = the serving defaults
    threads: int = 2,  # onnxruntime intra-op threads of the runtime
    pipeline: PipelineSettings | None = None,  # the configuration's pipeline section: the
    # runtime as served (then prior_spec, matcher,
    # pipeline_config and threads are not given)
    progress: bool = False,
    observer: Callable[[dict], None] | None = None,  # sees every method's output
) -> dict:
    """Run every method over ``frames`` on the same prior, anchors and flow; score them (module
    docstring). ``observer``, when given, is called after each method's step with
    {"index", "method", "depth", "valid", "depth_gt", "corr"} (corr: the Eq. 17 correspondences
    (b_t, m_b) to the previous evaluated frame, None on the first), for diagnostics that need
    the outputs themselves (benchmarks/tge_spectrum.py). Returns a JSON-ready dict::

        {"sequence", "prior", "anchors", "simulated_prior", "aggregation", "config",
         "frames": [{"index", "outage", "n_anchors", "n_heldout",
                     ["reloc_status", "pose_source", "t_err_cm", "r_err_deg"],
                     "methods": {name: {"abs_rel", "delta1", "coverage", "n_scored", "heldout", "tge"}}}],
         "methods": {name: {"abs_rel", "delta1", "heldout", "tge", "coverage", "outage_coverage",
                            "frames_scored", "tge_pairs"}},
         "pose": {"n", "t_err_cm_median", "r_err_deg_median", "relocalized_share", "by_source"} | None}
    """
    config = DepthEvalConfig(
        anchors=anchors,
        seed=seed,
        noise_t_m=noise_t_m,
        noise_r_deg=noise_r_deg,
        sampler=AnchorSamplerConfig(heldout_frac=heldout_frac, max_anchors=max_anchors),
        outage=None if outage is None else (int(outage[0]), int(outage[1])),
    )
    methods = list(methods)
    if not methods or len(set(methods)) != len(methods):
        raise ConfigError(f"methods must be a non-empty list of distinct names, got {methods!r}")
    impls = {name: make_method(name) for name in methods}
    if gmap is None and config.anchors == "reloc":
        raise ConfigError("reloc mode needs gmap (the metric 3DGS map)")
    if gmap is None and resolve_prior_spec(pipeline.prior if pipeline else prior_spec).partition(":")[0] == "map":
        raise ConfigError("the map prior needs gmap (the metric 3DGS map)")
    frames = list(range(len(seq))) if frames is None else seq.check_frames(frames)
    if not frames:
        raise ConfigError("frames is empty")
    maps = {} if gmap is None else {"eval": gmap}
    if pipeline is not None:  # the runtime exactly as `ride serve` builds it from the same configuration
        if pipeline_config is not None or prior_spec != DEFAULT_PRIOR or matcher != DEFAULT_MATCHER:
            raise ConfigError("pass either pipeline= or prior_spec / matcher / pipeline_config, not both")
        runtime, prior_spec = pipeline.build_runtime(maps), pipeline.prior
    else:
        runtime = Runtime(
            maps, prior=prior_spec, matcher=matcher, config=pipeline_config or PipelineConfig(), threads=threads
        )
    pipeline_config = runtime.config
    front = _ServedFront(seq, runtime, None if gmap is None else "eval", config)
    for m in impls.values():
        m.reset()

    per_frame: list[dict] = []
    prev: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    prev_ref: np.ndarray | None = None
    prev_T_cw: np.ndarray | None = None
    simulated = runtime.prior.kind == "simulated"
    for i in tqdm(frames, desc=f"eval {config.anchors}", disable=not progress, leave=False):
        inputs, depth_gt, rgbd, info = front.frame(i)
        simulated |= bool(inputs.prior.simulated)
        T_gt = seq[i].T_cw
        corr = None
        if prev_ref is not None:  # Eq. 17 correspondences from reference depth and GT poses
            corr = flow_from_depth(
                depth_gt,
                front.K,
                prev_T_cw,
                invert_pose(T_gt),
                depth_prev=prev_ref,
                occlusion_rel_tol=config.tge_occlusion_rel_tol,
            )
        info["methods"] = {}
        for name, method in impls.items():
            depth, valid = method.step(inputs)
            depth, valid = _check_output(name, depth, valid, depth_gt.shape)
            fm = frame_metrics(depth, valid, depth_gt)
            ho = heldout_error(depth, valid, rgbd.uv_heldout, rgbd.z_heldout) if rgbd is not None else None
            tg = None
            if corr is not None:
                d0, v0 = prev[name]
                tg = tge(depth, d0, valid, v0, depth_gt, prev_ref, corr[0], corr[1], None)
            info["methods"][name] = {
                "abs_rel": _json_float(fm["abs_rel"]),
                "delta1": _json_float(fm["delta1"]),
                "coverage": _json_float(fm["coverage"]),
                "n_scored": fm["n_scored"],
                "heldout": _json_float(ho),
                "tge": _json_float(tg),
            }
            prev[name] = (depth, valid)
            if observer is not None:
                observer(
                    {"index": i, "method": name, "depth": depth, "valid": valid, "depth_gt": depth_gt, "corr": corr}
                )
        prev_ref, prev_T_cw = depth_gt, T_gt
        per_frame.append(info)
        log.debug("frame %d: %d anchors", i, info["n_anchors"])

    summary = {
        name: _aggregate(name, per_frame, config.anchors == "rgbd", config.outage is not None) for name in methods
    }
    return {
        "sequence": str(getattr(seq, "root", "")),
        "prior": prior_spec,
        "served": served_record(runtime, prior_spec),
        "anchors": config.anchors,
        "simulated_prior": bool(simulated),
        "aggregation": AGGREGATION,
        "config": {
            "seed": seed,
            "noise_t_m": noise_t_m,
            "noise_r_deg": noise_r_deg,
            "heldout_frac": heldout_frac,
            "max_anchors": max_anchors,
            "outage": list(config.outage) if config.outage else None,
            "matcher": runtime.matcher_name if config.anchors == "reloc" else None,
            "xfeat_top_k": getattr(runtime.matcher, "top_k", None) if config.anchors == "reloc" else None,
            "matcher_resize_max_px": (pipeline_config.matcher.resize_max_px if config.anchors == "reloc" else None),
            "reloc_second_pass": pipeline_config.localizer.second_pass if config.anchors == "reloc" else None,
            "n_frames": len(frames),
            "tge_occlusion_rel_tol": config.tge_occlusion_rel_tol,
        },
        "frames": per_frame,
        "methods": summary,
        "pose": pose_summary(per_frame) if config.anchors == "reloc" else None,
    }


def pose_summary(per_frame: list[dict]) -> dict:
    """Pose error against ground truth over all frames (relocalized, tracked or left coarse) and
    per source, with the share of frames that relocalized."""

    def stats(rows: list[dict]) -> dict:
        return {
            "n": len(rows),
            "t_err_cm_median": float(np.median([r["t_err_cm"] for r in rows])) if rows else None,
            "r_err_deg_median": float(np.median([r["r_err_deg"] for r in rows])) if rows else None,
        }

    sources = sorted({f["pose_source"] for f in per_frame})
    return {
        **stats(per_frame),
        "relocalized_share": sum(f["pose_source"] == "reloc" for f in per_frame) / max(len(per_frame), 1),
        "by_source": {s: stats([f for f in per_frame if f["pose_source"] == s]) for s in sources},
    }


def served_record(runtime: Runtime, prior_spec: str) -> dict:
    """What ran: the path (the runtime's step), the prior as resolved, the calibrator graph, the
    pipeline configuration and, where the runtime reports it, the identity of what it serves."""
    identity = getattr(runtime, "identity", None)
    return {
        "path": "ride.runtime.pipeline.step",
        "prior_spec": prior_spec,
        "prior_resolved": resolve_prior_spec(prior_spec),
        "prior_kind": runtime.prior.kind,
        "calibrator_working_size": list(runtime.working_size),
        "calibrator_sizes": [list(wh) for wh in runtime.calibrators.sizes],
        "calibrator_aspect": runtime.calibrators.policy,
        "pipeline_config": asdict(runtime.config),
        "identity": identity.to_dict() if identity is not None else None,
    }


def _check_output(name: str, depth, valid, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    depth, valid = np.asarray(depth), np.asarray(valid, dtype=bool)
    if depth.shape != shape or valid.shape != shape:
        raise InvalidInputError(
            f"method {name!r} returned depth {depth.shape} and valid {valid.shape}, expected {shape}"
        )
    # A method's non-finite or non-positive pixels are not valid output (no NaN crosses the boundary).
    valid = valid & np.isfinite(depth) & (depth > 0)
    return np.where(valid, depth, 0.0).astype(np.float32), valid


def _aggregate(name: str, per_frame: list[dict], rgbd: bool, has_outage: bool) -> dict:
    rows = [f["methods"][name] for f in per_frame]
    n = [r["n_scored"] for r in rows]
    nan = float("nan")
    out_rows = [r for f, r in zip(per_frame, rows) if f["outage"]]
    tges = [r["tge"] for r in rows if r["tge"] is not None]
    return {
        "abs_rel": _json_float(pooled_mean([nan if r["abs_rel"] is None else r["abs_rel"] for r in rows], n)),
        "delta1": _json_float(pooled_mean([nan if r["delta1"] is None else r["delta1"] for r in rows], n)),
        "heldout": _mean([r["heldout"] for r in rows]) if rgbd else None,
        "tge": _mean(tges),
        "coverage": _mean([r["coverage"] for r in rows]),
        "outage_coverage": _mean([r["coverage"] for r in out_rows]) if has_outage and out_rows else None,
        "frames_scored": int(sum(1 for x in n if x > 0)),
        "tge_pairs": len(tges),
    }


def format_table(result: dict) -> str:
    """The summary of ``evaluate_depth`` as a text table (one row per method)."""

    def f(x: float | None, scale: float = 1.0, fmt: str = "{:.4f}") -> str:
        return "-" if x is None else fmt.format(x * scale)

    head = (
        f"{result['sequence']}  prior={result['prior']}  anchors={result['anchors']}  "
        f"frames={len(result['frames'])}"
        + ("  [SIMULATED PRIOR: ground truth through an error model]" if result["simulated_prior"] else "")
    )
    lines = [
        head,
        f"{'method':<18} {'AbsRel':>8} {'delta1':>8} {'heldout':>8} {'TGE':>8} {'cov':>7} {'outage cov':>10}",
    ]
    for name, m in result["methods"].items():
        lines.append(
            f"{name:<18} {f(m['abs_rel']):>8} {f(m['delta1']):>8} {f(m['heldout']):>8} {f(m['tge']):>8} "
            f"{f(m['coverage'], fmt='{:.3f}'):>7} {f(m['outage_coverage'], fmt='{:.3f}'):>10}"
        )
    lines.append(f"({result['aggregation']})")
    pose = result.get("pose")
    if pose:
        lines.append(
            f"pose over all {pose['n']} frames: {pose['t_err_cm_median']:.2f} cm / {pose['r_err_deg_median']:.3f}° "
            f"median, {100 * pose['relocalized_share']:.0f} % relocalized"
            + "".join(
                f"; {s} {v['n']}: {v['t_err_cm_median']:.2f} cm / {v['r_err_deg_median']:.3f}°"
                for s, v in pose["by_source"].items()
            )
        )
    return "\n".join(lines)
