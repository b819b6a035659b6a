"""The streaming runtime: one causal step per frame over explicit session state.

    step(frame, state, runtime) -> (FrameResult, state')

composes renderer → matcher → localizer (``ride.reloc``) → prior (``ride.prior``) → flow
(``ride.flow``) → calibrator (``ride.calibrate.calibrator``, onnxruntime) for one frame of one
route. ``Runtime`` holds everything loaded once (maps, matcher, prior network, calibrator graph)
and serves any number of ``SessionState``s; a state holds everything carried from frame t−1 to
t (ARCHITECTURE.md §5) and nothing else, so a route can be snapshotted (``to_bytes``), resumed
or moved to another replica. Nothing here imports torch.

Resolutions. The query frame keeps its own size (K is for it) through relocalization and the
prior. The calibrator runs at the working size of its graph (manifest, e.g. 320×240): image
area-resized, log P area-resized, a working pixel is floor when any of its source pixels is,
anchors mapped by u' = s(u + 0.5) − 0.5, flow computed between the working-size images. Its
calibration field α_global + δ_sp + δ_tmp (smooth by construction, Eq. 10 and 14) is
bilinearly upsampled and applied to the full-resolution prior, D = P · exp(field) (Eq. 15), so
the output keeps the prior's full-resolution structure.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ride.calibrate.calibrator import ONNX_NAME as CALIBRATOR_ONNX
from ride.calibrate.calibrator import STATE_FIELDS as CALIBRATOR_STATE_FIELDS
from ride.calibrate.calibrator import CalibratorRuntime, CalibratorSet
from ride.errors import InvalidInputError, quoted
from ride.flow import FlowConfig, FlowResult, compute_flow, detect_cut
from ride.geometry import invert_pose
from ride.paths import ARTIFACTS
from ride.prior import DEFAULT_PRIOR, make_prior
from ride.prior.base import FrameContext, PriorOutput, resolve_prior_spec
from ride.reloc import Anchors, LocalizerConfig, RelocResult, RelocStatus, relocalize
from ride.reloc.matching import DEFAULT_MATCHER, MatcherConfig, make_matcher
from ride.reloc.matching.base import MIN_IMAGE_SIDE_PX as MIN_MATCH_SIDE_PX
from ride.reloc.pnp import PoseQuality
from ride.reloc.tracking import TrackingConfig, plan, seed_points, surface_anchors, to_gray, track_anchors
from ride.render.gaussians import GaussianMap
from ride.robot.camera import CameraModel, Rectifier, make_rectifier
from ride.runtime.identity import ServedIdentity, identify
from ride.runtime.state import STATE_FORMAT, STATE_VERSION, SessionState  # noqa: F401 (re-exported)
from ride.validation import (
    MIN_IMAGE_SIDE_PX,
    validate_frame_size,
    validate_K,
    validate_pose,
    validate_rgb,
    validate_timestamp_ns,
)

PACKAGED_CALIBRATOR = ARTIFACTS / "calibrator"
SERVING_RENDER_SCALE = 0.6


@dataclass(frozen=True, slots=True, kw_only=True)
class PipelineConfig:
    """Per-runtime settings of the frame step."""

    # serving renders at 0.6 of the frame and upsamples for matching: on 640×480 ICL frames 196 vs 221 ms
    # per frame with equal or better poses (docs/runtime.md); ride reloc eval keeps full-size renders
    localizer: LocalizerConfig = field(default_factory=lambda: LocalizerConfig(render_scale=SERVING_RENDER_SCALE))
    flow: FlowConfig = field(default_factory=FlowConfig)
    # between relocalizations the pose comes from the last anchors tracked into the frame
    # (ride.reloc.tracking); disabled, every frame relocalizes (the paper)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)  # the runtime's matcher settings
    cut_resets_flow: bool = True  # a detected cut (ride.flow.detect_cut) counts as missing flow
    overlap: bool = True  # run the flow, and the prior when it does not need the refined pose (learned
    # priors), beside relocalization or tracking and beside each other; same results, less latency


@dataclass(frozen=True, slots=True)
class QueryFrame:
    """One frame from a robot: RGB image, the coarse world → camera pose, its capture time."""

    image: np.ndarray  # [H, W, 3] uint8 RGB at the session's size
    T_cw_coarse: np.ndarray  # [4, 4] world → camera, metres
    timestamp_ns: int  # strictly increasing within a session


@dataclass(frozen=True, slots=True)
class FrameResult:
    """What one step returns. Depth is metres at the frame's size, 0 where ``valid`` is False."""

    index: int  # frame index within the session
    timestamp_ns: int
    T_cw: np.ndarray  # [4, 4] refined world → camera (the coarse pose when status is not OK)
    status: RelocStatus
    message: str
    quality: PoseQuality | None  # inliers, reprojection error, 6×6 REP-103 covariance
    anchors_uv: np.ndarray  # [M, 2] float32 px
    anchors_z: np.ndarray  # [M] float32 m
    anchors_reliability: np.ndarray  # [M] float32 η in [0, 1]
    depth: np.ndarray  # [H, W] float32 m
    valid: np.ndarray  # [H, W] bool
    alpha_global: float  # log scale of the memory (Eq. 9)
    scale_initialised: bool  # False until the first valid scale observation
    alpha_obs: float | None  # this frame's observation (Eq. 7), None when not valid
    flow_used: bool  # False on the first frame, after a cut or without a previous image
    timings_ms: dict[str, float]  # render, match, pnp, reloc, prior, flow, calibrator, total
    relocalized: bool = True  # True when this frame ran render + match + PnP against the map
    pose_source: str = "reloc"  # reloc | track (anchors tracked from the last frame) | given (caller) | coarse
    cpu_ms: dict[str, float] = field(default_factory=dict)  # thread CPU per stage, same keys as timings_ms
    rectified: bool = False  # the frame was undistorted (the session has lens distortion): pose, anchors
    # and depth are in the rectified camera, K without distortion
    prior: PriorOutput | None = None  # this frame's P_t, floor mask and R_t at [H, W] (what the calibrator saw)
    flow: FlowResult | None = None  # b_t to the previous frame at the working size, None when not used


