"""What a runtime serves (ride.runtime.identity): content hashes of the calibrator, prior, matcher
and maps, written into every snapshot, and resuming refused on a runtime with other weights or
another map, by name."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from ride.calibrate.calibrator import MANIFEST_NAME, ONNX_NAME, graph_files, identity_sha256
from ride.data.sequence import Sequence
from ride.errors import IdentityMismatchError, InvalidInputError
from ride.eval.reloc_eval import perturb_pose
from ride.onnx_session import file_sha256
from ride.paths import ARTIFACTS
from ride.prior import PACKAGED_FASTDEPTH
from ride.render.gaussians import GaussianMap
from ride.render.ply import read_ply
from ride.runtime.identity import SHORT_HASH, ServedIdentity, StateIdentity, map_sha256
from ride.runtime.pipeline import PACKAGED_CALIBRATOR, STATE_VERSION, QueryFrame, Runtime, SessionState
from ride.synth import generate_sequence

N_FRAMES = 3


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Sequence:
    root = generate_sequence(
        3,
        tmp_path_factory.mktemp("identity") / "seq",
        n_frames=N_FRAMES,
        width=160,
        height=120,
        n_gaussians=20_000,
        progress=False,
    )
    return Sequence(root)


@pytest.fixture(scope="module")
def gmap(seq) -> GaussianMap:
    return read_ply(Path(seq.root) / "map.ply")


@pytest.fixture(scope="module")
def runtime(gmap) -> Runtime:
    return Runtime({"room": gmap}, prior="map", threads=1)


@pytest.fixture(scope="module")
def other_calibrator(tmp_path_factory) -> Path:
    """The packaged calibrator re-saved with another doc_string: the same graph, other bytes (as a
    retrained or re-exported calibrator would be), its manifest pinning the new sha256."""
    d = tmp_path_factory.mktemp("calibrator") / "calibrator"
    shutil.copytree(PACKAGED_CALIBRATOR, d)
    model = onnx.load(str(d / ONNX_NAME))
    model.doc_string = "another export of the RIDE calibrator (test)"
    onnx.save(model, str(d / ONNX_NAME))
    manifest = json.loads((d / MANIFEST_NAME).read_text())
    manifest["onnx_sha256"] = file_sha256(d / ONNX_NAME)
    (d / MANIFEST_NAME).write_text(json.dumps(manifest))
    return d


def _changed(gmap: GaussianMap) -> GaussianMap:
    """The same map with one Gaussian's opacity changed."""
    op = gmap.opacities.copy()
    op[0] = 0.5 * op[0] + 0.25
    return GaussianMap(gmap.means, gmap.scales, gmap.quats, op, gmap.sh)


def _frame(seq: Sequence, i: int) -> QueryFrame:
    T = perturb_pose(seq[i].T_cw, 0.05, 2.0, np.random.default_rng([0, i]))
    return QueryFrame(seq.load_rgb(i), T, round(seq[i].timestamp * 1e9))


def _snapshot(runtime: Runtime, seq: Sequence, n: int = 2) -> bytes:
    cam = seq.camera
    state = runtime.new_session("room", cam.K, cam.width, cam.height)
    for i in range(n):
        _, state = runtime.step(_frame(seq, i), state)
    return state.to_bytes()


def _short(sha: str) -> str:
    return sha[:SHORT_HASH]


