"""One calibrator at several working sizes (``export.calibrator.export_calibrator_set``,
``ride.calibrate.calibrator.CalibratorSet``): the folder layout, parity with the torch step at
each size, which size a session of a given frame size runs, and the sets that are refused."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from export.calibrator import (
    TOLERANCES,
    compare_outputs,
    export_calibrator,
    export_calibrator_set,
    main,
    parse_sizes,
    random_frame,
    random_state,
    reference_step,
    run_session,
    weights_sha256,
)
from models import RideCalibrator
from ride.calibrate.calibrator import MANIFEST_NAME, ONNX_NAME, SIZES_DIR, CalibratorSet
from ride.errors import ConfigError, IdentityMismatchError, InvalidInputError
from ride.runtime.pipeline import Runtime

# small sizes keep the exports quick: 4:3 primary, 3:2 and 2:1
SIZES = ((64, 48), (96, 64), (128, 64))
M = 32


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def model() -> RideCalibrator:
    torch.manual_seed(3)
    return RideCalibrator().eval()


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("calib_set") / "set"
    torch.set_num_threads(1)
    manifests = export_calibrator_set(model, out, sizes=SIZES, max_anchors=M)
    return out, manifests


def test_layout_and_manifests(exported, model):
    out, manifests = exported
    assert (out / ONNX_NAME).is_file() and (out / MANIFEST_NAME).is_file()
    assert sorted(p.name for p in (out / SIZES_DIR).iterdir()) == ["128x64", "96x64"]
    assert [(m["working_size"]["width"], m["working_size"]["height"]) for m in manifests] == list(SIZES)
    assert {m["checkpoint"]["weights_sha256"] for m in manifests} == {weights_sha256(model)}
    on_disk = json.loads((out / SIZES_DIR / "96x64" / MANIFEST_NAME).read_text())
    assert on_disk["working_size"] == {"width": 96, "height": 64}


@pytest.mark.parametrize("size", SIZES)
def test_each_size_is_the_torch_step_at_that_size(exported, model, size):
    """Tolerances: export.calibrator.TOLERANCES (as every export's parity check)."""
    W, H = size
    s = CalibratorSet(exported[0], policy="nearest", intra_op_threads=1)
    g = s.graphs[size]
    x = random_frame(11, H, W, M, flow=True)
    st = random_state(11, model, H, W, initialised=True)
    ref = reference_step(model, x, st)[0]
    d = compare_outputs(ref, run_session(g._session, x, st))
    assert d["depth"].max_rel <= TOLERANCES["depth"][0] and all(v.ok for v in d.values())


def test_a_session_runs_the_size_nearest_its_aspect(exported):
    s = CalibratorSet(exported[0], policy="nearest", intra_op_threads=1)
    assert s.sizes == list(SIZES)
    pick = {wh: s.for_frame(*wh).working_size for wh in [(640, 480), (600, 400), (1280, 640), (1920, 1080), (480, 640)]}
    # 1.78 is nearer 2.0 than 1.5 in log ratio; portrait frames get the primary (all graphs are landscape)
    assert pick == {
        (640, 480): (64, 48),
        (600, 400): (96, 64),
        (1280, 640): (128, 64),
        (1920, 1080): (128, 64),
        (480, 640): (64, 48),
    }
    fixed = CalibratorSet(exported[0], policy="fixed", intra_op_threads=1)
    assert {fixed.for_frame(*wh).working_size for wh in pick} == {(64, 48)} and fixed.sizes == [(64, 48)]
    assert CalibratorSet(exported[0], intra_op_threads=1).policy == "fixed"  # the default
    with pytest.raises(ConfigError, match="aspect policy"):
        CalibratorSet(exported[0], policy="widest")


def test_sets_that_are_not_one_model_are_refused(exported, model, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(exported[0], out)
    torch.manual_seed(4)
    other = RideCalibrator().eval()
    export_calibrator(other, out / SIZES_DIR / "96x64", height=64, width=96, max_anchors=M)
    with pytest.raises(ConfigError, match="another model"):
        CalibratorSet(out, policy="nearest", intra_op_threads=1)
    shutil.rmtree(out / SIZES_DIR / "96x64")
    (out / SIZES_DIR / "128x64").rename(out / SIZES_DIR / "128x32")
    with pytest.raises(ConfigError, match="must be named so"):
        CalibratorSet(out, policy="nearest", intra_op_threads=1)


def test_reexport_keeps_exactly_the_sizes_asked(exported, model, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(exported[0], out)
    export_calibrator_set(model, out, sizes=SIZES[:1], max_anchors=M)
    assert not (out / SIZES_DIR).exists()
    assert CalibratorSet(out, policy="nearest", intra_op_threads=1).sizes == [SIZES[0]]


def test_sizes_argument():
    assert parse_sizes("320x240, 336x224") == ((320, 240), (336, 224))
    for bad in ("320", "320x", "a x b", "320x240,320x240"):
        with pytest.raises(ConfigError):
            parse_sizes(bad)
    assert main(["--checkpoint", "x.pt", "--out", "o", "--sizes", "320x240", "--width", "320"]) == 2


def test_runtime_sessions_carry_their_graphs_state(exported):
    rt = Runtime({}, calibrator_dir=exported[0], threads=1, calibrator_aspect="nearest")
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 31.5], [0, 0, 1]])
    wide = rt.new_session(None, K, 128, 64)
    assert rt.working_size_for(128, 64) == (128, 64) and wide.calibrator.hidden.shape == (1, 16, 8, 16)
    assert rt.check_state(wide) is wide
    # the same route's state on a runtime that squeezes every frame to the primary size is refused:
    # its calibrator is the primary graph alone (the identity), and its state arrays have other shapes
    fixed = Runtime({}, calibrator_dir=exported[0], threads=1, calibrator_aspect="fixed")
    with pytest.raises(IdentityMismatchError, match="calibrator"):
        fixed.check_state(wide)
    fixed_state = fixed.new_session(None, K, 128, 64)
    assert fixed_state.calibrator.hidden.shape == (1, 16, 6, 8)
    with pytest.raises(InvalidInputError, match="calibrator arrays"):
        fixed.check_state(replace(fixed_state, calibrator=wide.calibrator))
    # the identity of a set covers every graph: the primary graph alone is another calibrator
    alone = exported[0].parent / "alone"
    shutil.copytree(exported[0], alone, ignore=shutil.ignore_patterns(SIZES_DIR))
    alone_rt = Runtime({}, calibrator_dir=alone, threads=1, calibrator_aspect="nearest")
    assert alone_rt.identity.calibrator.sha256 != rt.identity.calibrator.sha256
    assert alone_rt.identity.calibrator.sha256 == fixed.identity.calibrator.sha256  # fixed: the primary alone