class Runtime:
    """Models loaded once, shared by every session: maps by id, the matcher, the prior backend
    and the calibrator graph. ``step`` reads a session's state and returns a new one; the
    runtime keeps nothing per session."""

    def __init__(
        self,
        maps: dict[str, GaussianMap],
        *,
        prior: str = DEFAULT_PRIOR,
        matcher: str = DEFAULT_MATCHER,
        calibrator_dir: str | Path = PACKAGED_CALIBRATOR,
        config: PipelineConfig = PipelineConfig(),
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
        threads: int = 2,
        prior_qdq: str = "float",
        calibrator_aspect: str = "fixed",
    ):
        # Without maps the runtime cannot relocalize: every frame must bring its anchors (evaluation
        # with depth-sensor anchors, or a robot whose own localizer supplies them).
        self.maps = dict(maps)
        self.config = config
        self.prior_spec = prior
        # ``threads`` sizes every onnxruntime session of the runtime (prior, XFeat, calibrator)
        # unless the matcher's own setting says otherwise; ``prior_qdq`` is how a quantized ONNX
        # prior runs (ride.prior.onnx_prior: exact | float | fused) unless its spec names a mode
        onnx_prior = resolve_prior_spec(prior).startswith("onnx:")
        self.prior = make_prior(prior, intra_op_threads=threads, qdq=prior_qdq) if onnx_prior else make_prior(prior)
        self.matcher_name = matcher
        mcfg = (
            config.matcher if config.matcher.onnx_threads is not None else replace(config.matcher, onnx_threads=threads)
        )
        self.matcher = make_matcher(matcher, mcfg)
        # the calibrator at the working sizes it was exported at: ``calibrator_aspect`` fixed runs
        # every session at the primary size, nearest at the size nearest its frame's aspect ratio
        self.calibrators = CalibratorSet(
            calibrator_dir, policy=calibrator_aspect, providers=providers, intra_op_threads=threads
        )
        self.calibrator = self.calibrators.primary
        # what this runtime serves, by content hash: reported by the service, written into every snapshot
        self.identity: ServedIdentity = identify(
            maps=self.maps,
            prior_spec=prior,
            prior=self.prior,
            matcher=self.matcher,
            calibrator_onnx=self.calibrator.model_dir / CALIBRATOR_ONNX,
            calibrator_manifest=self.calibrator.manifest,
            calibrator_graphs=tuple(g.manifest["onnx_sha256"] for g in self.calibrators.graphs.values()),
        )
        self.working_size = self.calibrator.working_size  # (W, H) of the primary graph
        # two workers: a frame's prior and its flow run beside each other and beside that frame's
        # relocalization or tracking (numba, OpenCV and onnxruntime release the GIL); shared by all
        # sessions, each step waits for its own jobs
        self._side = ThreadPoolExecutor(max_workers=2, thread_name_prefix="ride-side") if config.overlap else None
        self._rectifiers: dict[tuple, Rectifier] = {}  # by camera (Runtime.rectifier)
        self._rectifiers_lock = threading.Lock()

    def new_session(
        self,
        map_id: str | None,
        K: np.ndarray,
        width: int,
        height: int,
        *,
        reloc_phase: int = 0,
        distortion_model: str = "",
        distortion: np.ndarray | None = None,
    ) -> SessionState:
        """The state at the start of a route on map ``map_id`` with frames of width×height and K.
        ``map_id`` is None only on a runtime without maps, whose frames bring their own anchors.
        Each side must lie in MIN_MATCH_SIDE_PX..MAX_IMAGE_SIDE_PX on a map (its frames are
        matched against renders), MIN_IMAGE_SIDE_PX..MAX_IMAGE_SIDE_PX without one, and K must fit
        the size (``ride.validation``); every transport creates its sessions here.

        ``reloc_phase`` (≥ 0, taken modulo tracking.reloc_interval) brings the route's first
        scheduled relocalization that many frames early, so that routes started together do not
        relocalize on the same frames: a replica numbers its sessions' phases 0, 1, 2, …
        (service.sessions).

        ``distortion_model`` and ``distortion`` are the lens distortion of the frames as ROS
        CameraInfo states it (``ride.robot.camera``: plumb_bob, rational_polynomial, equidistant);
        with non-zero coefficients every frame is undistorted to K before the step (the maps are
        computed once, ``rectifier``) and every result is in that rectified camera."""
        if map_id is None and self.maps:
            raise InvalidInputError(f"a session needs a map; this runtime has {sorted(self.maps)}")
        if map_id is not None and map_id not in self.maps:
            raise InvalidInputError(f"unknown map {quoted(map_id)}; this runtime has {sorted(self.maps)}")
        min_side = MIN_MATCH_SIDE_PX if map_id is not None else MIN_IMAGE_SIDE_PX
        width, height = validate_frame_size(width, height, "session frame", min_side_px=min_side)
        if not (isinstance(reloc_phase, (int, np.integer)) and reloc_phase >= 0):
            raise InvalidInputError(f"reloc_phase must be an integer >= 0, got {reloc_phase!r}")
        K = validate_K(K, width, height)
        D = None
        if distortion is not None and np.any(np.asarray(distortion, np.float64) != 0):
            camera = CameraModel(K=K, D=distortion, distortion_model=distortion_model, width=width, height=height)
            D, distortion_model = camera.D, camera.distortion_model
        return SessionState(
            map_id=map_id,
            K=K,
            width=width,
            height=height,
            identity=self.identity.for_session(map_id),
            prior_state=self.prior.init_state(),
            calibrator=self.calibrator_for(width, height).init_state(),
            since_reloc=int(reloc_phase) % self.config.tracking.reloc_interval,  # held until the first refined pose
            distortion_model=distortion_model if D is not None else "",
            distortion=D,
        )

    def check_state(self, state: SessionState) -> SessionState:
        """Refuse a decoded snapshot this runtime cannot continue, before any session exists: an
        unknown map, a frame size or K ``new_session`` would refuse, a previous image or
        calibrator state of other shapes than this runtime's (InvalidInputError: the frames after
        would all fail), other weights or another map (IdentityMismatchError naming each field
        that differs). Returns ``state``."""
        if (state.map_id is None) != (not self.maps) or (state.map_id is not None and state.map_id not in self.maps):
            raise InvalidInputError(
                f"session state is on map {quoted(state.map_id)}; this runtime has {sorted(self.maps)}"
            )
        self.identity.check(state.identity, state.map_id)
        min_side = MIN_MATCH_SIDE_PX if state.map_id is not None else MIN_IMAGE_SIDE_PX
        validate_frame_size(state.width, state.height, "session state frame", min_side_px=min_side)
        validate_K(state.K, state.width, state.height)
        calibrator = self.calibrator_for(state.width, state.height)
        Wc, Hc = calibrator.working_size
        if state.prev_image is not None and (
            state.prev_image.dtype != np.uint8 or state.prev_image.shape != (Hc, Wc, 3)
        ):
            raise InvalidInputError(
                f"session state prev_image is {state.prev_image.dtype} {state.prev_image.shape}; this runtime's "
                f"working size needs uint8 {(Hc, Wc, 3)}"
            )
        if state.calibrator is not None:
            want = calibrator.init_state()
            got = {f: getattr(state.calibrator, f).shape for f in CALIBRATOR_STATE_FIELDS}
            need = {f: getattr(want, f).shape for f in CALIBRATOR_STATE_FIELDS}
            if got != need:
                raise InvalidInputError(
                    f"session state calibrator arrays are {got}; this runtime's calibrator needs {need}"
                )
        return state

    def calibrator_for(self, width: int, height: int) -> CalibratorRuntime:
        """The calibrator graph of a session with width×height frames (``CalibratorSet.for_frame``)."""
        return self.calibrators.for_frame(width, height)

    def working_size_for(self, width: int, height: int) -> tuple[int, int]:
        """(W, H) the calibrator of a session with width×height frames works at."""
        return self.calibrator_for(width, height).working_size

    def rectifier(self, state: SessionState) -> Rectifier:
        """The undistortion of a session's camera (its K, distortion model and coefficients) to the
        same K without distortion, computed once per camera and shared by its sessions."""
        key = (state.distortion_model, state.distortion.tobytes(), state.K.tobytes(), state.width, state.height)
        with self._rectifiers_lock:
            r = self._rectifiers.get(key)
            if r is None:
                camera = CameraModel(
                    K=state.K,
                    D=state.distortion,
                    distortion_model=state.distortion_model,
                    width=state.width,
                    height=state.height,
                )
                r = self._rectifiers[key] = make_rectifier(camera)
                while len(self._rectifiers) > 64:  # a bound: cameras of sessions long gone
                    self._rectifiers.pop(next(iter(self._rectifiers)))
            return r

    def restore(self, data: bytes) -> SessionState:
        """``SessionState.from_bytes`` checked by ``check_state``: a snapshot this runtime may continue."""
        return self.check_state(SessionState.from_bytes(data))

    def step(
        self,
        frame: QueryFrame,
        state: SessionState,
        *,
        depth_gt: np.ndarray | None = None,
        anchors: Anchors | None = None,
        drop_anchors: bool = False,
    ) -> tuple[FrameResult, SessionState]:
        return step(frame, state, self, depth_gt=depth_gt, anchors=anchors, drop_anchors=drop_anchors)


