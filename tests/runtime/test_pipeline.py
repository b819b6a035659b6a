"""The streaming runtime (ride.runtime.pipeline): session state round trips, resume, rejected frames,
sessions sharing one runtime, and no torch on the serving path."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ride.data.sequence import Sequence
from ride.errors import InvalidInputError
from ride.eval.reloc_eval import perturb_pose
from ride.geometry import make_K, pose_error
from ride.reloc.matching import MatcherConfig
from ride.render.ply import read_ply
from ride.runtime.pipeline import PipelineConfig, QueryFrame, Runtime, SessionState
from ride.synth import generate_sequence

N_FRAMES = 8


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Sequence:
    root = generate_sequence(
        3,
        tmp_path_factory.mktemp("pipe") / "seq",
        n_frames=N_FRAMES,
        width=320,
        height=240,
        n_gaussians=40_000,
        progress=False,
    )
    return Sequence(root)


@pytest.fixture(scope="module")
def runtime(seq) -> Runtime:
    return Runtime({"room": read_ply(Path(seq.root) / "map.ply")}, prior="map")


def _frame(seq: Sequence, i: int) -> QueryFrame:
    T = perturb_pose(seq[i].T_cw, 0.05, 2.0, np.random.default_rng([0, i]))
    return QueryFrame(seq.load_rgb(i), T, int(round(seq[i].timestamp * 1e9)))


def _run(runtime, seq, frames, state=None):
    cam = seq.camera
    state = state or runtime.new_session("room", cam.K, cam.width, cam.height)
    out = []
    for i in frames:
        res, state = runtime.step(_frame(seq, i), state)
        out.append(res)
    return out, state


def _same(a, b) -> None:
    assert a.status == b.status and np.array_equal(a.T_cw, b.T_cw)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.valid, b.valid)
    assert np.array_equal(a.anchors_reliability, b.anchors_reliability)
    assert a.alpha_global == b.alpha_global and a.scale_initialised == b.scale_initialised


def test_route_gives_pose_anchors_and_metric_depth(runtime, seq):
    results, state = _run(runtime, seq, range(N_FRAMES))
    ok = [r for r in results if r.status.value == "OK"]
    assert len(ok) >= N_FRAMES - 1
    r = results[-1]
    assert r.scale_initialised and r.valid.mean() > 0.8 and r.depth.shape == (240, 320)
    gt = seq.load_depth(N_FRAMES - 1)
    m = r.valid & (gt > 0.3) & (gt < 20)
    # the map prior at the refined pose, calibrated: metric to a few per cent on a synthetic room
    assert np.median(np.abs(r.depth[m] - gt[m]) / gt[m]) < 0.05
    assert (
        len(r.anchors_reliability) == len(r.anchors_z)
        and ((r.anchors_reliability >= 0) & (r.anchors_reliability <= 1)).all()
    )
    assert [x.flow_used for x in results[:2]] == [False, True]
    relocalized = [x for x in results if x.pose_source == "reloc"]
    tracked = [x for x in results if x.pose_source == "track"]
    assert relocalized and tracked  # the first frame relocalizes, the realtime preset tracks after it
    assert {"render", "match", "pnp", "prior", "flow", "calibrator", "total"} <= set(relocalized[-1].timings_ms)
    assert {"track", "prior", "flow", "calibrator", "total"} <= set(tracked[-1].timings_ms)
    assert not {"render", "match", "pnp"} & set(tracked[-1].timings_ms)
    assert state.frame_index == N_FRAMES and state.nbytes < 5_000_000


def test_state_round_trips_exactly_and_resumes(runtime, seq):
    straight, _ = _run(runtime, seq, range(6))
    first, mid = _run(runtime, seq, range(3))
    blob = mid.to_bytes()
    back = SessionState.from_bytes(blob)
    assert back.to_bytes() == blob
    for f in ("K", "T_cw_last", "prev_image"):
        assert np.array_equal(getattr(back, f), getattr(mid, f))
    rest, _ = _run(runtime, seq, range(3, 6), state=back)
    for a, b in zip(straight, first + rest):
        _same(a, b)


def test_state_bytes_rejects_garbage_and_other_versions(runtime, seq):
    _, st = _run(runtime, seq, range(1))
    blob = st.to_bytes()
    with pytest.raises(InvalidInputError, match="cannot be decoded"):
        SessionState.from_bytes(blob[: len(blob) // 2])
    with pytest.raises(InvalidInputError, match="cannot be decoded"):
        SessionState.from_bytes(b"not a state")
    import io
    import json

    with np.load(io.BytesIO(blob)) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays["header"].tobytes())
    header["version"] = 99
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with pytest.raises(InvalidInputError, match="version 99"):
        SessionState.from_bytes(buf.getvalue())


@pytest.mark.parametrize(
    "bad, msg",
    [
        (lambda f: replace(f, timestamp_ns=0), "does not increase"),
        (lambda f: replace(f, image=f.image[:100]), "session's frames are 320x240"),
        (lambda f: replace(f, T_cw_coarse=np.full((4, 4), np.nan)), "T_cw_coarse"),
        (lambda f: replace(f, image=f.image.astype(np.float32)), "uint8"),
    ],
)
def test_rejected_frame_loses_nothing(runtime, seq, bad, msg):
    ref, _ = _run(runtime, seq, range(3))
    head, st = _run(runtime, seq, range(2))
    before = st.to_bytes()
    with pytest.raises(InvalidInputError, match=msg):
        runtime.step(bad(_frame(seq, 2)), st)
    assert st.to_bytes() == before
    res, _ = runtime.step(_frame(seq, 2), st)
    _same(res, ref[2])


def test_unknown_map_and_bad_session_size(runtime, seq):
    with pytest.raises(InvalidInputError, match="unknown map 'nope'"):
        runtime.new_session("nope", seq.camera.K, 320, 240)
    with pytest.raises(InvalidInputError):
        runtime.new_session("room", seq.camera.K, 8, 240)


def test_session_size_limits_name_the_range(runtime, seq):
    """On a map each side is 32..8192 px (frames are matched against renders); the cap holds for
    every transport because every transport creates its sessions here."""
    for w, h in ((31, 240), (320, 31), (8193, 240), (100_000, 100_000)):
        K = make_K(100.0, 100.0, min(w, 320) / 2 - 0.5, min(h, 240) / 2 - 0.5)
        with pytest.raises(
            InvalidInputError, match=rf"session frame width and height must be integers in 32\.\.8192 px, got {w}x{h}"
        ):
            runtime.new_session("room", K, w, h)
    for w, h in ((32, 32), (8192, 8192)):
        state = runtime.new_session("room", make_K(100.0, 100.0, 15.5, 15.5), w, h)
        assert (state.width, state.height) == (w, h)


def test_interleaved_sessions_share_one_runtime(runtime, seq):
    alone, _ = _run(runtime, seq, range(4))
    cam = seq.camera
    a = runtime.new_session("room", cam.K, cam.width, cam.height)
    b = runtime.new_session("room", cam.K, cam.width, cam.height)
    out_a = []
    for i in range(4):
        ra, a = runtime.step(_frame(seq, i), a)
        _, b = runtime.step(replace(_frame(seq, N_FRAMES - 1 - i), timestamp_ns=i + 1), b)  # another route between
        out_a.append(ra)
    for x, y in zip(alone, out_a):
        _same(x, y)


def test_serving_path_imports_no_torch(seq):
    code = textwrap.dedent(f"""
        import sys, numpy as np
        from ride.runtime.pipeline import QueryFrame, Runtime
        from ride.render.ply import read_ply
        from ride.data.sequence import Sequence
        seq = Sequence({str(seq.root)!r})
        rt = Runtime({{"room": read_ply({str(Path(seq.root) / "map.ply")!r})}}, prior="map")
        st = rt.new_session("room", seq.camera.K, 320, 240)
        for i in range(2):
            res, st = rt.step(QueryFrame(seq.load_rgb(i), seq[i].T_cw, i + 1), st)
        assert res.scale_initialised, res.status
        assert "torch" not in sys.modules, sorted(m for m in sys.modules if m.startswith("torch"))
        print("ok", rt.matcher_name)
    """)
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("ok xfeat_mnn")


def test_overlapped_prior_and_flow_give_the_same_results(seq):
    # a prior that needs no refined pose runs beside relocalization (PipelineConfig.overlap)
    from ride.runtime.pipeline import PipelineConfig

    gmap = {"room": read_ply(Path(seq.root) / "map.ply")}
    outs = []
    for overlap in (True, False):
        rt = Runtime(gmap, prior="simulated:1", config=PipelineConfig(overlap=overlap), threads=1)
        st = rt.new_session("room", seq.camera.K, 320, 240)
        res = []
        for i in range(3):
            r, st = rt.step(_frame(seq, i), st, depth_gt=seq.load_depth(i))
            res.append(r)
        outs.append(res)
    for a, b in zip(*outs):
        _same(a, b)
    assert outs[0][-1].flow_used and outs[0][-1].scale_initialised


def test_serving_renders_at_a_reduced_scale_and_the_scale_is_validated():
    from ride.errors import ConfigError
    from ride.reloc import LocalizerConfig
    from ride.runtime.pipeline import SERVING_RENDER_SCALE, PipelineConfig

    assert PipelineConfig().localizer.render_scale == SERVING_RENDER_SCALE < 1.0
    assert LocalizerConfig().render_scale == 1.0
    for bad in (0.1, 1.5):
        with pytest.raises(ConfigError, match="render_scale"):
            LocalizerConfig(render_scale=bad)


def _gt_anchors(seq: Sequence, i: int, n: int = 64):
    """n anchors read from the world's registered depth on a grid (pixel centres)."""
    depth = seq.load_depth(i)
    v, u = np.nonzero(depth > 0.3)
    pick = np.linspace(0, len(u) - 1, n).astype(int)
    return np.stack([u[pick], v[pick]], 1).astype(np.float32), depth[v[pick], u[pick]].astype(np.float32)


