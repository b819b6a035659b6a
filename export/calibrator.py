"""``RideCalibrator.step`` → ``calibrator.onnx`` + ``manifest.json`` for ``ride.calibrate.calibrator``.

    export_calibrator(model_or_checkpoint, OUT)       # or: python -m export.calibrator --checkpoint CK --out OUT

The graph is one causal step with the recurrent state as explicit inputs and outputs, flat
tensors in the order of ``ride.calibrate.calibrator.INPUT_NAMES`` / ``OUTPUT_NAMES`` (the
contract lives in the core so that the runtime needs no torch). Missing flow is zero flow,
zero confidence and in_bounds False, which is exactly ``flow=None`` (tested bit for bit).

Exporter: ``torch.onnx.export(dynamo=True)`` (the torch.export-based exporter; every op of the
step translates, incl. sort, topk, scatter_add, grid_sample, unfold and replicate padding). It
emits opset ≥ 18 (asked for 17 it warns, fails to down-convert and keeps 18), hence
``MIN_OPSET``. The graph has a fixed working size H×W and a fixed anchor count M: exported
with dynamic H/W the graph runs but is wrong at any other size, because
``models.reliability.anchor_features`` turns ``max(H, W)`` into a Python float (the
neighbour-distance scale), which the exporter freezes as the constant of the export size
(640×480 then differs from torch by 4e-4 in η). A dynamic M exports and matches torch, but
the runtime pads to ``max_anchors`` anyway, so M is fixed too.

Parity (torch vs onnxruntime, per output, ``TOLERANCES``) is measured on seeded random frames
and on a 10-frame chain before the manifest is written; a graph outside the tolerances is not
written at all. One documented exception: anchors with a tie between their k-th and (k+1)-th
nearest neighbour (``knn_ties``; common with integer-pixel corners) have an ambiguous neighbour
set that torch.topk and ONNX TopK resolve differently, so on such frames η is compared at
``TIE_ETA_TOL``; α, depth and the state keep their strict tolerances.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import Tensor, nn

from export._quiet import quiet_exporter
from models.calibrator import IMAGE_MULTIPLE, CalibratorInputs, CalibratorOutputs, RideCalibrator
from models.reliability import NEIGHBOURS, anchor_residuals
from models.state import CalibratorState
from models.temporal import FlowInputs
from models.train import load_checkpoint
from ride.calibrate.calibrator import (
    INPUT_NAMES,
    MANIFEST_FORMAT_VERSION,
    MANIFEST_NAME,
    ONNX_NAME,
    OUTPUT_NAMES,
    SIZES_DIR,
    STATE_FIELDS,
)
from ride.errors import ConfigError, RideError
from ride.onnx_session import file_sha256

log = logging.getLogger(__name__)

MIN_OPSET = 18  # the torch.export-based exporter has no opset-17 implementations
DEFAULT_OPSET = 18
EXPORTER = "torch.onnx.export(dynamo=True)"
CHAIN_FRAMES = 10  # frames of the export-time chain check
REL_FLOOR = 1e-3  # max_rel is reported over elements at least this large (m, nepers, units)

# (rtol, atol) per output: ok where |onnx − torch| ≤ atol + rtol·|torch|, everywhere. Both
# runtimes compute in float32 but sum convolutions and reductions in different orders; measured
# at 320×240 that is ≤ 2e-6 relative on depth and ≤ 2e-7 absolute on every bounded quantity,
# also after a 30-frame chain. Each bound leaves ≥ 10× margin and is still far below what a
# wrong op or a drifted weight gives (≥ 1e-3). Boolean outputs must agree exactly: every one
# comes from counts, finiteness or comparisons of values both runtimes compute exactly
# (bilinear taps on integer grids, sorted medians), none from a conv output near a threshold.
# η alone is looser on frames with a k-NN tie (TIE_ETA_TOL, see knn_ties).
_DEPTH_TOL = (1e-4, 1e-6)  # depth m: relative, since D = P·exp(…) spans metres
_NEPER_TOL = (0.0, 1e-5)  # log-scale quantities: 1e-5 nepers = 1e-5 relative depth
_UNIT_TOL = (0.0, 1e-5)  # sigmoid/tanh outputs in [0, 1] or (−1, 1)
TOLERANCES: dict[str, tuple[float, float]] = {
    "depth": _DEPTH_TOL,
    "alpha_global": _NEPER_TOL,
    "alpha_obs": _NEPER_TOL,
    "drift": _NEPER_TOL,
    "delta_sp": _NEPER_TOL,
    "delta_tmp": _NEPER_TOL,
    "gain": _UNIT_TOL,
    "eta": _UNIT_TOL,
    "gate": _UNIT_TOL,
    "state_out_alpha_global": _NEPER_TOL,
    # the GRU state compounds float32 summation-order differences frame over frame: up to 1.04e-5
    # after the 10-frame chain with some trained weights (tanh units), 10x below this bound
    "state_out_hidden": (0.0, 1e-4),
    "state_out_depth_prev": (1e-4, 1e-5),  # (share, share · mean log D): log depth of order 1 nepers
    "state_out_g_prev": (1e-4, 1e-6),  # GAP(F¹): unbounded ReLU features of order 0.1–1
}
TIE_ETA_TOL = (0.0, 1e-3)  # η on a frame with a k-NN tie (knn_ties): 1.5e-4 measured, 6× margin


class CalibratorStep(nn.Module):
    """``RideCalibrator.step`` with flat tensor inputs/outputs (INPUT_NAMES → OUTPUT_NAMES), batch 1."""

    def __init__(self, calibrator: RideCalibrator):
        super().__init__()
        self.calibrator = calibrator

    def forward(
        self,
        image: Tensor,
        prior: Tensor,
        floor_mask: Tensor,
        uv: Tensor,
        z: Tensor,
        pad: Tensor,
        flow_backward: Tensor,
        flow_confidence: Tensor,
        flow_in_bounds: Tensor,
        state_alpha_global: Tensor,
        state_initialised: Tensor,
        state_g_prev: Tensor,
        state_hidden: Tensor,
        state_has_prev: Tensor,
        state_depth_prev: Tensor,
    ) -> tuple[Tensor, ...]:
        x = CalibratorInputs(
            image, prior, floor_mask, uv, z, pad, FlowInputs(flow_backward, flow_confidence, flow_in_bounds)
        )
        s = CalibratorState(
            state_alpha_global, state_initialised, state_g_prev, state_hidden, state_has_prev, state_depth_prev
        )
        out, new = self.calibrator.step(x, s)
        return tuple(flat_outputs(out, new).values())


def flat_inputs(x: CalibratorInputs, s: CalibratorState) -> dict[str, Tensor]:
    """The graph's inputs (INPUT_NAMES order); ``flow=None`` becomes the zero convention."""
    B, _, H, W = x.image.shape
    f = (
        x.flow
        if x.flow is not None
        else FlowInputs(
            x.image.new_zeros(B, 2, H, W), x.image.new_zeros(B, 1, H, W), torch.zeros(B, 1, H, W, dtype=torch.bool)
        )
    )
    vals = (
        x.image,
        x.prior,
        x.floor_mask,
        x.uv,
        x.z,
        x.pad,
        f.backward,
        f.confidence,
        f.in_bounds,
        *(getattr(s, k) for k in STATE_FIELDS),
    )
    return dict(zip(INPUT_NAMES, vals))


