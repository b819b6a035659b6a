"""A fleet of real processes for tests, without Docker: Redis, ``ride serve`` replicas, nginx.

    from tests.fleet import Balancer, Replica, redis_server, start_all, synth_map

    redis = redis_server(tmp_path)                               # redis-server on a free port
    room = synth_map(tmp_path / "world")                         # a small synthetic map, ~2 s
    a = Replica("a", {"room": room}, tmp_path, state_store=redis.url)
    b = Replica("b", {"room": room}, tmp_path, state_store=redis.url)
    start_all(a, b)                                              # both load at once
    lb = Balancer([a, b], tmp_path).start()                      # nginx in front of both
    lb.health()                                                  # "SERVING", through nginx
    a.kill(); redis.restart(); b.pause(); b.resume(); a.start()  # failures, on the same ports
    ...
    lb.stop(); a.stop(); b.stop(); redis.stop()                  # or use each as a context manager

Every process logs to a file in its folder (``.log_path``, ``.log_text()``) and is stopped when
the test process exits, also after a failure. A missing ``redis-server`` or ``nginx`` skips the
test naming the Debian package (``.ci/run`` installs both); ``redis_server`` also needs the
``redis`` Python package for its PING. A plain module, not a conftest: see tests/shared_paths.py.
"""

from __future__ import annotations

import atexit
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
NGINX_TEMPLATE = REPO / "deploy" / "nginx" / "ride.conf.template"
HOST = "127.0.0.1"
_SERVING = re.compile(r"on [^\s]+:(\d+) \(gRPC, health SERVING")
_PLACEHOLDER = re.compile(r"\$\{([A-Z][A-Z0-9_]*)\}")
_LIVE: set[_Process] = set()


