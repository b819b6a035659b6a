"""The learned calibrator as a method of ``ride.depth_eval`` (which, being core, cannot import
torch): ``register_ride_methods(calibrator)`` adds ``ride`` and the ablation ``ride_no_state``."""

from __future__ import annotations

import numpy as np
import torch

from models.calibrator import CalibratorInputs, FlowInputs, RideCalibrator
from ride.depth_eval import FrameInputs, register_method

STRIDE = 16  # the calibrator needs H and W divisible by this; frames are cropped bottom/right


class RideMethod:
    """Streams frames through ``RideCalibrator.step`` with the state carried on this object
    (one evaluation route = one session). ``carry_state=False`` resets it every frame (the
    "no state carry-over" ablation of the paper's Table 2)."""

    def __init__(self, calibrator: RideCalibrator, *, carry_state: bool = True, max_anchors: int = 256):
        self.calibrator = calibrator.eval()
        self.carry_state = carry_state
        self.max_anchors = max_anchors
        self.state = None

    def reset(self) -> None:
        self.state = None

    def _inputs(self, fi: FrameInputs, h: int, w: int) -> CalibratorInputs:
        keep = (fi.uv[:, 0] <= w - 1) & (fi.uv[:, 1] <= h - 1)
        uv, z = fi.uv[keep][: self.max_anchors], fi.z[keep][: self.max_anchors]
        M = self.max_anchors
        uv_t, z_t = torch.zeros(1, M, 2), torch.zeros(1, M)
        pad = torch.ones(1, M, dtype=torch.bool)
        uv_t[0, : len(z)] = torch.from_numpy(np.ascontiguousarray(uv, np.float32))
        z_t[0, : len(z)] = torch.from_numpy(np.ascontiguousarray(z, np.float32))
        pad[0, : len(z)] = False
        flow = None
        if fi.flow is not None:
            f = fi.flow
            flow = FlowInputs(torch.from_numpy(np.ascontiguousarray(f.backward[:h, :w].transpose(2, 0, 1)))[None],
                              torch.from_numpy(np.ascontiguousarray(f.confidence[:h, :w]))[None, None],
                              torch.from_numpy(np.ascontiguousarray(f.in_bounds[:h, :w]))[None, None])
        image = torch.from_numpy(np.ascontiguousarray(fi.image[:h, :w])).permute(2, 0, 1).float()[None] / 255.0
        prior = torch.from_numpy(np.ascontiguousarray(fi.prior.prior[:h, :w], np.float32))[None, None]
        floor = torch.from_numpy(np.ascontiguousarray(fi.prior.floor_mask[:h, :w]))[None, None]
        return CalibratorInputs(image=image, prior=prior, floor_mask=floor, uv=uv_t, z=z_t, pad=pad, flow=flow)

    def step(self, fi: FrameInputs) -> tuple[np.ndarray, np.ndarray]:
        H, W = fi.image.shape[:2]
        h, w = H // STRIDE * STRIDE, W // STRIDE * STRIDE
        if self.state is None or not self.carry_state:
            self.state = self.calibrator.init_state(1, h, w)
        with torch.inference_mode():
            out, self.state = self.calibrator.step(self._inputs(fi, h, w), self.state)
        depth = np.zeros((H, W), np.float32)
        valid = np.zeros((H, W), bool)
        depth[:h, :w] = out.depth[0, 0].numpy()
        valid[:h, :w] = out.valid[0, 0].numpy()
        return depth, valid


def register_ride_methods(calibrator: RideCalibrator, *, overwrite: bool = True) -> None:
    """Make ``ride`` (full) and ``ride_no_state`` available to ``ride.depth_eval``."""
    register_method("ride", lambda: RideMethod(calibrator), overwrite=overwrite)
    register_method("ride_no_state", lambda: RideMethod(calibrator, carry_state=False), overwrite=overwrite)