def flat_outputs(out: CalibratorOutputs, s: CalibratorState) -> dict[str, Tensor]:
    """The step's outputs and new state by graph output name (OUTPUT_NAMES order)."""
    named = {n: getattr(out, n) for n in OUTPUT_NAMES if not n.startswith("state_out_")}
    named.update({f"state_out_{k}": getattr(s, k) for k in STATE_FIELDS})
    return {n: named[n] for n in OUTPUT_NAMES}


def reference_step(
    model: RideCalibrator, x: CalibratorInputs, s: CalibratorState
) -> tuple[dict[str, np.ndarray], CalibratorState]:
    """The torch step itself (``flow=None`` kept as such): (outputs by name as numpy, new state)."""
    with torch.inference_mode():
        out, new = model.step(x, s)
    return {k: v.numpy() for k, v in flat_outputs(out, new).items()}, new


def onnx_feeds(x: CalibratorInputs, s: CalibratorState) -> dict[str, np.ndarray]:
    return {k: np.ascontiguousarray(v.numpy()) for k, v in flat_inputs(x, s).items()}


# ------------------------------------------------------------------ check inputs


def random_frame(seed: int, H: int, W: int, M: int, *, flow: bool, n_pad: int | None = None) -> CalibratorInputs:
    """A seeded frame, batch 1, that exercises every branch: a smooth prior with structure,
    anchors whose depths follow it (z = p·exp(0.7 + noise), 10 % gross outliers), a floor-mask
    patch (some anchors on it), ``n_pad`` padding slots (default M/5) holding garbage, and a
    smooth sub-pixel flow with partial confidence and out-of-bounds pixels."""
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    prior = (1.5 + 0.5 * torch.sin(u / 17.0 + seed) + v / H + 0.3 * torch.cos(v / 11.0))[None, None]
    floor = torch.zeros(1, 1, H, W, dtype=torch.bool)
    floor[..., : H // 6, : W // 4] = True
    uv = torch.rand(1, M, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])
    pad = torch.zeros(1, M, dtype=torch.bool)
    p = anchor_residuals(prior, floor, uv, torch.ones(1, M), pad).p
    z = p.clamp_min(1e-3) * torch.exp(0.7 + 0.02 * torch.randn(1, M, generator=g))
    z = torch.where(torch.rand(1, M, generator=g) < 0.1, z * 2.5, z)
    n_pad = M // 5 if n_pad is None else n_pad
    if n_pad:
        pad[:, M - n_pad :] = True
        uv[:, M - n_pad :] = -1e4
        z[:, M - n_pad :] = -1.0
    image = torch.rand(1, 3, H, W, generator=g)
    fl = None
    if flow:
        coarse = torch.randn(1, 2, H // 16, W // 16, generator=g) * 2.0
        b = nn.functional.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False)
        xs, ys = u + b[0, 0], v + b[0, 1]
        m_b = ((xs >= 0) & (xs <= W - 1) & (ys >= 0) & (ys <= H - 1))[None, None]
        fl = FlowInputs(b, torch.rand(1, 1, H, W, generator=g) * m_b, m_b)
    return CalibratorInputs(image=image, prior=prior, floor_mask=floor, uv=uv, z=z, pad=pad, flow=fl)


