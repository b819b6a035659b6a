"""Quiet torch.onnx exports: the exporter's per-pass logs and warnings are silenced for the
duration of one export (every exporter here exports at sizes it chose on purpose)."""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

NOISY_LOGGERS = ("onnxscript", "onnx_ir", "torch.onnx")


@contextmanager
def quiet_exporter() -> Iterator[None]:
    """Silence the exporter's per-pass logs and warnings for the duration of one export."""
    loggers = [logging.getLogger(n) for n in NOISY_LOGGERS]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)
