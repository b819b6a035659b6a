"""Relative depth priors behind one interface (Eq. 3): ``make_prior(spec).run(image, state, frame_ctx=...)``.

Specs: ``onnx:PATH`` (a learned network + sidecar JSON), ``map`` (rendered map depth),
``simulated[:SEED]`` (ground truth through an error model; outputs say ``simulated=True``).
"""

from ride.prior.base import (FLOOR_QUANTILE, PRIOR_SCHEMES, FrameContext, PriorBackend, PriorOutput, PriorState,
                             apply_floor, make_prior)

__all__ = ["FLOOR_QUANTILE", "PRIOR_SCHEMES", "FrameContext", "PriorBackend", "PriorOutput", "PriorState",
           "apply_floor", "make_prior"]