def random_state(seed: int, model: RideCalibrator, H: int, W: int, *, initialised: bool) -> CalibratorState:
    """A state as a running session has it (initialised α, a previous frame, a non-zero history)
    or the route-boundary state."""
    if not initialised:
        return model.init_state(1, H, W)
    g = torch.Generator().manual_seed(seed)
    s = model.init_state(1, H, W)
    return CalibratorState(
        alpha_global=torch.tensor([0.6]),
        initialised=torch.tensor([True]),
        g_prev=torch.rand(1, s.g_prev.shape[1], generator=g),
        hidden=torch.tanh(torch.randn(s.hidden.shape, generator=g)),
        has_prev=torch.tensor([True]),
        depth_prev=torch.stack(
            [
                share := torch.rand(s.hidden.shape[-2:], generator=g),
                share * (0.3 + torch.rand(share.shape, generator=g)),
            ]
        )[None],
    )


# ------------------------------------------------------------------ parity


@dataclass(frozen=True, slots=True)
class OutputDiff:
    """|onnx − torch| of one output: max_abs, max_rel (over elements with |torch| ≥ REL_FLOOR),
    mismatches (boolean outputs: count of differing elements) and ok (within its tolerance)."""

    max_abs: float
    max_rel: float
    mismatches: int
    ok: bool

    def as_dict(self) -> dict[str, Any]:
        return {"max_abs": self.max_abs, "max_rel": self.max_rel, "mismatches": self.mismatches, "ok": self.ok}