def check_frame(frame: QueryFrame, state: SessionState) -> tuple[np.ndarray, np.ndarray, int]:
    """The one validation layer of a frame against its session: (image, T_cw_coarse, timestamp)."""
    image = validate_rgb(frame.image, "image")
    if image.shape[:2] != (state.height, state.width):
        raise InvalidInputError(
            f"image is {image.shape[1]}x{image.shape[0]}, the session's frames are {state.width}x{state.height}"
        )
    T = validate_pose(frame.T_cw_coarse, "T_cw_coarse")
    ts = validate_timestamp_ns(frame.timestamp_ns)
    if state.last_timestamp_ns is not None and int(ts) <= state.last_timestamp_ns:
        raise InvalidInputError(f"timestamp_ns {int(ts)} does not increase (last frame: {state.last_timestamp_ns})")
    return image, T, int(ts)


def step(
    frame: QueryFrame,
    state: SessionState,
    runtime: Runtime,
    *,
    depth_gt: np.ndarray | None = None,
    anchors: Anchors | None = None,
    drop_anchors: bool = False,
) -> tuple[FrameResult, SessionState]:
    """One frame of one route. ``state`` is never modified; a rejected frame (InvalidInputError)
    leaves the session exactly where it was. ``depth_gt`` only feeds a ``simulated`` prior.

    ``anchors`` given: the frame's metric anchors come from the caller (e.g. a depth sensor) and
    ``frame.T_cw_coarse`` is taken as the pose; nothing is rendered or matched. ``drop_anchors``:
    relocalize as usual but give the calibrator no anchors (an anchor outage; the memory carries
    the scale).

    Without caller anchors the pose comes from tracking the last frame's anchors into this one
    (``ride.reloc.tracking``) when the schedule allows and the tracked pose passes its checks,
    else from relocalization against the map; ``FrameResult.pose_source`` says which."""
    t_start, c_start = time.perf_counter(), time.process_time()
    image, T_coarse, ts = check_frame(frame, state)
    rectified = state.distortion is not None
    if rectified:  # the session's maps, computed once; everything below is in the rectified camera
        image = runtime.rectifier(state).rectify(image)
    if anchors is None and state.map_id is None:
        raise InvalidInputError("this session has no map: each frame must bring its anchors")
    gmap = runtime.maps.get(state.map_id) if state.map_id is not None else None
    cfg = runtime.config
    timings: dict[str, float] = {}
    # process CPU per stage is exact only when the stages run one after another (overlap off) in
    # a process stepping one session; otherwise only the step's total is reported
    cpu: dict[str, float] = {}
    serial = runtime._side is None

    def cpu_since(c0: float) -> float:
        return (time.process_time() - c0) * 1e3

    calibrator = runtime.calibrator_for(state.width, state.height)
    Wc, Hc = calibrator.working_size
    small = cv2.resize(image, (Wc, Hc), interpolation=cv2.INTER_AREA)

    def run_prior(T_cw: np.ndarray) -> tuple:
        t0, c0 = time.perf_counter(), time.process_time()
        ctx = FrameContext(index=state.frame_index, gmap=gmap, T_cw=T_cw, K=state.K, depth_gt=depth_gt)
        out = runtime.prior.run(image, state.prior_state, frame_ctx=ctx)
        if serial:
            cpu["prior"] = cpu_since(c0)
        return out, (time.perf_counter() - t0) * 1e3

    def run_flow() -> tuple:
        t0, c0 = time.perf_counter(), time.process_time()
        flow: FlowResult | None = None
        if state.prev_image is not None:
            flow = compute_flow(small, state.prev_image, cfg.flow)
            if cfg.cut_resets_flow and detect_cut(flow, cfg.flow):
                flow = None
        if serial:
            cpu["flow"] = cpu_since(c0)
        return flow, (time.perf_counter() - t0) * 1e3

    # The flow needs nothing of this frame's pose: it runs beside relocalization or tracking. So
    # does a prior that does not need the refined pose; the map prior runs after relocalization.
    side_prior = side_flow = None
    if runtime._side is not None:
        side_flow = runtime._side.submit(run_flow)
        if runtime.prior.kind != "map" and anchors is None:
            side_prior = runtime._side.submit(run_prior, T_coarse)
    c0 = time.process_time()
    gray = to_gray(image, cfg.tracking.normalize) if cfg.tracking.enabled and anchors is None else None
    source = "given"
    if anchors is None:
        reloc, source, track_points = _locate(image, gray, T_coarse, gmap, state, runtime, timings)
    else:
        reloc, track_points = _given_anchors(anchors, T_coarse), None
    if serial:
        cpu["track" if source == "track" else "reloc"] = cpu_since(c0)
    feed = not drop_anchors and (source != "track" or cfg.tracking.feed_anchors)
    calib_anchors = reloc.anchors if feed else Anchors.empty()
    (prior_out, prior_state), timings["prior"] = side_prior.result() if side_prior else run_prior(reloc.T_cw)
    flow, timings["flow"] = side_flow.result() if side_flow else run_flow()

    t0, c0 = time.perf_counter(), time.process_time()
    P_small, floor_small = prior_to_working(prior_out.prior, prior_out.floor_mask, Wc, Hc)
    uv_small = anchors_to_working(calib_anchors.uv, state.width, state.height, Wc, Hc)
    cal, cal_state = calibrator.step(small, P_small, floor_small, uv_small, calib_anchors.z, flow, state.calibrator)
    depth, valid = apply_field(prior_out.prior, prior_out.floor_mask, cal, state.width, state.height)
    timings["calibrator"] = (time.perf_counter() - t0) * 1e3
    timings["total"] = (time.perf_counter() - t_start) * 1e3
    if serial:
        cpu["calibrator"] = cpu_since(c0)
    cpu["total"] = cpu_since(c_start)

    result = FrameResult(
        index=state.frame_index,
        timestamp_ns=ts,
        T_cw=reloc.T_cw,
        status=reloc.status,
        message=reloc.message,
        quality=reloc.quality,
        anchors_uv=calib_anchors.uv,
        anchors_z=calib_anchors.z,
        anchors_reliability=cal.eta,
        depth=depth,
        valid=valid,
        alpha_global=float(cal.alpha_global),
        scale_initialised=bool(cal.initialised),
        alpha_obs=float(cal.alpha_obs) if cal.obs_valid else None,
        flow_used=flow is not None,
        timings_ms=timings,
        relocalized=source == "reloc",
        pose_source=source if reloc.ok else "coarse",
        cpu_ms=cpu,
        rectified=rectified,
        prior=prior_out,
        flow=flow,
    )
    tracked = reloc.ok and source in ("reloc", "track") and gray is not None
    points = track_points  # tracked into the next frame
    new_state = replace(
        state,
        frame_index=state.frame_index + 1,
        last_timestamp_ns=ts,
        T_cw_last=reloc.T_cw if reloc.ok else state.T_cw_last,
        prev_image=small,
        prior_state=prior_state,
        calibrator=cal_state,
        track_gray=gray if tracked else None,
        track_points=points if tracked else None,
        map_points=(_surface(reloc) if source == "reloc" else state.map_points) if tracked else None,
        # a relocalization restarts the count, except that the route's phase (new_session) stands
        # until its first refined pose
        since_reloc=state.since_reloc + 1 if source == "track" else state.since_reloc if state.T_cw_last is None else 0,
        reloc_points=(len(points) if source == "reloc" else state.reloc_points) if tracked else 0,
    )
    return result, new_state