def free_port(host: str = HOST) -> int:
    """A TCP port nothing listens on now (bound once, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def find_program(name: str, package: str) -> str:
    """The path of executable ``name`` (also in /usr/sbin and /sbin, off a user's PATH), or skip
    the test naming the Debian ``package`` that brings it."""
    path = shutil.which(name) or next(
        (str(p) for d in ("/usr/sbin", "/sbin", "/usr/local/sbin") if os.access(p := Path(d) / name, os.X_OK)), None
    )
    if path is None:
        pytest.skip(f"{name} is not installed (Debian package {package}: apt-get install {package})")
    return path


def synth_map(out_dir: str | Path, *, seed: int = 3, n_gaussians: int = 20_000) -> Path:
    """A small synthetic world's ``map.ply`` (160×120 route of 2 frames; about 2 s the first time,
    reused when ``out_dir`` already has it). ``ride serve --prior map`` loads it in seconds."""
    out = Path(out_dir)
    if not (out / "map.ply").is_file():
        from ride.synth import generate_sequence

        generate_sequence(seed, out, n_frames=2, width=160, height=120, n_gaussians=n_gaussians, progress=False)
    return out / "map.ply"


def _wait(what: str, ok, timeout: float, proc: subprocess.Popen | None = None, log: Path | None = None) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = ok()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            tail = log.read_text(errors="replace")[-3000:] if log and log.exists() else ""
            raise RuntimeError(f"{what}: the process exited with {proc.returncode} first\n{tail}")
        if time.monotonic() > deadline:
            tail = log.read_text(errors="replace")[-3000:] if log and log.exists() else ""
            raise TimeoutError(f"{what}: not within {timeout:.0f} s\n{tail}")
        time.sleep(0.05)


class _Process:
    """A subprocess whose output goes to ``log_path``; stopped at exit if a test leaves it."""

    name = "process"

    def __init__(self, dir: Path):
        self.dir = Path(dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log_path = self.dir / f"{self.name}.log"
        self.proc: subprocess.Popen | None = None
        self.paused = False

    def _spawn(self, argv: list[str], env: Mapping[str, str] | None = None, cwd: Path | None = None) -> None:
        if self.running:
            raise RuntimeError(f"{self.name} is already running (pid {self.proc.pid})")
        with open(self.log_path, "ab") as log:
            log.write(f"--- start {time.strftime('%H:%M:%S')}: {' '.join(argv)}\n".encode())
            log.flush()
            self.proc = subprocess.Popen(
                argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=cwd
            )
        self.paused = False
        _LIVE.add(self)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode if self.proc is not None else None

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def pause(self) -> None:
        """SIGSTOP: the process keeps its sockets (the kernel still accepts connections) but
        answers nothing, a stalled replica."""
        self._signal(signal.SIGSTOP)
        self.paused = True

    def resume(self) -> None:
        """SIGCONT after ``pause``."""
        self._signal(signal.SIGCONT)
        self.paused = False

    def kill(self) -> int:
        """SIGKILL, a crash: nothing is flushed or released. Returns the exit status (-9)."""
        if self.running:
            self.proc.kill()
            self.proc.wait(timeout=30)
        self.paused = False
        _LIVE.discard(self)
        return self.returncode

    def terminate(self, timeout: float = 60.0) -> int:
        """SIGTERM and wait for the exit (a paused process is resumed first, else it would never
        see the signal); SIGKILL after ``timeout``. Returns the exit status."""
        if self.running:
            if self.paused:
                self.resume()
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        _LIVE.discard(self)
        return self.returncode

    def stop(self, timeout: float = 60.0) -> int:
        """The graceful stop (SIGTERM, wait); ``start()`` again reuses the same port."""
        return self.terminate(timeout)

    def _signal(self, sig: int) -> None:
        if not self.running:
            raise RuntimeError(f"{self.name} is not running")
        self.proc.send_signal(sig)

    def __enter__(self):
        if not self.running:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self, timeout: float = 60.0):  # pragma: no cover - every subclass has its own
        raise NotImplementedError


@atexit.register
def _stop_leftovers() -> None:
    for p in list(_LIVE):
        try:
            p.kill()
        except Exception:
            pass


# ---- Redis -------------------------------------------------------------------------------------


class RedisServer(_Process):
    """``redis-server`` on ``port`` of 127.0.0.1, without persistence (``--save '' --appendonly
    no``): a restart loses every key, as a Redis pod without a volume does."""

    name = "redis"

    def __init__(self, dir: str | Path, *, port: int | None = None):
        self.binary = find_program("redis-server", "redis-server")
        pytest.importorskip("redis", reason="the redis Python package (pip install redis) talks to redis-server")
        super().__init__(Path(dir))
        self.port = port or free_port()
        self.host = HOST

    @property
    def url(self) -> str:
        """``redis://127.0.0.1:PORT/0``, the value of ``server.state_store``."""
        return f"redis://{self.host}:{self.port}/0"

    def client(self, **kw):
        """A ``redis.Redis`` on this server (decode_responses=False unless given)."""
        import redis

        return redis.Redis(host=self.host, port=self.port, socket_timeout=kw.pop("socket_timeout", 5), **kw)

    def ping(self) -> bool:
        import redis

        try:
            with self.client(socket_timeout=0.5, socket_connect_timeout=0.5) as c:
                return bool(c.ping())
        except (redis.ConnectionError, redis.TimeoutError, OSError):
            return False

    def start(self, timeout: float = 20.0) -> RedisServer:
        """Start on ``self.port`` and wait until it answers PING."""
        argv = [self.binary, "--port", str(self.port), "--bind", self.host, "--save", "", "--appendonly", "no"]
        argv += ["--dir", str(self.dir), "--daemonize", "no", "--protected-mode", "no"]
        self._spawn(argv)
        _wait(f"redis-server on {self.port}", self.ping, timeout, self.proc, self.log_path)
        return self

    def stop(self, timeout: float = 30.0) -> int:
        return self.terminate(timeout)

    def restart(self, timeout: float = 20.0) -> RedisServer:
        """Stop (SIGTERM) and start again on the same port: every key is gone."""
        self.stop()
        return self.start(timeout)