def knn_ties(
    uv: np.ndarray,  # [B, M, 2] px, the anchors as the graph got them
    anchor_valid: np.ndarray,  # [B, M] bool, scale-valid anchors (the neighbour candidates)
    k: int = NEIGHBOURS,
) -> np.ndarray:
    """[B, M] bool: anchors whose k-th and (k+1)-th nearest scale-valid neighbour are equally far
    (squared distances in float32, as the step computes them). Their neighbour set is ambiguous:
    torch.topk and ONNX TopK break ties differently, so both runtimes are right and their η differ
    (≤ 1.5e-4 measured on the tied anchors, less on the others through the set context). Ties are
    common with integer-pixel anchors (Shi–Tomasi corners)."""
    B, M, _ = uv.shape
    k = min(k, M - 1)
    if k < 1 or M <= k + 1:
        return np.zeros((B, M), bool)
    u = np.where(np.isfinite(uv), uv, 0.0).astype(np.float32)
    d2 = ((u[:, :, None] - u[:, None]) ** 2).sum(-1, dtype=np.float32)
    cand = anchor_valid[:, None, :] & ~np.eye(M, dtype=bool)
    d2 = np.sort(np.where(cand, d2, np.inf), -1)
    return np.isfinite(d2[..., k]) & (d2[..., k - 1] == d2[..., k])


def tolerances_for(uv: np.ndarray, anchor_valid: np.ndarray) -> dict[str, tuple[float, float]]:
    """TOLERANCES, with η's relaxed to TIE_ETA_TOL on a frame that has a k-NN tie (``knn_ties``);
    α, depth and every other output keep theirs."""
    return {**TOLERANCES, "eta": TIE_ETA_TOL} if knn_ties(uv, anchor_valid).any() else TOLERANCES


def compare_outputs(
    ref: dict[str, np.ndarray],
    got: dict[str, np.ndarray],
    names: Sequence[str] = OUTPUT_NAMES,
    *,
    tolerances: dict[str, tuple[float, float]] = TOLERANCES,
) -> dict[str, OutputDiff]:
    """Per-output comparison of a torch step and an onnxruntime step (same shapes) over ``names``."""
    diffs = {}
    for name in names:
        r, o = np.asarray(ref[name]), np.asarray(got[name])
        if r.shape != o.shape or (r.dtype == bool) != (o.dtype == bool):
            raise RideError(f"parity: {name} is {o.dtype} {o.shape} in onnxruntime, {r.dtype} {r.shape} in torch")
        if r.dtype == bool:
            n = int(np.count_nonzero(r != o))
            diffs[name] = OutputDiff(0.0, 0.0, n, n == 0)
            continue
        rtol, atol = tolerances[name]
        r64, o64 = r.astype(np.float64), o.astype(np.float64)
        err = np.abs(o64 - r64)
        big = np.abs(r64) >= REL_FLOOR
        ok = bool(np.all(np.isfinite(o64) == np.isfinite(r64)) and np.all(err <= atol + rtol * np.abs(r64)))
        diffs[name] = OutputDiff(
            float(err.max(initial=0.0)), float((err[big] / np.abs(r64[big])).max(initial=0.0)), 0, ok
        )
    return diffs


def merge_diffs(a: dict[str, OutputDiff], b: dict[str, OutputDiff]) -> dict[str, OutputDiff]:
    """The worst of two comparisons, output by output."""
    return {
        k: OutputDiff(
            max(a[k].max_abs, b[k].max_abs),
            max(a[k].max_rel, b[k].max_rel),
            a[k].mismatches + b[k].mismatches,
            a[k].ok and b[k].ok,
        )
        for k in a
    }


def parity_failures(diffs: dict[str, OutputDiff]) -> list[str]:
    """Human-readable lines for the outputs outside their tolerance (empty = parity holds)."""
    return [
        f"{k}: max_abs {d.max_abs:.2e}, max_rel {d.max_rel:.2e}, mismatches {d.mismatches} "
        f"(outside its tolerance, export.calibrator.TOLERANCES)"
        for k, d in diffs.items()
        if not d.ok
    ]


def run_session(session: Any, x: CalibratorInputs, s: CalibratorState) -> dict[str, np.ndarray]:
    """One step of the graph in an onnxruntime session, outputs by name."""
    return dict(zip(OUTPUT_NAMES, session.run(list(OUTPUT_NAMES), onnx_feeds(x, s))))