class TestServedIdentity:
    def test_names_every_artifact_by_its_file_hash(self, runtime, gmap):
        ident = runtime.identity
        # the default (calibrator_aspect = fixed) runs and names the primary graph alone
        assert runtime.calibrators.sizes == [runtime.calibrator.working_size]
        assert ident.calibrator.sha256 == file_sha256(PACKAGED_CALIBRATOR / ONNX_NAME)
        assert ident.calibrator.manifest_version == runtime.calibrator.manifest["format_version"] == 1
        assert (ident.prior.spec, ident.prior.kind, ident.prior.sha256) == ("map", "map", None)
        assert ident.matcher.name == "xfeat_mnn" and ident.matcher.library is None
        assert ident.matcher.sha256 == file_sha256(ARTIFACTS / "xfeat" / "xfeat_backbone.onnx")
        (m,) = ident.maps
        assert (m.map_id, m.n_gaussians, m.sha256) == ("room", len(gmap), map_sha256(gmap))
        js = json.loads(json.dumps(ident.to_dict()))  # the JSON form is plain JSON
        assert js["maps"] == [{"map_id": "room", "sha256": m.sha256, "n_gaussians": len(gmap)}]
        assert js["calibrator"] == {"sha256": ident.calibrator.sha256, "manifest_version": 1}

    def test_every_working_size_is_in_the_identity_where_sessions_may_run_it(self, gmap):
        rt = Runtime({"room": gmap}, prior="map", calibrator_aspect="nearest")
        graphs = [file_sha256(p) for p in graph_files(PACKAGED_CALIBRATOR)]
        assert len(graphs) == len(rt.calibrators.sizes)
        assert rt.identity.calibrator.sha256 == identity_sha256(graphs)

    def test_learned_prior_and_opencv_matcher(self, gmap):
        rt = Runtime({"room": gmap}, prior="fastdepth#flip", matcher="sift", threads=1)
        p, m = rt.identity.prior, rt.identity.matcher
        assert (p.spec, p.kind, p.sha256) == ("fastdepth#flip", "learned", file_sha256(PACKAGED_FASTDEPTH))
        assert m.name == "sift" and m.sha256 is None and m.library.startswith("opencv ")

    def test_same_artifacts_same_identity(self, runtime, gmap, seq, tmp_path):
        copy = tmp_path / "elsewhere.ply"
        shutil.copy(Path(seq.root) / "map.ply", copy)
        rebuilt = GaussianMap(
            gmap.means.copy(), gmap.scales.copy(), gmap.quats.copy(), gmap.opacities.copy(), gmap.sh.copy()
        )
        for other_map in (read_ply(copy), rebuilt):  # another file, or the same arrays in memory
            other = Runtime({"room": other_map}, prior="map", threads=1)
            assert other.identity == runtime.identity
            assert other.identity.to_dict() == runtime.identity.to_dict()

    def test_changed_map_changes_only_its_hash(self, runtime, gmap):
        other = Runtime({"room": _changed(gmap)}, prior="map", threads=1).identity
        assert other.maps[0].sha256 != runtime.identity.maps[0].sha256
        assert other.maps[0].n_gaussians == runtime.identity.maps[0].n_gaussians
        assert (other.calibrator, other.prior, other.matcher) == (
            runtime.identity.calibrator,
            runtime.identity.prior,
            runtime.identity.matcher,
        )

    def test_map_hash_known_value(self):
        """Two hand-made Gaussians against the documented layout: a format tag, then per array its
        name and shape and its little-endian float32 bytes, in MAP_ARRAYS order."""
        arrays = {
            "means": np.array([[0, 0, 1], [1, 2, 3]], np.float32),
            "scales": np.full((2, 3), 0.1, np.float32),
            "quats": np.array([[1, 0, 0, 0], [0, 1, 0, 0]], np.float32),
            "opacities": np.array([0.5, 1.0], np.float32),
            "sh": np.zeros((2, 1, 3), np.float32),
        }
        h = hashlib.sha256(b"ride.gaussian_map/1\n")
        for name in ("means", "scales", "quats", "opacities", "sh"):
            h.update(f"{name} {list(arrays[name].shape)}\n".encode() + arrays[name].astype("<f4").tobytes())
        assert map_sha256(GaussianMap(**arrays)) == h.hexdigest()
        # the order of the Gaussians is part of the content
        swapped = {k: v[::-1].copy() for k, v in arrays.items()}
        assert map_sha256(GaussianMap(**swapped)) != h.hexdigest()