def redis_server(tmp_path: str | Path, *, port: int | None = None, start: bool = True) -> RedisServer:
    """A ``RedisServer`` in ``tmp_path/redis`` on a free port (or ``port``), started unless
    ``start=False``; skips the test when redis-server or the redis package is missing."""
    r = RedisServer(Path(tmp_path) / "redis", port=port)
    return r.start() if start else r


# ---- replicas ----------------------------------------------------------------------------------


class Replica(_Process):
    """One ``ride serve`` subprocess on ``grpc_port`` of 127.0.0.1 (a free one unless given, kept
    across ``stop()`` / ``start()``), serving ``maps`` (NAME → .ply) with prior ``map`` and one
    onnxruntime thread unless ``args`` say otherwise.

    ``state_store`` (e.g. ``RedisServer.url``) sets ``server.state_store`` and names the replica
    ``server.replica_id = name``; ``settings`` are ``--set`` overrides (``{"server.lease_ttl_s":
    1.0}``); ``env`` adds environment variables (the caller's RIDE_* variables are never passed
    on); ``http_port=0`` picks a free HTTP port (``None``: no HTTP app). ``start()`` returns once
    the replica prints "health SERVING"."""

    def __init__(
        self,
        name: str,
        maps: Mapping[str, str | Path],
        dir: str | Path,
        *,
        grpc_port: int | None = None,
        http_port: int | None = None,
        state_store: str | None = None,
        settings: Mapping[str, Any] | None = None,
        env: Mapping[str, str] | None = None,
        args: Iterable[str] = (),
        prior: str = "map",
        threads: int = 1,
        max_sessions: int = 4,
    ):
        self.name = name
        super().__init__(Path(dir) / f"replica-{name}")
        self.maps = {k: Path(v) for k, v in maps.items()}
        self.grpc_port = grpc_port or free_port()
        self.http_port = free_port() if http_port == 0 else http_port
        self.state_store = state_store
        self.settings = dict(settings or {})
        self.env = dict(env or {})
        self.args = list(args)
        self.prior = prior
        self.threads = threads
        self.max_sessions = max_sessions
        self.starts = 0

    @property
    def address(self) -> str:
        """``127.0.0.1:PORT``, the gRPC target."""
        return f"{HOST}:{self.grpc_port}"

    def argv(self) -> list[str]:
        """The command line of ``ride serve`` this replica runs."""
        code = "import sys; from ride.cli import main; sys.exit(main(sys.argv[1:]))"
        argv = [sys.executable, "-c", code, "serve", "--host", HOST, "--grpc-port", str(self.grpc_port)]
        for k, v in self.maps.items():
            argv += ["--map", f"{k}={v}"]
        argv += ["--prior", self.prior, "--threads", str(self.threads), "--max-sessions", str(self.max_sessions)]
        if self.http_port is not None:
            argv += ["--http-port", str(self.http_port)]
        sets = dict(self.settings)
        if self.state_store is not None:
            sets = {"server.state_store": self.state_store, "server.replica_id": self.name} | sets
        for k, v in sets.items():
            argv += ["--set", f"{k}={_text(v)}"]
        return argv + self.args

    def environ(self) -> dict[str, str]:
        base = {k: v for k, v in os.environ.items() if not k.upper().startswith("RIDE_")}
        return base | {"PYTHONUNBUFFERED": "1"} | self.env

    def start(self, timeout: float = 120.0) -> Replica:
        """Start (again) on the same ports; wait for "health SERVING" in this start's output."""
        self.spawn()
        return self.wait_serving(timeout)

    def spawn(self) -> Replica:
        """Start the process without waiting (``wait_serving`` waits); ``start_all`` starts many."""
        self._offset = self.log_path.stat().st_size if self.log_path.exists() else 0
        self._spawn(self.argv(), env=self.environ(), cwd=REPO)
        self.starts += 1
        return self

    def wait_serving(self, timeout: float = 120.0) -> Replica:
        """Wait until this start's output says "health SERVING" on ``grpc_port``."""

        def serving() -> bool:
            with open(self.log_path, "rb") as f:
                f.seek(self._offset)
                m = _SERVING.search(f.read().decode(errors="replace"))
            return bool(m) and int(m.group(1)) == self.grpc_port

        _wait(f"replica {self.name} on {self.grpc_port}", serving, timeout, self.proc, self.log_path)
        return self

    def channel(self, **options):
        import grpc

        return grpc.insecure_channel(self.address, options=list(options.items()))

    def health(self, service: str = "ride.v1.Ride", timeout: float = 5.0) -> str:
        """This replica's gRPC health status name (``SERVING``, ``NOT_SERVING``, ...)."""
        return health_check(self.address, service, timeout)


