"""Shared fixtures of the service tests: a tiny synthetic route, one real Runtime (prior "map",
one onnxruntime thread) and the reference results of calling ``runtime.step`` directly."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from ride.data.sequence import Sequence
from ride.eval.reloc_eval import perturb_pose
from ride.render.ply import read_ply
from ride.runtime.pipeline import FrameResult, QueryFrame, Runtime, SessionState
from ride.synth import generate_sequence

N_FRAMES = 8


@pytest.fixture(scope="session")
def seq(tmp_path_factory) -> Sequence:
    root = generate_sequence(
        3,
        tmp_path_factory.mktemp("service") / "seq",
        n_frames=N_FRAMES,
        width=160,
        height=120,
        n_gaussians=20_000,
        progress=False,
    )
    return Sequence(root)


@pytest.fixture(scope="session")
def runtime(seq) -> Runtime:
    return Runtime({"room": read_ply(Path(seq.root) / "map.ply")}, prior="map", threads=1)


@pytest.fixture(scope="session")
def frames(seq) -> list[QueryFrame]:
    """The route's frames with coarse poses 5 cm / 2° off, seeded per frame."""
    return [
        QueryFrame(
            seq.load_rgb(i),
            perturb_pose(seq[i].T_cw, 0.05, 2.0, np.random.default_rng([0, i])),
            int(round(seq[i].timestamp * 1e9)),
        )
        for i in range(N_FRAMES)
    ]


@pytest.fixture(scope="session")
def reference(runtime, seq, frames) -> list[FrameResult]:
    """Results of stepping the whole route directly through the runtime."""
    state = runtime.new_session("room", seq.camera.K, seq.camera.width, seq.camera.height)
    out = []
    for f in frames:
        res, state = runtime.step(f, state)
        out.append(res)
    return out


class GatedRuntime:
    """The real runtime with a gate before every step, so a test can hold frames in a queue.
    ``entered`` counts steps that began; ``gate`` is open (set) unless a test closes it."""

    def __init__(self, runtime: Runtime):
        self.inner = runtime
        self.maps = runtime.maps
        self.identity = runtime.identity
        self.check_state = runtime.check_state
        self.gate = threading.Event()
        self.gate.set()
        self.entered = 0
        self._cond = threading.Condition()

    def new_session(self, *args, **kw) -> SessionState:
        return self.inner.new_session(*args, **kw)

    def step(self, frame: QueryFrame, state: SessionState):
        with self._cond:
            self.entered += 1
            self._cond.notify_all()
        assert self.gate.wait(timeout=60), "gate never opened"
        return self.inner.step(frame, state)

    def wait_entered(self, n: int, timeout_s: float = 30.0) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: self.entered >= n, timeout=timeout_s), f"{self.entered} < {n} steps"


@pytest.fixture
def gated(runtime) -> GatedRuntime:
    g = GatedRuntime(runtime)
    yield g
    g.gate.set()


def assert_same(a, b) -> None:
    """Bitwise equality of what a frame result carries (FrameResult or the client's RemoteResult)."""
    assert a.index == b.index and a.timestamp_ns == b.timestamp_ns and a.status == b.status
    assert np.array_equal(a.T_cw, b.T_cw)
    assert a.depth.dtype == b.depth.dtype == np.float32 and np.array_equal(a.depth, b.depth)
    assert np.array_equal(a.valid, b.valid)
    assert np.array_equal(a.anchors_uv, b.anchors_uv) and np.array_equal(a.anchors_z, b.anchors_z)
    assert np.array_equal(a.anchors_reliability, b.anchors_reliability)
    assert a.alpha_global == b.alpha_global and a.scale_initialised == b.scale_initialised


@pytest.fixture(scope="session")
def same():
    return assert_same


class FakeClock:
    """A monotonic clock the test moves by hand (seconds)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()