def test_caller_anchors_skip_relocalization_and_are_what_the_calibrator_sees(seq):
    """Given anchors (a depth sensor, the rgbd protocol): nothing is rendered or matched, the pose
    is the frame's own, the anchors come back as given with their world points, and the scale is
    metric (the anchors are ground truth, so the memory's α makes depth agree with them)."""
    from ride.runtime.pipeline import given_anchors

    runtime = Runtime({}, prior="simulated:3")  # no map: every frame must bring its anchors
    cam = seq.camera
    state = runtime.new_session(None, cam.K, cam.width, cam.height)
    for i in range(3):
        uv, z = _gt_anchors(seq, i)
        T = seq[i].T_cw
        a = given_anchors(uv, z, cam.K, T)
        p_c = (T[:3, :3] @ a.p_w.T.astype(np.float64) + T[:3, 3:4]).T  # back into the camera: z again
        np.testing.assert_allclose(p_c[:, 2], z, rtol=1e-5)
        res, state = runtime.step(
            QueryFrame(seq.load_rgb(i), T, int(round(seq[i].timestamp * 1e9))),
            state,
            depth_gt=seq.load_depth(i),
            anchors=a,
        )
        assert res.relocalized is False and "render" not in res.timings_ms and np.array_equal(res.T_cw, T)
        np.testing.assert_array_equal(res.anchors_uv, uv)
        assert res.prior is not None and res.prior.prior.shape == (cam.height, cam.width)
    d = res.depth[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
    assert res.scale_initialised and np.median(np.abs(np.log(d / z))) < 0.1
    with pytest.raises(InvalidInputError, match="no map"):
        runtime.step(_frame(seq, 3), state)
    with pytest.raises(InvalidInputError, match="anchors must be"):
        given_anchors(uv[:5], z[:4], cam.K, seq[0].T_cw)


def test_drop_anchors_relocalizes_but_the_memory_carries_the_scale(runtime, seq):
    """An anchor outage: the frame is located (status, pose and its source as usual) but the calibrator
    gets no anchors, so it reports none and keeps α from its memory (gain 0: α moves only by the
    Eq. 8 drift, which is small between neighbouring frames)."""
    cam = seq.camera
    _, state = _run(runtime, seq, [0, 1])
    res, _ = runtime.step(_frame(seq, 2), state, drop_anchors=True)
    ref, _ = runtime.step(_frame(seq, 2), state)
    assert res.pose_source == ref.pose_source and res.status == ref.status and np.array_equal(res.T_cw, ref.T_cw)
    assert len(res.anchors_z) == 0 and len(ref.anchors_z) > 0 and res.alpha_obs is None
    assert res.scale_initialised and res.valid.mean() > 0.5 and res.depth.shape == (cam.height, cam.width)
    assert abs(res.alpha_global - float(state.calibrator.alpha_global[0])) < 0.01


class TestTrackingBetweenRelocalizations:
    """The realtime preset (the default): the pose is tracked between relocalizations; the paper
    preset relocalizes every frame."""

    def test_default_tracks_and_says_so(self, runtime, seq):
        results, state = _run(runtime, seq, range(N_FRAMES))
        sources = [r.pose_source for r in results]
        assert sources[0] == "reloc" and "track" in sources, sources
        for r in results:
            assert r.relocalized == (r.pose_source == "reloc")
            assert ("track" in r.timings_ms) == (r.pose_source == "track" or "tracking failed" in r.message)
            assert ("render" in r.timings_ms) == r.relocalized
            assert r.cpu_ms["total"] > 0 and len(r.anchors_z) > 0
        tracked = [r for r in results if r.pose_source == "track"]
        assert all("tracked" in r.message and "map surface" in r.message for r in tracked)
        # the schedule: never more than reloc_interval - 1 tracked frames in a row
        run = longest = 0
        for s in sources:
            run = run + 1 if s == "track" else 0
            longest = max(longest, run)
        assert longest <= runtime.config.tracking.reloc_interval - 1
        # tracking continues the relocalized pose: its error stays at the relocalizations' level
        err = {s: [pose_error(r.T_cw, seq[r.index].T_cw)[0] for r in results if r.pose_source == s] for s in sources}
        assert np.median(err["track"]) < np.median(err["reloc"]) + 0.02, err

    def test_reloc_phase_brings_the_first_scheduled_relocalization_early(self, runtime, seq):
        """Phase p: the first scheduled relocalization is frame reloc_interval − (p mod interval)
        instead of reloc_interval; frame 0 relocalizes either way. A negative or fractional phase
        is refused."""
        cam, interval = seq.camera, runtime.config.tracking.reloc_interval
        for phase in (3, interval - 1, 2 * interval + 3):
            state = runtime.new_session("room", cam.K, cam.width, cam.height, reloc_phase=phase)
            results, _ = _run(runtime, seq, range(N_FRAMES), state)
            scheduled = [r.index for r in results if "scheduled" in r.message]
            assert results[0].pose_source == "reloc" and scheduled[:1] == [interval - phase % interval], [
                (r.index, r.pose_source, r.message) for r in results
            ]
        for bad in (-1, 2.5):
            with pytest.raises(InvalidInputError, match="reloc_phase"):
                runtime.new_session("room", cam.K, cam.width, cam.height, reloc_phase=bad)

    def test_paper_preset_relocalizes_every_frame(self, seq):
        from ride.config import load_config

        cfg = load_config(flags={"pipeline.preset": "paper", "pipeline.prior": "map"}, environ={})
        assert not cfg.pipeline.tracking.enabled and cfg.pipeline.localizer.render_scale == 1.0
        rt = cfg.pipeline.build_runtime({"room": read_ply(Path(seq.root) / "map.ply")})
        results, state = _run(rt, seq, range(4))
        assert all(r.relocalized and r.pose_source == "reloc" for r in results)
        assert state.track_points is None and state.track_gray is None

    def test_snapshot_mid_track_continues_identically(self, runtime, seq):
        _, state = _run(runtime, seq, range(3))
        assert state.track_points is not None and state.track_gray.shape == (seq.camera.height, seq.camera.width)
        restored = runtime.restore(state.to_bytes())
        a, _ = _run(runtime, seq, range(3, 6), state)
        b, _ = _run(runtime, seq, range(3, 6), restored)
        for x, y in zip(a, b):
            assert x.pose_source == y.pose_source
            _same(x, y)

    def test_version_2_snapshot_continues_by_relocalizing(self, runtime, seq):
        import io
        import json

        _, state = _run(runtime, seq, range(3))
        with np.load(io.BytesIO(state.to_bytes())) as z:
            arrays = {k: z[k] for k in z.files if not k.startswith(("track_", "map_"))}
        header = json.loads(arrays["header"].tobytes())
        header["version"] = 2
        for k in ("since_reloc", "reloc_points"):
            header.pop(k)
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        old = runtime.restore(buf.getvalue())
        assert old.track_points is None
        res, _ = runtime.step(_frame(seq, 3), old)
        assert res.pose_source == "reloc" and "nothing tracked" in res.message

    @pytest.mark.parametrize(
        "change, word",
        [
            (lambda a: a.update(track_gray=np.zeros((10, 10), np.uint8)), "track_gray"),
            (lambda a: a.update(map_z=a["map_z"][:-1]), "map points disagree"),
            (lambda a: a.pop("track_uv"), "not all of"),
            (lambda a: a.update(track_p_w=np.full_like(a["track_p_w"], np.nan)), "not finite"),
        ],
    )
    def test_bad_tracker_arrays_are_refused_by_name(self, runtime, seq, change, word):
        import io

        _, state = _run(runtime, seq, range(2))
        with np.load(io.BytesIO(state.to_bytes())) as z:
            arrays = {k: z[k] for k in z.files}
        change(arrays)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        with pytest.raises(InvalidInputError, match=word):
            runtime.restore(buf.getvalue())


def test_threads_size_every_onnx_session_and_none_spins(seq):
    """``threads`` reaches the prior, XFeat and the calibrator sessions; each one's intra-op pool
    sleeps between runs (a spinning pool burns the cores the other stages and sessions need)."""
    rt = Runtime({"room": read_ply(Path(seq.root) / "map.ply")}, prior="fastdepth", matcher="xfeat_mnn", threads=1)
    sessions = {"prior": rt.prior._session, "xfeat": rt.matcher.session, "calibrator": rt.calibrator._session}
    for name, sess in sessions.items():
        opts = sess.get_session_options()
        assert opts.intra_op_num_threads == 1, name
        assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0", name
    # a matcher setting of its own wins over the runtime's
    own = Runtime(
        {"room": read_ply(Path(seq.root) / "map.ply")},
        prior="map",
        matcher="xfeat_mnn",
        config=PipelineConfig(matcher=MatcherConfig(onnx_threads=2)),
        threads=1,
    )
    assert own.matcher.session.get_session_options().intra_op_num_threads == 2
