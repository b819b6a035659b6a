"""A session of a distorted camera (``Runtime.new_session(distortion_model=, distortion=)``): real
ICL frames seen through plumb_bob distortion, undistorted by the runtime with maps computed once
per camera, relocalize as well as the pinhole frames; results say they are rectified; snapshots
keep the distortion; bad coefficients are refused by name."""

from __future__ import annotations

import numpy as np
import pytest

from ride.data.sequence import Sequence
from ride.errors import InvalidInputError
from ride.eval.reloc_eval import perturb_pose
from ride.geometry import pose_error
from ride.runtime.pipeline import QueryFrame, Runtime, SessionState
from tests.robot.robot_logs import PLUMB_BOB_D, distort_image
from tests.shared_paths import shared_path

FRAMES = list(range(0, 211, 5))  # 43 frames along the whole route: relocalized and tracked ones


@pytest.fixture(scope="module")
def icl():
    from ride.render.mapping import build_map

    seq = Sequence(shared_path("data", "icl_livingroom1"))
    return seq, Runtime({"icl": build_map(seq, every=10)})


def _route(runtime, seq, distorted: bool):
    cam = seq.camera
    kw = {"distortion_model": "plumb_bob", "distortion": PLUMB_BOB_D} if distorted else {}
    state = runtime.new_session("icl", cam.K, cam.width, cam.height, **kw)
    out = []
    for i in FRAMES:
        rgb = seq.load_rgb(i)
        T = perturb_pose(seq[i].T_cw, 0.05, 2.0, np.random.default_rng([7, i]))
        res, state = runtime.step(
            QueryFrame(distort_image(rgb, cam.K, PLUMB_BOB_D) if distorted else rgb, T, i + 1), state
        )
        out.append(res)
    return out, state


def test_distorted_frames_relocalize_within_ten_percent_of_the_pinhole_ones(icl):
    seq, runtime = icl
    plain, _ = _route(runtime, seq, distorted=False)
    dist, state = _route(runtime, seq, distorted=True)
    assert all(r.rectified for r in dist) and not any(r.rectified for r in plain)
    assert all(r.status.value == "OK" for r in dist)
    err = {
        k: np.array([pose_error(r.T_cw, seq[i].T_cw) for r, i in zip(rs, FRAMES)])
        for k, rs in (("plain", plain), ("dist", dist))
    }
    t, r = (np.median(err["dist"][:, j]) / np.median(err["plain"][:, j]) for j in (0, 1))
    assert t <= 1.1 and r <= 1.1, (np.median(err["dist"], 0), np.median(err["plain"], 0))
    # the distortion travels with the snapshot, and the runtime computed the maps once
    back = SessionState.from_bytes(state.to_bytes())
    assert back.distortion_model == "plumb_bob" and np.array_equal(back.distortion, PLUMB_BOB_D)
    assert runtime.rectifier(back) is runtime.rectifier(state)


def test_bad_distortion_is_refused_by_name(icl):
    seq, runtime = icl
    cam = seq.camera
    for model, D, match in (
        ("plumb_bob", [0.1, 0.0, 0.0], "plumb_bob needs 5"),
        ("kannala", [0.1, 0.0, 0.0, 0.0], "distortion_model 'kannala' is not supported"),
        ("plumb_bob", [np.nan, 0, 0, 0, 0], "non-finite"),
    ):
        with pytest.raises(InvalidInputError, match=match):
            runtime.new_session("icl", cam.K, cam.width, cam.height, distortion_model=model, distortion=np.array(D))
    # all-zero coefficients are no distortion: nothing to undistort
    s = runtime.new_session("icl", cam.K, cam.width, cam.height, distortion_model="plumb_bob", distortion=np.zeros(5))
    assert s.distortion is None and s.distortion_model == ""