def _tolerances(x: CalibratorInputs, ref: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    return tolerances_for(x.uv.numpy(), ref["anchor_valid"])


def _state_from(outs: dict[str, np.ndarray]) -> CalibratorState:
    return CalibratorState(**{k: torch.from_numpy(np.array(outs[f"state_out_{k}"])) for k in STATE_FIELDS})


def measure_parity(
    model: RideCalibrator, session: Any, H: int, W: int, M: int, *, seed: int = 0
) -> dict[str, dict[str, OutputDiff]]:
    """torch vs onnxruntime on seeded random frames (flow present/absent × state fresh/running)
    and on a CHAIN_FRAMES chain (first frame without flow, states carried separately by each
    runtime). Returns {"random": diffs, "chain": diffs}, each the worst over its steps."""
    random = None
    for i, (flow, init) in enumerate([(True, True), (False, True), (True, False), (False, False)]):
        x, s = random_frame(seed + i, H, W, M, flow=flow), random_state(seed + i, model, H, W, initialised=init)
        ref = reference_step(model, x, s)[0]
        d = compare_outputs(ref, run_session(session, x, s), tolerances=_tolerances(x, ref))
        random = d if random is None else merge_diffs(random, d)
    chain, s_ref, s_onnx = None, model.init_state(1, H, W), model.init_state(1, H, W)
    for t in range(CHAIN_FRAMES):
        x = random_frame(seed + 100 + t, H, W, M, flow=t > 0)
        ref, s_ref = reference_step(model, x, s_ref)
        got = run_session(session, x, s_onnx)
        s_onnx = _state_from(got)
        d = compare_outputs(ref, got, tolerances=_tolerances(x, ref))
        chain = d if chain is None else merge_diffs(chain, d)
    return {"random": random, "chain": chain}


# ------------------------------------------------------------------ export


def _load(model_or_checkpoint: RideCalibrator | str | Path) -> tuple[RideCalibrator, dict[str, Any]]:
    """The model and the manifest's ``checkpoint`` entry (nulls for a bare model, but for the
    sha256 of its weights, by which a set of graphs proves one model)."""
    if isinstance(model_or_checkpoint, RideCalibrator):
        model = model_or_checkpoint.eval()
        entry = {"path": None, "config_hash": None, "stage": None, "metrics": None}
        return model, {**entry, "weights_sha256": weights_sha256(model)}
    model, ck = load_checkpoint(model_or_checkpoint, return_dict=True)
    return model, {
        "path": str(model_or_checkpoint),
        "config_hash": ck["config_hash"],
        "stage": ck["stage"],
        "metrics": ck["metrics"],
        "weights_sha256": weights_sha256(model),
    }


def weights_sha256(model: RideCalibrator) -> str:
    """sha256 over the model's tensors in state_dict order (name, dtype, shape, bytes)."""
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        t = v.detach().cpu().contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def _check_args(height: int, width: int, max_anchors: int, opset: int) -> None:
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, int) or v < IMAGE_MULTIPLE or v % IMAGE_MULTIPLE:
            raise ConfigError(f"export: {name} must be a positive multiple of {IMAGE_MULTIPLE}, got {v!r}")
    if isinstance(max_anchors, bool) or not isinstance(max_anchors, int) or max_anchors < 1:
        raise ConfigError(f"export: max_anchors must be an int >= 1, got {max_anchors!r}")
    if isinstance(opset, bool) or not isinstance(opset, int) or opset < MIN_OPSET:
        raise ConfigError(f"export: opset must be an int >= {MIN_OPSET} ({EXPORTER} emits no lower), got {opset!r}")


def _io_entries(values: Sequence[Any]) -> list[dict[str, Any]]:
    """name, shape and dtype of each graph input/output (onnx ValueInfo)."""
    out = []
    for v in values:
        t = v.type.tensor_type
        dims = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in t.shape.dim]
        dtype = {onnx.TensorProto.FLOAT: "float32", onnx.TensorProto.BOOL: "bool"}.get(t.elem_type)
        if dtype is None:
            raise RideError(f"export: {v.name} has ONNX element type {t.elem_type}, expected float32 or bool")
        out.append({"name": v.name, "shape": dims, "dtype": dtype})
    return out


def _export_graph(model: RideCalibrator, path: Path, H: int, W: int, M: int, opset: int) -> onnx.ModelProto:
    """torch.onnx.export of ``CalibratorStep`` at the fixed size to ``path``; returns the checked proto."""
    example = onnx_feeds(random_frame(0, H, W, M, flow=True), random_state(0, model, H, W, initialised=True))
    with quiet_exporter(), torch.inference_mode(False), torch.no_grad():
        program = torch.onnx.export(
            CalibratorStep(model).eval(),
            tuple(torch.from_numpy(a) for a in example.values()),
            input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES),
            opset_version=opset,
            dynamo=True,
            external_data=False,
            verbose=False,
        )
        program.save(str(path))
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    return proto


