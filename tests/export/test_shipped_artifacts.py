"""The artifacts installed with the package are the shipped checkpoint's, and still match it:
the calibrator graph against torch on the committed checkpoint (same tolerances as the export's
parity, export/calibrator.py), the manifest's config hash against the checkpoint's."""

import hashlib
import json
from pathlib import Path

import onnx
import pytest
import torch

from export.calibrator import DEFAULT_SIZES, measure_parity, parity_failures, weights_sha256
from models.train import load_checkpoint, read_checkpoint
from ride.calibrate.calibrator import SIZES_DIR, CalibratorRuntime, CalibratorSet
from ride.runtime.pipeline import PACKAGED_CALIBRATOR

CHECKPOINT = Path(__file__).resolve().parents[2] / "models" / "checkpoints" / "ride_calibrator.pt"


def _folder(size: tuple[int, int]) -> Path:
    return PACKAGED_CALIBRATOR if size == DEFAULT_SIZES[0] else PACKAGED_CALIBRATOR / SIZES_DIR / f"{size[0]}x{size[1]}"


def test_the_shipped_calibrator_has_every_default_working_size():
    assert CalibratorSet(PACKAGED_CALIBRATOR, policy="nearest", intra_op_threads=1).sizes == list(DEFAULT_SIZES)


@pytest.mark.parametrize("size", DEFAULT_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_manifest_names_the_shipped_checkpoint(size):
    m = json.loads((_folder(size) / "manifest.json").read_text())
    ck = read_checkpoint(CHECKPOINT)
    assert m["checkpoint"]["config_hash"] == ck["config_hash"] and m["checkpoint"]["stage"] == ck["stage"] == 3
    assert m["checkpoint"]["metrics"] == json.loads(json.dumps(ck["metrics"]))
    assert m["checkpoint"]["weights_sha256"] == weights_sha256(load_checkpoint(CHECKPOINT))
    assert m["checkpoint"]["path"] == "models/checkpoints/ride_calibrator.pt"
    assert (m["working_size"]["width"], m["working_size"]["height"]) == size
    onnx_bytes = (_folder(size) / "calibrator.onnx").read_bytes()
    assert hashlib.sha256(onnx_bytes).hexdigest() == m["onnx_sha256"]
    onnx.checker.check_model(onnx.load_from_string(onnx_bytes))


@pytest.mark.parametrize("size", DEFAULT_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_shipped_graph_matches_the_shipped_checkpoint(size):
    torch.manual_seed(0)
    model = load_checkpoint(CHECKPOINT)
    rt = CalibratorRuntime(_folder(size), intra_op_threads=1)
    diffs = measure_parity(model, rt._session, rt.height, rt.width, rt.max_anchors, seed=7)
    bad = parity_failures(diffs["random"]) + parity_failures(diffs["chain"])
    assert not bad, bad


def test_shipped_checkpoint_was_trained_on_every_prior_backend():
    # a fresh machine has only the map and simulated priors: the checkpoint must have seen both
    ck = read_checkpoint(CHECKPOINT)
    sim, gmap, learned = ck["train_config"]["priors"]["weights"]
    assert sim > 0 and gmap > 0 and learned > 0
    assert sum(p.numel() for p in load_checkpoint(CHECKPOINT).parameters()) == 45_504