def _surface(reloc: RelocResult) -> Anchors:
    """A relocalization's sampled map surface as points to warp (only ``p_w`` is used)."""
    p_w = reloc.surface if reloc.surface is not None else reloc.anchors.p_w
    n = len(p_w)
    return Anchors(np.zeros((n, 2), np.float32), np.zeros(n, np.float32), np.ones(n, np.float32), p_w)


def _locate(
    image: np.ndarray,
    gray: np.ndarray | None,
    T_coarse: np.ndarray,
    gmap: GaussianMap,
    state: SessionState,
    runtime: Runtime,
    timings: dict[str, float],
) -> tuple[RelocResult, str, Anchors | None]:
    """This frame's pose and anchors: tracked from the last frame when ``plan`` allows it and the
    tracked pose passes its checks, else relocalized against the map. (result, "track" | "reloc")."""
    cfg = runtime.config
    has_track = gray is not None and state.track_points is not None and state.track_gray is not None
    why = plan(cfg.tracking, has_track=has_track and state.T_cw_last is not None, since_reloc=state.since_reloc)
    if why is None:
        tr = track_anchors(
            state.track_gray,
            gray,
            state.track_points,
            state.reloc_points,
            state.T_cw_last,
            T_coarse,
            state.K,
            cfg.tracking,
            max_jump_m=cfg.localizer.max_jump_m,
            max_jump_deg=cfg.localizer.max_jump_deg,
        )
        timings["track"] = tr.ms
        if tr.ok:
            # the calibrator's anchors: the map surface sampled at the last relocalization, seen
            # from the tracked pose
            anchors = surface_anchors(
                state.map_points.p_w,
                tr.T_cw,
                state.K,
                state.width,
                state.height,
                k=cfg.localizer.anchors.max_anchors,
                seed=state.frame_index,
            )
            msg = f"{tr.message}; {len(anchors)} anchors from the map surface at the tracked pose"
            reloc = RelocResult(tr.T_cw, T_coarse, RelocStatus.OK, msg, anchors, tr.quality, {})
            return reloc, "track", tr.anchors
        why = f"tracking failed: {tr.message}"
    reloc = relocalize(image, T_coarse, gmap, state.K, runtime.matcher, cfg.localizer)
    # the points tracked into the next frame: the matched anchors moved onto their pixels' rays
    seeds = seed_points(reloc.anchors, reloc.T_cw, state.K) if reloc.ok and cfg.tracking.enabled else None
    if reloc.ok and cfg.tracking.enabled and cfg.tracking.surface_on_reloc and reloc.surface is not None:
        surf = surface_anchors(
            reloc.surface,
            reloc.T_cw,
            state.K,
            state.width,
            state.height,
            k=cfg.localizer.anchors.max_anchors,
            seed=state.frame_index,
        )
        reloc = replace(reloc, anchors=surf)
    timings.update({k: v for k, v in reloc.timings_ms.items() if k != "total"})
    timings["reloc"] = reloc.timings_ms["total"]
    if cfg.tracking.enabled:
        reloc = replace(reloc, message=f"{reloc.message} (relocalized: {why})")
    return reloc, "reloc", seeds