class TestSnapshotIdentity:
    def test_round_trip_keeps_it(self, runtime, seq):
        blob = _snapshot(runtime, seq)
        state = SessionState.from_bytes(blob)
        assert state.identity == runtime.identity.for_session("room")
        assert state.identity.map == runtime.identity.maps[0].sha256
        assert state.identity.calibrator == runtime.identity.calibrator.sha256
        with np.load(io.BytesIO(blob)) as z:  # the identity is in the header, readable without RIDE
            header = json.loads(z["header"].tobytes())
        assert header["version"] == STATE_VERSION == 4
        assert header["identity"] == state.identity.to_dict()
        assert SessionState.from_bytes(state.to_bytes()).identity == state.identity
        restored = runtime.restore(blob)
        assert restored.frame_index == 2 and restored.identity == state.identity

    def test_resume_with_another_map_is_refused_naming_the_map(self, runtime, gmap, seq):
        blob = _snapshot(runtime, seq)
        other = Runtime({"room": _changed(gmap)}, prior="map", threads=1)
        with pytest.raises(IdentityMismatchError) as e:
            other.restore(blob)
        msg = str(e.value)
        want = (
            f"map {_short(runtime.identity.maps[0].sha256)} (snapshot) vs "
            f"{_short(other.identity.maps[0].sha256)} (this runtime)"
        )
        assert want in msg and "'room'" in msg
        assert "calibrator" not in msg and "prior" not in msg and "matcher" not in msg

    def test_resume_with_another_calibrator_is_refused_naming_the_calibrator(
        self, runtime, gmap, seq, other_calibrator
    ):
        other = Runtime({"room": gmap}, prior="map", calibrator_dir=other_calibrator, threads=1)
        assert other.identity.calibrator.sha256 != runtime.identity.calibrator.sha256
        for made_by, resumed_on in ((runtime, other), (other, runtime)):
            blob = _snapshot(made_by, seq)
            with pytest.raises(IdentityMismatchError) as e:
                resumed_on.restore(blob)
            msg = str(e.value)
            assert (
                f"calibrator {_short(made_by.identity.calibrator.sha256)} (snapshot) vs "
                f"{_short(resumed_on.identity.calibrator.sha256)} (this runtime)"
            ) in msg
            assert "map " not in msg.split(":", 1)[1] and "prior" not in msg
            assert made_by.restore(blob).frame_index == 2  # its own runtime continues it

    def test_every_differing_field_is_named(self, runtime, gmap, seq):
        other = Runtime({"room": _changed(gmap)}, prior="fastdepth", matcher="orb", threads=1)
        with pytest.raises(IdentityMismatchError) as e:
            other.restore(_snapshot(runtime, seq, n=1))
        msg = str(e.value)
        assert f"prior map (snapshot) vs {_short(other.identity.prior.sha256)} (this runtime)" in msg
        assert f"matcher xfeat_mnn:{_short(runtime.identity.matcher.sha256)} (snapshot) vs orb:opencv " in msg
        assert f"map {_short(runtime.identity.maps[0].sha256)} (snapshot)" in msg and "calibrator" not in msg

    def test_older_and_malformed_headers_are_refused(self, runtime, seq):
        blob = _snapshot(runtime, seq, n=1)
        with np.load(io.BytesIO(blob)) as z:
            arrays = {k: z[k] for k in z.files}
        header = json.loads(arrays["header"].tobytes())

        def with_header(**kw) -> bytes:
            h = {k: v for k, v in {**header, **kw}.items() if v is not ...}
            buf = io.BytesIO()
            np.savez(buf, **{**arrays, "header": np.frombuffer(json.dumps(h).encode(), np.uint8)})
            return buf.getvalue()

        with pytest.raises(InvalidInputError, match="version 1 comes from an older RIDE.*start a new session"):
            SessionState.from_bytes(with_header(version=1, identity=...))
        with pytest.raises(InvalidInputError, match="lack K or a header field"):
            SessionState.from_bytes(with_header(identity=...))
        with pytest.raises(InvalidInputError, match="identity calibrator must be a non-empty string"):
            SessionState.from_bytes(with_header(identity={**header["identity"], "calibrator": 7}))
        with pytest.raises(InvalidInputError, match="session state width and height must be integers in 16..8192"):
            SessionState.from_bytes(with_header(width="160"))

    def test_state_identity_round_trips_and_compares_by_field(self, runtime):
        s = runtime.identity.for_session("room")
        assert StateIdentity.from_dict(s.to_dict()) == s
        assert s.differences(s) == []
        assert isinstance(runtime.identity, ServedIdentity)
        with pytest.raises(InvalidInputError, match="unknown map 'hall'"):
            runtime.identity.for_session("hall")
