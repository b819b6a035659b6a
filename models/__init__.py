"""PyTorch definitions of RIDE's learned calibrator (ARCHITECTURE.md §2: may import ``ride`` and
torch; ``ride`` never imports this package). One causal step: ``RideCalibrator.step``."""

from models.calibrator import CalibratorConfig, CalibratorInputs, CalibratorOutputs, FlowInputs, RideCalibrator
from models.state import CalibratorState, init_state

__all__ = ["CalibratorConfig", "CalibratorInputs", "CalibratorOutputs", "FlowInputs", "RideCalibrator",
           "CalibratorState", "init_state"]