def given_anchors(
    uv: np.ndarray,  # [M, 2] px at the frame's pixels
    z: np.ndarray,  # [M] m, z-depth in the frame's camera
    K: np.ndarray,  # [3, 3]
    T_cw: np.ndarray,  # [4, 4] the frame's pose
) -> Anchors:
    """Anchors measured by the caller (a depth sensor, an evaluation protocol), with their world
    points for a complete ``Anchors``; InvalidInputError naming the problem for bad arrays."""
    uv = np.asarray(uv, np.float32)
    z = np.asarray(z, np.float32)
    if uv.ndim != 2 or uv.shape[1:] != (2,) or z.shape != (uv.shape[0],):
        raise InvalidInputError(f"anchors must be uv [M, 2] and z [M], got {uv.shape} and {z.shape}")
    if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(z)) and np.all(z > 0)):
        raise InvalidInputError("anchors must be finite with z > 0")
    rays = np.linalg.solve(K, np.vstack([uv.T.astype(np.float64), np.ones(len(z))]))
    p_c = rays * z.astype(np.float64)
    T_wc = invert_pose(T_cw)
    p_w = (T_wc[:3, :3] @ p_c + T_wc[:3, 3:4]).T.astype(np.float32)
    return Anchors(uv=uv, z=z, score=np.ones(len(z), np.float32), p_w=p_w)