def export_calibrator(
    model_or_checkpoint: RideCalibrator | str | Path,
    out_dir: str | Path,
    *,
    height: int = 240,
    width: int = 320,
    max_anchors: int = 256,
    opset: int = DEFAULT_OPSET,
) -> dict[str, Any]:
    """Export one calibrator step at the working size ``height``×``width`` with ``max_anchors``
    anchor slots to ``out_dir/calibrator.onnx``, check it (onnx.checker, parity with torch) and
    write ``out_dir/manifest.json``. Returns the manifest. ConfigError for bad arguments or a
    bad checkpoint, RideError when the graph's parity is outside TOLERANCES (nothing written)."""
    _check_args(height, width, max_anchors, opset)
    model, checkpoint = _load(model_or_checkpoint)
    H, W, M = height, width, max_anchors
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path, tmp_path = out_dir / ONNX_NAME, out_dir / (ONNX_NAME + ".tmp")
    try:
        proto = _export_graph(model, tmp_path, H, W, M, opset)
        inputs, outputs = _io_entries(proto.graph.input), _io_entries(proto.graph.output)
        if [e["name"] for e in inputs] != list(INPUT_NAMES) or [e["name"] for e in outputs] != list(OUTPUT_NAMES):
            raise RideError(
                f"export: graph I/O {[e['name'] for e in inputs]} → {[e['name'] for e in outputs]} "
                "is not the runtime's contract"
            )
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        session = ort.InferenceSession(str(tmp_path), sess_options=opts, providers=["CPUExecutionProvider"])
        parity = measure_parity(model, session, H, W, M)
        failures = parity_failures(merge_diffs(parity["random"], parity["chain"]))
        if failures:
            raise RideError("export: onnxruntime differs from torch beyond tolerance: " + "; ".join(failures))
        tmp_path.replace(onnx_path)
    finally:
        tmp_path.unlink(missing_ok=True)  # a graph that failed a check is not left behind
    manifest = {
        "format_version": MANIFEST_FORMAT_VERSION,
        "opset": max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")),
        "exporter": EXPORTER,
        "versions": {"onnx": onnx.__version__, "torch": torch.__version__, "onnxruntime": ort.__version__},
        "working_size": {"height": H, "width": W},
        "max_anchors": M,
        "inputs": inputs,
        "outputs": outputs,
        "checkpoint": checkpoint,
        "onnx_sha256": file_sha256(onnx_path),
        "parity": {
            "tolerances": {k: {"rtol": r, "atol": a} for k, (r, a) in TOLERANCES.items()},
            "random_frames": {k: d.as_dict() for k, d in parity["random"].items()},
            f"chain_{CHAIN_FRAMES}_frames": {k: d.as_dict() for k, d in parity["chain"].items()},
        },
    }
    (out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    log.info(
        "exported %s (%d KB, opset %d) at %dx%d, %d anchors; depth parity %.1e rel (chain)",
        onnx_path,
        onnx_path.stat().st_size // 1024,
        manifest["opset"],
        W,
        H,
        M,
        parity["chain"]["depth"].max_rel,
    )
    return manifest


# The working sizes ``ride export`` writes by default: 4:3 (the primary graph, the training size),
# 3:2 and about 16:9 (368/208 = 1.769), each near 76,800 pixels and in multiples of 16.
DEFAULT_SIZES: tuple[tuple[int, int], ...] = ((320, 240), (336, 224), (368, 208))


def parse_sizes(text: str) -> tuple[tuple[int, int], ...]:
    """``"320x240,336x224"`` → ((320, 240), (336, 224)); ConfigError naming a bad entry."""
    out = []
    for part in text.split(","):
        w, sep, h = part.strip().partition("x")
        if not sep or not w.isdigit() or not h.isdigit():
            raise ConfigError(f"export: sizes are WxH, comma separated (e.g. 320x240,336x224); got {part!r}")
        out.append((int(w), int(h)))
    if len(set(out)) != len(out):
        raise ConfigError(f"export: size listed twice in {text!r}")
    return tuple(out)


def export_calibrator_set(
    model_or_checkpoint: RideCalibrator | str | Path,
    out_dir: str | Path,
    *,
    sizes: Sequence[tuple[int, int]] = DEFAULT_SIZES,
    max_anchors: int = 256,
    opset: int = DEFAULT_OPSET,
) -> list[dict[str, Any]]:
    """The calibrator at every (W, H) of ``sizes``: the first is the primary graph in ``out_dir``,
    each other in ``out_dir/sizes/<W>x<H>/`` (``ride.calibrate.calibrator.CalibratorSet``), each
    checked as ``export_calibrator`` checks one. Size folders not in ``sizes`` are removed, so
    the folder holds exactly this export. Returns the manifests, primary first."""
    if not sizes:
        raise ConfigError("export: at least one size")
    for w, h in sizes:
        _check_args(h, w, max_anchors, opset)
    out_dir = Path(out_dir)
    manifests = []
    for k, (w, h) in enumerate(sizes):
        d = out_dir if k == 0 else out_dir / SIZES_DIR / f"{w}x{h}"
        manifests.append(
            export_calibrator(model_or_checkpoint, d, height=h, width=w, max_anchors=max_anchors, opset=opset)
        )
    keep = {f"{w}x{h}" for w, h in sizes[1:]}
    for d in sorted((out_dir / SIZES_DIR).glob("*")) if (out_dir / SIZES_DIR).is_dir() else []:
        if d.name not in keep:
            shutil.rmtree(d)
    if (out_dir / SIZES_DIR).is_dir() and not any((out_dir / SIZES_DIR).iterdir()):
        (out_dir / SIZES_DIR).rmdir()
    return manifests


def main(argv: Sequence[str] | None = None) -> int:
    """``--checkpoint CKPT --out DIR [--sizes WxH,... | --height H --width W] [--max-anchors M --opset N]``."""
    ap = argparse.ArgumentParser(prog="ride export", description="Export the learned calibrator to ONNX.")
    ap.add_argument("--checkpoint", required=True, type=Path, help="a models.train checkpoint (.pt)")
    ap.add_argument("--out", required=True, type=Path, help="folder for calibrator.onnx and manifest.json")
    ap.add_argument(
        "--sizes",
        default=None,
        help="working sizes WxH, comma separated, the primary first; the others go to OUT/sizes/WxH/ "
        f"(default {','.join(f'{w}x{h}' for w, h in DEFAULT_SIZES)}; multiples of 16)",
    )
    ap.add_argument("--height", type=int, default=None, help="one working size only: height, px (multiple of 16)")
    ap.add_argument("--width", type=int, default=None, help="one working size only: width, px (multiple of 16)")
    ap.add_argument("--max-anchors", type=int, default=256, help="anchor slots (the runtime pads/truncates)")
    ap.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset (>= {MIN_OPSET})")
    args = ap.parse_args(argv)
    try:
        if args.sizes is not None and (args.width is not None or args.height is not None):
            raise ConfigError("export: --sizes or --width/--height, not both")
        if args.width is not None or args.height is not None:
            sizes: tuple[tuple[int, int], ...] = ((args.width or 320, args.height or 240),)
        else:
            sizes = parse_sizes(args.sizes) if args.sizes is not None else DEFAULT_SIZES
        ms = export_calibrator_set(
            args.checkpoint, args.out, sizes=sizes, max_anchors=args.max_anchors, opset=args.opset
        )
    except RideError as e:
        print(f"ride export: {e}", file=sys.stderr)
        return 2
    for (w, h), m in zip(sizes, ms):
        chain = m["parity"][f"chain_{CHAIN_FRAMES}_frames"]
        where = args.out if (w, h) == sizes[0] else args.out / SIZES_DIR / f"{w}x{h}"
        print(
            f"wrote {where / ONNX_NAME} and {MANIFEST_NAME} ({w}x{h}, {m['max_anchors']} anchors, opset "
            f"{m['opset']}); parity over a {CHAIN_FRAMES}-frame chain: depth max rel {chain['depth']['max_rel']:.1e}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