def start_all(*replicas: Replica, timeout: float = 120.0) -> list[Replica]:
    """Start replicas side by side (their model loads overlap) and wait until each serves."""
    for r in replicas:
        r.spawn()
    return [r.wait_serving(timeout) for r in replicas]


def _text(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def health_check(address: str, service: str = "ride.v1.Ride", timeout: float = 5.0) -> str:
    """``grpc.health.v1.Health/Check`` of ``service`` at ``address``: the status name, or the
    gRPC error code's name when the call fails (``UNAVAILABLE``, ``DEADLINE_EXCEEDED``, ...)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(address) as ch:
        try:
            r = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout)
        except grpc.RpcError as e:
            return e.code().name
    return health_pb2.HealthCheckResponse.ServingStatus.Name(r.status)


# ---- the balancer ------------------------------------------------------------------------------


def render_template(text: str, values: Mapping[str, Any]) -> str:
    """``${NAME}`` placeholders replaced as envsubst would; a placeholder without a value is an
    error (nginx's own ``$name`` variables are left alone)."""
    missing = sorted({m for m in _PLACEHOLDER.findall(text) if m not in values})
    if missing:
        raise KeyError(f"no value for {', '.join(missing)}")
    return _PLACEHOLDER.sub(lambda m: str(values[m.group(1)]), text)


def upstream_lines(addresses: Iterable[str], *, params: str = "max_fails=1 fail_timeout=2s") -> str:
    """``server ADDR PARAMS;`` for each address, the value of ``${UPSTREAMS}``."""
    return " ".join(f"server {' '.join(filter(None, (a, params)))};" for a in addresses)


class Balancer(_Process):
    """nginx started directly (``nginx -p DIR -c DIR/nginx.conf -g 'daemon off;'``) with the
    rendered ``deploy/nginx/ride.conf.template`` included in a minimal ``nginx.conf`` whose pid,
    logs and temp folders are in ``dir/nginx``; gRPC on ``port`` (free unless given).

    ``upstreams`` are replicas or ``HOST:PORT`` strings; the HTTP listener (``http_port``)
    balances the replicas' HTTP ports where they have one (else it answers 502). ``reload()``
    renders again (after ``upstreams`` changed) and sends SIGHUP."""

    name = "nginx"

    def __init__(
        self,
        upstreams: Iterable[Replica | str],
        dir: str | Path,
        *,
        port: int | None = None,
        http_port: int | None = None,
        template: str | Path = NGINX_TEMPLATE,
        upstream_params: str = "max_fails=1 fail_timeout=2s",
    ):
        self.binary = find_program("nginx", "nginx")
        super().__init__(Path(dir) / "nginx")
        self.upstreams = list(upstreams)
        self.port = port or free_port()
        self.http_port = http_port or free_port()
        self.template = Path(template)
        self.upstream_params = upstream_params
        self.conf_path = self.dir / "nginx.conf"
        self.error_log = self.dir / "error.log"
        self.access_log = self.dir / "access.log"

    @property
    def address(self) -> str:
        return f"{HOST}:{self.port}"

    def values(self) -> dict[str, str]:
        """The placeholders' values."""
        grpc_addrs = [u.address if isinstance(u, Replica) else str(u) for u in self.upstreams]
        http_addrs = [f"{HOST}:{u.http_port}" for u in self.upstreams if isinstance(u, Replica) and u.http_port]
        http = upstream_lines(http_addrs, params=self.upstream_params) if http_addrs else "server 127.0.0.1:9 down;"
        return {
            "LISTEN_PORT": f"{HOST}:{self.port}",  # nginx's listen takes a port or HOST:PORT
            "UPSTREAMS": upstream_lines(grpc_addrs, params=self.upstream_params),
            "HTTP_LISTEN_PORT": f"{HOST}:{self.http_port}",
            "HTTP_UPSTREAMS": http,
        }

    def render(self) -> Path:
        """Write ``ride.conf`` (the template rendered) and the ``nginx.conf`` around it."""
        for sub in ("tmp/body", "tmp/proxy", "tmp/fastcgi", "tmp/uwsgi", "tmp/scgi"):
            (self.dir / sub).mkdir(parents=True, exist_ok=True)
        (self.dir / "ride.conf").write_text(render_template(self.template.read_text(), self.values()))
        d = self.dir
        user = "user root;\n" if os.geteuid() == 0 else ""  # workers of a root master: the tmp folders are 0700
        self.conf_path.write_text(
            f"{user}worker_processes 1;\npid {d}/nginx.pid;\nerror_log {self.error_log} info;\n"
            "events { worker_connections 512; }\n"
            "http {\n"
            '    log_format ride \'$remote_addr "$request" $status upstream=$upstream_addr '
            "upstream_status=$upstream_status time=$request_time';\n"
            f"    access_log {self.access_log} ride;\n"
            f"    client_body_temp_path {d}/tmp/body;\n    proxy_temp_path {d}/tmp/proxy;\n"
            f"    fastcgi_temp_path {d}/tmp/fastcgi;\n    uwsgi_temp_path {d}/tmp/uwsgi;\n"
            f"    scgi_temp_path {d}/tmp/scgi;\n"
            f"    include {d}/ride.conf;\n"
            "}\n"
        )
        return self.conf_path

    def _cmd(self, *extra: str) -> list[str]:
        return [self.binary, "-p", str(self.dir), "-e", str(self.error_log), "-c", str(self.conf_path), *extra]

    def check(self) -> subprocess.CompletedProcess:
        """``nginx -t`` on the rendered configuration (returncode 0 and "test is successful")."""
        self.render()
        return subprocess.run(self._cmd("-t", "-g", "daemon off;"), capture_output=True, text=True, timeout=30)

    def start(self, timeout: float = 20.0) -> Balancer:
        """Render, start, wait until the gRPC port accepts connections."""
        self.render()
        self._spawn(self._cmd("-g", "daemon off;"), cwd=self.dir)

        def listening() -> bool:
            try:
                with socket.create_connection((HOST, self.port), timeout=0.5):
                    return True
            except OSError:
                return False

        _wait(f"nginx on {self.port}", listening, timeout, self.proc, self.error_log)
        return self

    def reload(self) -> None:
        """Render again and SIGHUP: nginx re-reads its upstreams (old workers finish their calls)."""
        self.render()
        self._signal(signal.SIGHUP)
        time.sleep(0.5)

    def stop(self, timeout: float = 30.0) -> int:
        """SIGQUIT, nginx's graceful stop."""
        if self.running:
            self.proc.send_signal(signal.SIGQUIT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        _LIVE.discard(self)
        return self.returncode

    def health(self, service: str = "ride.v1.Ride", timeout: float = 5.0) -> str:
        """The gRPC health status of ``service`` through the balancer."""
        return health_check(self.address, service, timeout)

    def upstreams_used(self, path: str = "") -> list[str]:
        """The upstream address(es) of each request in the access log (whose request line has
        ``path``), in order; a retried request lists each replica it tried, comma-separated."""
        if not self.access_log.exists():
            return []
        rx = re.compile(r'"([^"]*)" \d+ upstream=(.*?) upstream_status=')
        lines = self.access_log.read_text().splitlines()
        return [m.group(2).replace(" ", "") for line in lines if (m := rx.search(line)) and path in m.group(1)]

    def log_text(self) -> str:
        parts = [super().log_text()] + [p.read_text(errors="replace") for p in (self.error_log,) if p.exists()]
        return "\n".join(parts)