def _given_anchors(anchors: Anchors, T_cw: np.ndarray) -> RelocResult:
    """A frame whose anchors and pose the caller supplied, in the shape of a relocalization result."""
    return RelocResult(
        T_cw=T_cw,
        T_cw_coarse=T_cw,
        status=RelocStatus.OK,
        message=f"{len(anchors)} anchors given by the caller; relocalization skipped",
        anchors=anchors,
        quality=None,
        timings_ms={},
    )


def anchors_to_working(
    uv: np.ndarray,  # [M, 2] px at the frame's size
    width: int,
    height: int,  # the frame's size
    w: int,
    h: int,  # the working size
) -> np.ndarray:
    """Anchor pixels at the working size, u' = s(u + 0.5) − 0.5 (pixel centres). [M, 2] float32."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    sx, sy = w / width, h / height
    return np.stack([sx * (uv[:, 0] + 0.5) - 0.5, sy * (uv[:, 1] + 0.5) - 0.5], 1).astype(np.float32)


def prior_to_working(prior: np.ndarray, floor: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """P_t and its floor mask at the working size: log P area-averaged, floor where any source
    pixel is floor (1/ζ is a placeholder and must not leak into a working pixel's average)."""
    log_p = cv2.resize(np.log(prior).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    floor_frac = cv2.resize(floor.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return np.exp(log_p).astype(np.float32), floor_frac > 0


def apply_field(
    prior: np.ndarray,
    floor: np.ndarray,
    cal: Any,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 15 at the frame's size: the working-size field α + δ_sp + δ_tmp upsampled
    bilinearly (half-pixel centres) onto the full-resolution prior."""
    if not cal.initialised:
        return np.zeros((height, width), np.float32), np.zeros((height, width), bool)
    field_small = (np.float32(cal.alpha_global) + cal.delta_sp + cal.delta_tmp).astype(np.float32)
    field_full = cv2.resize(field_small, (width, height), interpolation=cv2.INTER_LINEAR)
    with np.errstate(over="ignore", invalid="ignore"):
        depth = (prior * np.exp(field_full)).astype(np.float32)
    valid = ~floor & np.isfinite(depth) & (depth > 0)
    return np.where(valid, depth, np.float32(0.0)), valid
