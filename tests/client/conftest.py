"""Fixtures of the thin-client tests: a tiny synthetic route, one real Runtime (prior "map"), a
real in-process gRPC server, and a TCP proxy in front of it whose connections a test can cut
(a broken network path to a live replica; nothing of the server is mocked)."""

from __future__ import annotations

import hashlib
import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from ride.data.sequence import Sequence
from ride.render.ply import read_ply
from ride.runtime.pipeline import QueryFrame, Runtime
from ride.synth import generate_sequence
from ride_client import Frame, NewSession
from service.grpc_server import ServerSettings, serve
from service.main import coarse_frames

N_FRAMES = 10


@pytest.fixture(scope="session")
def client_seq(tmp_path_factory) -> Sequence:
    root = generate_sequence(
        3,
        tmp_path_factory.mktemp("client") / "seq",
        n_frames=N_FRAMES,
        width=160,
        height=120,
        n_gaussians=20_000,
        progress=False,
    )
    return Sequence(root)


@pytest.fixture(scope="session")
def client_runtime(client_seq) -> Runtime:
    return Runtime({"room": read_ply(Path(client_seq.root) / "map.ply")}, prior="map", threads=1)


@pytest.fixture(scope="session")
def route_frames(client_seq) -> list[Frame]:
    """The route's frames with coarse poses 5 cm / 2° off, seeded per frame, as ride_client Frames."""
    frames = coarse_frames(client_seq, list(range(N_FRAMES)), seed=0, noise_t_m=0.05, noise_r_deg=2.0)
    return [Frame.of(f) for f in frames]


@pytest.fixture(scope="session")
def new_session(client_seq) -> NewSession:
    cam = client_seq.camera
    return NewSession("room", cam.K, cam.width, cam.height)


@pytest.fixture(scope="session")
def reference_sha(client_runtime, client_seq, route_frames) -> list[str]:
    """sha256 of each frame's float32 depth bytes, stepping the route directly through the runtime."""
    cam = client_seq.camera
    state = client_runtime.new_session("room", cam.K, cam.width, cam.height)
    out = []
    for f in route_frames:
        res, state = client_runtime.step(QueryFrame(f.image, f.T_cw_coarse, f.timestamp_ns), state)
        out.append(hashlib.sha256(np.ascontiguousarray(res.depth, "<f4").tobytes()).hexdigest())
    return out


@pytest.fixture(scope="module")
def ride_server(client_runtime):
    srv = serve(
        client_runtime, port=0, settings=ServerSettings(max_sessions=8, max_queued_frames=4, reloc_phases=False)
    )
    yield srv
    srv.stop(grace_s=1)


class GatedRuntime:
    """The real runtime with a gate before step number ``hold_step`` (1 = the first step): that
    step waits until ``gate`` is set; ``wait_entered(n)`` waits until n steps began."""

    def __init__(self, runtime: Runtime):
        self.inner = runtime
        self.maps = runtime.maps
        self.identity = runtime.identity
        self.check_state = runtime.check_state
        self.gate = threading.Event()
        self.hold_step: int | None = None
        self.entered = 0
        self._cond = threading.Condition()

    def new_session(self, *args, **kw):
        return self.inner.new_session(*args, **kw)

    def step(self, frame, state):
        with self._cond:
            self.entered += 1
            n = self.entered
            self._cond.notify_all()
        if n == self.hold_step:
            assert self.gate.wait(timeout=60), "gate never opened"
        return self.inner.step(frame, state)

    def wait_entered(self, n: int, timeout_s: float = 30.0) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: self.entered >= n, timeout=timeout_s), f"{self.entered} < {n} steps"


@pytest.fixture
def gated_server(client_runtime):
    g = GatedRuntime(client_runtime)
    srv = serve(
        lambda: g,
        port=0,
        settings=ServerSettings(max_sessions=4, max_queued_frames=4, warmup=False, reloc_phases=False),
    )
    srv.gated = g
    yield srv
    g.gate.set()
    srv.stop(grace_s=1)


class TcpProxy:
    """A TCP forwarder 127.0.0.1:port → target; ``cut()`` breaks every connection open now (both
    sides see a reset), new connections are forwarded again."""

    def __init__(self, target_port: int):
        self.target = ("127.0.0.1", target_port)
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.connections = 0
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = False
        threading.Thread(target=self._accept, daemon=True, name="proxy-accept").start()

    def _accept(self) -> None:
        while True:
            try:
                down, _ = self.listener.accept()
            except OSError:
                return
            try:
                up = socket.create_connection(self.target)
            except OSError:
                down.close()
                continue
            with self._lock:
                self.connections += 1
                self._socks += [down, up]
            for a, b in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True, name="proxy-pump").start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")  # RST
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    def close(self) -> None:
        self.listener.close()
        self.cut()


@pytest.fixture
def proxy_to():
    """proxy_to(port) → a TcpProxy in front of that port, closed after the test."""
    made = []

    def make(port: int) -> TcpProxy:
        made.append(TcpProxy(port))
        return made[-1]

    yield make
    for p in made:
        p.close()


@pytest.fixture
def proxy(ride_server, proxy_to) -> TcpProxy:
    return proxy_to(ride_server.port)
