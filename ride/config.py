"""One configuration for the pipeline and the server: ``RideConfig`` (STYLE.md "Configuration").

    cfg = load_config(file="ride.toml", sets=["server.grpc_port=0"], flags={"pipeline.prior": "map"})
    runtime = cfg.pipeline.build_runtime(maps)   # the one place a Runtime is built from settings
    print(format_config(cfg))                    # TOML, every value with the layer it came from

Two sections:

- ``pipeline``: what the runtime computes. The prior spec, the matcher, the calibrator and its
  onnxruntime threads, and the stages' own frozen dataclasses as nested tables: ``localizer``
  (``LocalizerConfig``, with ``render``, ``pnp``, ``anchors``), ``matching`` (``MatcherConfig``)
  and ``flow`` (``FlowConfig``). Every field of those dataclasses is a key, validated by the
  dataclass itself: a new stage setting is a new dataclass field and nothing else.
- ``server``: one replica's deployment, read by the gRPC server and the HTTP app alike: where it
  listens, which maps it serves, its limits and its access (API keys, TLS).

Layers, each overriding the one before: the defaults ← a TOML file (``--config FILE``, else
``$RIDE_CONFIG``) ← the ``RIDE_*`` environment ← ``--set KEY=VALUE`` (repeatable) ← the command's
own flags (``FLAGS``). Every key has the environment name ``RIDE_<SECTION>__<KEY>[__<SUBKEY>...]``
(``RIDE_SERVER__GRPC_PORT``, ``RIDE_PIPELINE__LOCALIZER__SECOND_PASS``); the server keys and four
pipeline keys also have a short one (``SHORT_ENV``: ``RIDE_GRPC_PORT``, ``RIDE_MAPS``,
``RIDE_PRIOR``, ``RIDE_SECOND_PASS``, ...). Text values (environment, ``--set``) are read by the
key's type: ``none`` (or empty) is None for an optional key, ``[...]`` and ``{...}`` are JSON, and
lists and maps may be comma-separated (``RIDE_MAPS=room=a.ply,lab=b.ply``).

An unknown key is an error at any depth, in a file, in ``--set`` and in the environment (every
``RIDE_*`` variable must name a key), with a did-you-mean hint; a bad value is a ConfigError
naming the key and the layer it came from.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import ipaddress
import json
import logging
import math
import os
import re
import tomllib
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from ride.errors import ConfigError
from ride.flow import FlowConfig
from ride.hints import did_you_mean, unknown_name
from ride.paths import ARTIFACTS
from ride.prior import DEFAULT_PRIOR, PRIOR_SCHEMES
from ride.reloc import LocalizerConfig
from ride.reloc.matching import DEFAULT_MATCHER, MATCHER_NAMES, MatcherConfig
from ride.reloc.tracking import TrackingConfig
from ride.runtime.pipeline import PipelineConfig

ENV_PREFIX = "RIDE_"
CONFIG_ENV = "RIDE_CONFIG"  # the TOML file when --config is not given
MiB = 2**20
LAYERS = ("default", "preset", "file", "env", "set", "flag")  # in the order they apply
_STEP = PipelineConfig()  # the serving defaults of the frame step


def _split(value: Any) -> Any:
    """``"a,b"`` → ``["a", "b"]``; anything else unchanged (pydantic checks it)."""
    if isinstance(value, str):
        return [x.strip() for x in value.split(",") if x.strip()]
    return value


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


# Presets: named sets of pipeline defaults, applied above the built-in defaults and below every
# other layer (``pipeline.preset``, ``--preset``, ``RIDE_PRESET``). ``realtime`` is the built-in
# default: the pose is tracked between relocalizations, the render is at 0.6 of the frame, a
# quantized prior runs with float activations. ``paper`` is the paper's protocol: every frame
# relocalizes against a full-size render, and the quantized prior runs exactly as its graph says.
PRESETS: dict[str, dict[tuple[str, ...], Any]] = {
    "realtime": {},
    "paper": {
        ("pipeline", "tracking", "enabled"): False,
        ("pipeline", "localizer", "render_scale"): 1.0,
        ("pipeline", "prior_qdq"): "exact",
    },
}
DEFAULT_PRESET = "realtime"


class PipelineSettings(_Section):
    """What the runtime computes; ``build_runtime`` turns it into a ``Runtime``."""

    preset: Literal["realtime", "paper"] = Field(
        DEFAULT_PRESET,
        description="named defaults: realtime (track the pose between relocalizations, render at 0.6) "
        "| paper (relocalize every frame against a full-size render)",
    )
    prior: str = Field(
        DEFAULT_PRIOR,
        description="prior spec: fastdepth (packaged) | onnx:PATH[#flip,multiscale,exact|float|fused] "
        "| map | simulated[:SEED] (simulated needs ground truth)",
    )
    prior_qdq: Literal["exact", "float", "fused"] = Field(
        "float",
        description="how a quantized (QDQ) ONNX prior runs: float (weights dequantized at load, float "
        "activations) | exact (the QDQ graph unfused) | fused (onnxruntime's int8 kernels, for VNNI CPUs); "
        "a spec flag (#exact, #float, #fused) wins",
    )
    matcher: str = Field(DEFAULT_MATCHER, description=f"matcher: {' | '.join(MATCHER_NAMES)}")
    threads: int = Field(
        2, ge=1, le=256, description="onnxruntime intra-op threads of each graph (prior, XFeat, calibrator)"
    )
    calibrator_dir: Path = Field(ARTIFACTS / "calibrator", description="folder of calibrator.onnx and its manifest")
    calibrator_aspect: Literal["nearest", "fixed"] = Field(
        "fixed",
        description="which working size a session's calibrator runs at: fixed (the primary graph's, the "
        "frame resized to it; chosen on the validation worlds, docs/RESULTS.md 'Choosing the shipped "
        "calibrator') | nearest (the exported size whose aspect ratio is nearest the frame's, "
        "calibrator_dir/sizes/)",
    )
    providers: tuple[str, ...] = Field(
        ("CPUExecutionProvider",),
        min_length=1,
        description="onnxruntime execution providers of the calibrator, in order",
    )
    localizer: LocalizerConfig = Field(
        default_factory=lambda: _STEP.localizer, description="relocalization (ride.reloc.LocalizerConfig)"
    )
    matching: MatcherConfig = Field(
        default_factory=lambda: _STEP.matcher, description="the matcher's settings (ride.reloc.matching.MatcherConfig)"
    )
    flow: FlowConfig = Field(default_factory=lambda: _STEP.flow, description="optical flow (ride.flow.FlowConfig)")
    tracking: TrackingConfig = Field(
        default_factory=lambda: _STEP.tracking,
        description="the pose between relocalizations (ride.reloc.tracking.TrackingConfig)",
    )
    cut_resets_flow: bool = Field(_STEP.cut_resets_flow, description="a detected cut counts as missing flow")
    overlap: bool = Field(
        _STEP.overlap,
        description="run prior and flow beside relocalization when the prior does not need the refined pose",
    )

    @field_validator("prior")
    @classmethod
    def _known_prior(cls, value: str) -> str:
        scheme = value.strip().partition(":")[0].partition("#")[0]
        if scheme not in PRIOR_SCHEMES:
            raise ValueError(unknown_name("prior", scheme, PRIOR_SCHEMES, where=f" in spec {value!r}"))
        return value.strip()

    @field_validator("matcher")
    @classmethod
    def _known_matcher(cls, value: str) -> str:
        if value not in MATCHER_NAMES:
            raise ValueError(unknown_name("matcher", value, MATCHER_NAMES))
        return value

    @field_validator("providers", mode="before")
    @classmethod
    def _parse_providers(cls, value: Any) -> Any:
        return _split(value)

    def pipeline_config(self) -> PipelineConfig:
        """The frame step's own config (``ride.runtime.pipeline.PipelineConfig``)."""
        return PipelineConfig(
            localizer=self.localizer,
            flow=self.flow,
            tracking=self.tracking,
            matcher=self.matching,
            cut_resets_flow=self.cut_resets_flow,
            overlap=self.overlap,
        )

    def build_runtime(self, maps: Mapping[str, Any]):
        """The ``Runtime`` of these settings over ``maps`` ({map id: GaussianMap}); models load here."""
        from ride.runtime.pipeline import Runtime

        return Runtime(
            dict(maps),
            prior=self.prior,
            matcher=self.matcher,
            calibrator_dir=self.calibrator_dir,
            config=self.pipeline_config(),
            providers=self.providers,
            threads=self.threads,
            prior_qdq=self.prior_qdq,
            calibrator_aspect=self.calibrator_aspect,
        )


UNARY_RESERVE = 8  # gRPC handler threads beyond streams and waiting frames: health, sessions, stats


def usable_cpus() -> int:
    """CPU cores this process may run on (its affinity mask; ``os.cpu_count()`` where there is none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _read_secret(path: Path) -> bytes:
    """A secret file's content, stripped; ValueError naming the file when unreadable or short."""
    try:
        secret = path.read_bytes().strip()
    except OSError as e:
        raise ValueError(f"snapshot_secret_file {path}: {e.strerror or e}") from None
    if len(secret) < 32:
        raise ValueError(f"snapshot_secret_file {path} holds {len(secret)} bytes; at least 32")
    return secret


class ServerSettings(_Section):
    """One replica's deployment, read by the gRPC server (``service.grpc_server.serve``) and the
    HTTP app alike. ``api_keys`` empty = no authentication; otherwise every call presents one of
    them (``service.auth``). 16 MiB messages fit 1920×1080: a FLOAT32_M result needs about
    W·H·4 + W·H/8 + 8 KiB bytes (docs/service.md)."""

    # where
    host: str = Field("127.0.0.1", min_length=1, description="interface to listen on (0.0.0.0: all)")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port (0 = any free port)")
    http_port: int | None = Field(
        None, ge=0, le=65535, description="HTTP app and dashboard port (0 = any free port); none = no HTTP"
    )
    # what is served
    maps: dict[str, Path] = Field(
        default_factory=dict, description="maps by name: NAME=PATH.ply, comma-separated (or a table)"
    )
    demo: bool = Field(
        False,
        description="generate a small synthetic world at start-up: served as map 'demo', "
        "its route playable from the dashboard",
    )
    # limits
    max_sessions: int = Field(16, ge=1, description="live sessions (ACTIVE + DETACHED)")
    max_queued_frames: int = Field(4, ge=1, description="frames of one session waiting to start")
    idle_timeout_s: float = Field(300.0, gt=0, description="a session unused this long is evicted, s")
    max_message_mb: float = Field(16.0, gt=0, description="largest gRPC message and HTTP upload, MiB")
    foxglove_port: int | None = Field(
        None,
        ge=0,
        le=65535,
        description="Foxglove WebSocket port streaming every live session's depth, pose, anchors and "
        "camera (0 = any free port); none = no Foxglove server",
    )
    step_workers: int = Field(
        0,
        ge=0,
        description="frames computed at once across all sessions (the others wait their turn, "
        "first come first served); 0 = the usable CPU cores",
    )
    reloc_phases: bool = Field(
        True,
        description="give successive sessions successive relocalization phases, so that routes "
        "started together do not relocalize on the same frames; false: every route keeps the "
        "schedule of a route run alone (ride eval), for comparing results across servers",
    )
    max_streams: int = Field(
        0,
        ge=0,
        description="open StreamFrames calls at once (each holds a handler thread); one more is "
        "RESOURCE_EXHAUSTED at once; 0 = 2 x max_sessions",
    )
    max_workers: int = Field(
        0,
        ge=0,
        description="gRPC handler threads, started as needed; 0 = max_streams + "
        "max_sessions x (max_queued_frames + 1) waiting ProcessFrame calls + 8 for the other calls",
    )
    keepalive_time_s: float = Field(30.0, gt=0, description="the server pings an idle connection this often, s")
    # a fleet (service/store.py)
    state_store: str = Field(
        "memory",
        min_length=1,
        description="where session states live: memory (this replica only) or redis://HOST:PORT/DB "
        "(shared by every replica: any replica takes a session over when its replica goes away)",
    )
    replica_id: str = Field(
        "",
        max_length=128,
        description="this replica's name in the state store (in Kubernetes: the pod name); empty = HOSTNAME-PID",
    )
    lease_ttl_s: float = Field(
        3.0,
        gt=0,
        le=600,
        description="a replica's lease on a session lasts this long unless renewed (renewed every third of it "
        "while the replica lives); how long a session waits after its replica died, s",
    )
    drain_timeout_s: float = Field(
        10.0,
        ge=0,
        description="on SIGTERM: how long in-flight frames may take to be answered before the replica "
        "flushes its states, releases its leases and exits, s",
    )
    warmup: bool = Field(True, description="step one dummy frame before reporting SERVING")
    # access
    api_keys: tuple[str, ...] = Field(
        (), repr=False, description="accepted API keys, comma-separated; empty = no authentication"
    )
    api_keys_file: Path | None = Field(
        None,
        description="file of accepted API keys, one per line (blank lines and # comments skipped), "
        "added to api_keys: keys out of the command line and the environment (a mounted secret)",
    )
    snapshot_secret_file: Path | None = Field(
        None,
        description="file whose content (at least 32 bytes) signs the snapshots the service hands out "
        "(HMAC-SHA256, bound to the API key that made them) and is required to resume one; every replica "
        "of a fleet reads the same file; none = unsigned snapshots",
    )
    tls_cert_file: Path | None = Field(None, description="PEM certificate chain; with tls_key_file enables TLS")
    tls_key_file: Path | None = Field(None, description="PEM private key of tls_cert_file")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO", description="root log level")
    log_format: Literal["text", "json"] = Field(
        "text", description="log lines: text (for a terminal) | json (one JSON object a line, for a log pipeline)"
    )
    otlp_endpoint: str | None = Field(
        None,
        description="OTLP/HTTP traces endpoint (e.g. http://collector:4318/v1/traces); none = "
        "$OTEL_EXPORTER_OTLP_TRACES_ENDPOINT or $OTEL_EXPORTER_OTLP_ENDPOINT when set, else no export",
    )

    @field_validator("maps", mode="before")
    @classmethod
    def _parse_maps(cls, value: Any) -> Any:
        value = _split(value)
        if isinstance(value, (list, tuple)):
            out: dict[str, str] = {}
            for spec in value:
                name, sep, path = str(spec).partition("=")
                if not sep or not name.strip() or not path.strip():
                    raise ValueError(f"each map must be NAME=PATH.ply, got {spec!r}")
                if name.strip() in out:
                    raise ValueError(f"map {name.strip()!r} is given twice")
                out[name.strip()] = path.strip()
            return out
        return value

    @field_validator("maps")
    @classmethod
    def _maps_exist(cls, value: dict[str, Path]) -> dict[str, Path]:
        for name, path in value.items():
            if not path.is_file():
                raise ValueError(f"map {name!r}: {path} is not a file")
        return value

    @field_validator("state_store")
    @classmethod
    def _store_url(cls, value: str) -> str:
        scheme, sep, rest = value.partition("://")
        if value != "memory" and not (sep and scheme in ("redis", "rediss", "unix") and rest):
            raise ValueError(f"must be memory or redis://HOST:PORT/DB (rediss:// for TLS), got {value!r}")
        return value

    @field_validator("api_keys", mode="before")
    @classmethod
    def _parse_keys(cls, value: Any) -> Any:
        return _split(value)

    @field_validator("api_keys")
    @classmethod
    def _keys_nonempty(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if any(not k for k in value):
            raise ValueError("an API key is empty")
        return value

    @field_validator("log_format", mode="before")
    @classmethod
    def _lower(cls, value: Any) -> Any:
        return value.lower() if isinstance(value, str) else value

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper(cls, value: Any) -> Any:
        return value.upper() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _keys_from_file(self) -> ServerSettings:
        if self.api_keys_file is None:
            return self
        try:
            text = self.api_keys_file.read_text()
        except OSError as e:
            raise ValueError(f"api_keys_file {self.api_keys_file}: {e.strerror or e}") from None
        keys = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
        if not keys:
            raise ValueError(f"api_keys_file {self.api_keys_file} holds no key")
        object.__setattr__(self, "api_keys", tuple(dict.fromkeys((*self.api_keys, *keys))))
        return self

    @property
    def snapshot_secret(self) -> bytes | None:
        """The snapshot secret's bytes, None without a file (checked when the settings are made)."""
        return None if self.snapshot_secret_file is None else _read_secret(self.snapshot_secret_file)

    @field_validator("snapshot_secret_file")
    @classmethod
    def _secret_readable(cls, value: Path | None) -> Path | None:
        if value is not None:
            _read_secret(value)
        return value

    @model_validator(mode="after")
    def _tls_pair(self) -> ServerSettings:
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError("tls_cert_file and tls_key_file must be set together")
        for f in (self.tls_cert_file, self.tls_key_file):
            if f is not None and not f.is_file():
                raise ValueError(f"TLS file {f} is not a file")
        return self

    @model_validator(mode="after")
    def _pool_fits_streams(self) -> ServerSettings:
        if self.max_workers and self.max_workers <= self.stream_limit:
            raise ValueError(
                f"max_workers ({self.max_workers}) must exceed max_streams ({self.stream_limit}): "
                "open streams would leave no handler thread for health checks and the other calls"
            )
        return self

    @property
    def step_limit(self) -> int:
        """Steps computed at once: ``step_workers``, or the CPU cores this process may use."""
        return self.step_workers or usable_cpus()

    @property
    def stream_limit(self) -> int:
        """Open StreamFrames calls at once: ``max_streams``, or 2 × ``max_sessions``."""
        return self.max_streams or 2 * self.max_sessions

    @property
    def handler_threads(self) -> int:
        """gRPC handler threads: ``max_workers``, or every open stream, every ProcessFrame call
        the session queues can hold (each waits in its thread) and ``UNARY_RESERVE`` more."""
        return self.max_workers or self.stream_limit + self.max_sessions * (self.max_queued_frames + 1) + UNARY_RESERVE

    @property
    def tls(self) -> bool:
        return self.tls_cert_file is not None

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * MiB)

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)


class RideConfig(_Section):
    """The whole configuration. ``source(key)`` says which layer set a key (``LAYERS``)."""

    pipeline: PipelineSettings = Field(default_factory=PipelineSettings)
    server: ServerSettings = Field(default_factory=ServerSettings)
    _sources: dict[str, str] = PrivateAttr(default_factory=dict)

    def source(self, key: str) -> str:
        """Where the value of dotted ``key`` came from: ``default``, ``file PATH``, ``env NAME``,
        ``set`` or ``flag --OPTION``."""
        return self._sources.get(key, "default")


# ---- the key schema: the sections' fields, down through the stage dataclasses -----------------


def _unwrap_optional(tp: Any) -> Any:
    """``X | None`` → ``X``; anything else unchanged."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 else tp
    return tp


def _optional(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp)


@functools.cache
def _children(tp: Any) -> dict[str, Any] | None:
    """Key → type of a table (a section model or a stage dataclass); None for a value."""
    tp = _unwrap_optional(tp)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return {name: f.annotation for name, f in tp.model_fields.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        hints = typing.get_type_hints(tp)
        return {f.name: hints[f.name] for f in dataclasses.fields(tp) if f.init}
    return None


def leaf_keys() -> dict[str, Any]:
    """Every dotted key of ``RideConfig`` that holds a value → its type."""
    out: dict[str, Any] = {}

    def walk(tp: Any, prefix: str) -> None:
        for name, sub in _children(tp).items():
            key = f"{prefix}{name}"
            if _children(sub) is None:
                out[key] = sub
            else:
                walk(sub, key + ".")

    walk(RideConfig, "")
    return out


def _resolve(path: Sequence[str], where: str, *, ignore_case: bool = False) -> tuple[tuple[str, ...], Any]:
    """The canonical key path of ``path`` and its type; ConfigError with a did-you-mean for an
    unknown key or a value given where a table is (``where`` says where it was given)."""
    tp: Any = RideConfig
    out: list[str] = []
    for part in path:
        kids = _children(tp)
        if kids is None:
            raise ConfigError(f"{'.'.join(out)} is a value, not a table: cannot set {'.'.join(path)} ({where})")
        name = part
        if ignore_case and part not in kids:
            name = next((k for k in kids if k.lower() == part.lower()), part)
        if name not in kids:
            prefix = "".join(p + "." for p in out)
            raise ConfigError(
                f"unknown key {prefix + part!r} ({where})"
                f"{did_you_mean(prefix + part, [prefix + k for k in kids])} "
                f"(known{' in ' + prefix[:-1] if prefix else ''}: {', '.join(kids)})"
            )
        out.append(name)
        tp = kids[name]
    if _children(tp) is not None:
        raise ConfigError(
            f"{'.'.join(out)} is a table, not a value ({where}); set its keys ({', '.join(_children(tp))})"
        )
    return tuple(out), tp


def _from_text(text: str, tp: Any, key: str, where: str) -> Any:
    """A value given as text (environment, --set) for a key of type ``tp``."""
    s = text.strip()
    if _optional(tp) and s.lower() in ("", "none", "null"):
        return None
    if s.startswith(("[", "{")) and _unwrap_optional(tp) is not str:
        try:
            return json.loads(s)
        except ValueError:
            raise ConfigError(f"{key} ({where}): not valid JSON: {s[:60]!r}") from None
    return s


# ---- the layers ------------------------------------------------------------------------------


def _flatten(table: Mapping[str, Any], where: str, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    """(key path, value) of every value in a nested table, checking each key against the schema."""
    out = []
    for k, v in table.items():
        path = prefix + (str(k),)
        tp: Any = RideConfig
        for p in path[:-1]:
            tp = _children(tp)[p]
        kids = _children(tp)
        if path[-1] in kids and _children(kids[path[-1]]) is not None and isinstance(v, Mapping):
            out += _flatten(v, where, path)
        else:
            out.append((_resolve(path, where)[0], v))
    return out


def _file_layer(path: str | Path) -> list[tuple[tuple[str, ...], Any, str]]:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as e:
        raise ConfigError(f"configuration file {p}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"configuration file {p}: not valid TOML: {e}") from None
    label = f"file {p}"
    return [(k, v, label) for k, v in _flatten(data, f"in {p}")]


def short_env() -> dict[str, tuple[str, ...]]:
    """The short environment names: ``RIDE_<KEY>`` for every server key, and four pipeline keys."""
    out = {ENV_PREFIX + name.upper(): ("server", name) for name in ServerSettings.model_fields}
    out |= {
        ENV_PREFIX + "PRESET": ("pipeline", "preset"),
        ENV_PREFIX + "PRIOR": ("pipeline", "prior"),
        ENV_PREFIX + "MATCHER": ("pipeline", "matcher"),
        ENV_PREFIX + "THREADS": ("pipeline", "threads"),
        ENV_PREFIX + "SECOND_PASS": ("pipeline", "localizer", "second_pass"),
    }
    return out


def env_name(key: str) -> str:
    """The nested environment name of dotted ``key``: ``server.grpc_port`` → ``RIDE_SERVER__GRPC_PORT``."""
    return ENV_PREFIX + "__".join(p.upper() for p in key.split("."))


def env_names() -> list[str]:
    """Every ``RIDE_*`` variable the configuration reads: the nested names, the short ones and
    ``RIDE_CONFIG``."""
    return sorted({env_name(k) for k in leaf_keys()} | set(short_env()) | {CONFIG_ENV})


# Kubernetes gives every container service-link variables for each Service of its namespace (unless
# the pod says enableServiceLinks: false): a Service named ``ride`` (or ``ride-NAME``) makes
# RIDE_SERVICE_HOST, RIDE_SERVICE_PORT, RIDE_SERVICE_PORT_<PORT NAME>, RIDE_PORT=tcp://IP:PORT and
# RIDE_PORT_<N>_<TCP|UDP|SCTP>[_PROTO|_PORT|_ADDR]. They name no key and are skipped, by name and
# by the shape of their value, so that a mistyped setting (RIDE_GRCP_PORT=50051) is still an error.
_LINK_SERVICE = r"RIDE(?:_[A-Z0-9]+)*?"  # RIDE, or RIDE_<NAME> for a Service named ride-<name>
_LINK_URL = re.compile(r"(?:tcp|udp|sctp)://(?:\[[0-9A-Fa-f:.]+\]|[0-9.]+):[0-9]{1,5}")
_LINK_VARS = (
    (re.compile(rf"{_LINK_SERVICE}_SERVICE_HOST"), "ip"),
    (re.compile(rf"{_LINK_SERVICE}_SERVICE_PORT(?:_[A-Z0-9_]+)?"), "port"),
    (re.compile(rf"{_LINK_SERVICE}_PORT"), "url"),
    (re.compile(rf"{_LINK_SERVICE}_PORT_[0-9]{{1,5}}_(?:TCP|UDP|SCTP)"), "url"),
    (re.compile(rf"{_LINK_SERVICE}_PORT_[0-9]{{1,5}}_(?:TCP|UDP|SCTP)_PROTO"), "proto"),
    (re.compile(rf"{_LINK_SERVICE}_PORT_[0-9]{{1,5}}_(?:TCP|UDP|SCTP)_PORT"), "port"),
    (re.compile(rf"{_LINK_SERVICE}_PORT_[0-9]{{1,5}}_(?:TCP|UDP|SCTP)_ADDR"), "ip"),
)


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def is_service_link(name: str, value: str) -> bool:
    """Whether ``name=value`` is a Kubernetes service-link variable of a Service named ``ride`` or
    ``ride-*`` (the environment layer skips them); ``name`` upper-case, ``__`` never in one."""
    if "__" in name:
        return False
    value = value.strip()
    shapes = {
        "ip": _is_ip,
        "port": lambda v: v.isdigit() and 0 < int(v) < 65536,
        "url": lambda v: _LINK_URL.fullmatch(v) is not None,
        "proto": lambda v: v in ("tcp", "udp", "sctp"),
    }
    return any(rx.fullmatch(name) and shapes[shape](value) for rx, shape in _LINK_VARS)


def _env_layer(environ: Mapping[str, str]) -> list[tuple[tuple[str, ...], Any, str]]:
    short, out, bad, seen = short_env(), [], [], {}
    for var in sorted(environ):
        name = var.upper()
        if not name.startswith(ENV_PREFIX) or name == CONFIG_ENV:
            continue
        rest = name[len(ENV_PREFIX) :]
        if name in short:
            path = short[name]
        elif "__" in rest:
            try:
                path = _resolve(rest.lower().split("__"), f"environment {var}", ignore_case=True)[0]
            except ConfigError:
                bad.append(var)
                continue
        elif is_service_link(name, environ[var]):
            logging.getLogger(__name__).debug("skipping %s: a Kubernetes service-link variable, not a setting", var)
            continue
        else:
            bad.append(var)
            continue
        if path in seen:
            raise ConfigError(f"{seen[path]} and {var} both set {'.'.join(path)}; keep one")
        seen[path] = var
        tp = _resolve(path, var)[1]
        out.append((path, _from_text(environ[var], tp, ".".join(path), f"env {var}"), f"env {var}"))
    if bad:
        known = env_names()
        hints = [f"{v}{did_you_mean(v.upper(), known)}" for v in bad]
        raise ConfigError(
            f"unknown setting{'s' if len(bad) > 1 else ''} in the environment: {', '.join(hints)} "
            f"(every key is RIDE_<SECTION>__<KEY>, e.g. RIDE_SERVER__GRPC_PORT; ride config show "
            f"lists the keys)"
        )
    return out


def _set_layer(sets: Iterable[str]) -> list[tuple[tuple[str, ...], Any, str]]:
    out = []
    for item in sets:
        key, sep, text = str(item).partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set wants KEY=VALUE (e.g. server.grpc_port=0), got {item!r}")
        path, tp = _resolve(key.strip().split("."), f"--set {item}")
        out.append((path, _from_text(text, tp, ".".join(path), "--set"), "set"))
    return out


def _flag_layer(flags: Mapping[str, Any], names: Mapping[str, str]) -> list[tuple[tuple[str, ...], Any, str]]:
    out = []
    for key, value in flags.items():
        label = f"flag {names[key]}" if key in names else "flag"
        out.append((_resolve(key.split("."), label)[0], value, label))
    return out


def _problems(e: ValidationError, sources: Mapping[str, str]) -> str:
    """One line per pydantic error: the key, the layer(s) it came from, the message."""
    lines = []
    for err in e.errors():
        key = ".".join(str(x) for x in err["loc"])
        src = sources.get(key) or ", ".join(
            dict.fromkeys(s for k, s in sources.items() if k.startswith(key + ".") or not key)
        )
        msg = str(err["msg"]).removeprefix("Value error, ")
        if err["type"] not in ("value_error", "assertion_error") and "input" in err:
            msg += f" (got {err['input']!r})"
        lines.append(f"{key or 'config'}{f' ({src})' if src else ''}: {msg}")
    return "; ".join(lines)


def load_config(
    *,
    file: str | Path | None = None,
    sets: Iterable[str] = (),
    flags: Mapping[str, Any] | None = None,
    flag_names: Mapping[str, str] | None = None,
    environ: Mapping[str, str] | None = None,
) -> RideConfig:
    """The effective configuration: defaults ← ``file`` (else ``$RIDE_CONFIG``) ← the ``RIDE_*``
    variables of ``environ`` (default ``os.environ``) ← ``sets`` (``"section.key=value"``) ←
    ``flags`` ({dotted key: value}; ``flag_names`` {dotted key: "--option"} for the report). ConfigError naming
    every unknown key and every bad value with the layer it came from."""
    environ = os.environ if environ is None else environ
    file = file if file is not None else (environ.get(CONFIG_ENV) or None)
    layers = (
        (_file_layer(file) if file else [])
        + _env_layer(environ)
        + _set_layer(sets)
        + _flag_layer(flags or {}, flag_names or {})
    )
    merged = RideConfig().model_dump()
    sources: dict[str, str] = {}
    preset = next((v for path, v, _ in reversed(layers) if path == ("pipeline", "preset")), DEFAULT_PRESET)
    if preset not in PRESETS:
        raise ConfigError(f"bad configuration: pipeline.preset: {unknown_name('preset', str(preset), list(PRESETS))}")
    layers = [(path, value, f"preset {preset}") for path, value in PRESETS[preset].items()] + layers
    for path, value, label in layers:
        node = merged
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
        sources[".".join(path)] = label
    try:
        cfg = RideConfig.model_validate(merged)
    except ValidationError as e:
        raise ConfigError(f"bad configuration: {_problems(e, sources)}") from None
    cfg._sources.update(sources)
    return cfg


# ---- printing ----------------------------------------------------------------------------------

_BARE = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")


def _toml_key(k: str) -> str:
    return k if k and set(k) <= _BARE else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else "nan" if math.isnan(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        if not v:
            return "{}"
        return "{ " + ", ".join(f"{_toml_key(str(k))} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return json.dumps(str(v), ensure_ascii=False)


def format_config(cfg: RideConfig) -> str:
    """``cfg`` as TOML, each value followed by where it came from; a value that is None is a
    comment (TOML has no null), API keys are not printed."""
    lines = [
        "# the effective RIDE configuration; after each value, the layer it came from:",
        "# default < preset (pipeline.preset) < file (--config / RIDE_CONFIG) < env (RIDE_*) < set (--set) < flag",
    ]
    data = cfg.model_dump()

    def table(tp: Any, values: Mapping[str, Any], prefix: str) -> None:
        kids = _children(tp)
        rows = []
        for name, sub in kids.items():
            if _children(sub) is not None:
                continue
            key, v = prefix + name, values[name]
            if name == "api_keys" and v:
                rows.append((f"# {name} = <{len(v)} key{'s' if len(v) > 1 else ''}, not shown>", cfg.source(key)))
            elif v is None:
                rows.append((f"# {name} = none", cfg.source(key)))
            else:
                rows.append((f"{_toml_key(name)} = {_toml_value(v)}", cfg.source(key)))
        if prefix:
            lines.append("")
            lines.append(f"[{prefix[:-1]}]")
        width = max((len(r) for r, _ in rows), default=0)
        lines.extend(f"{r:<{width}}  # {s}" for r, s in rows)
        for name, sub in kids.items():
            if _children(sub) is not None:
                table(sub, values[name], prefix + name + ".")

    table(RideConfig, data, "")
    return "\n".join(lines).replace("\n\n\n", "\n\n").lstrip("\n") + "\n"


# ---- command-line flags ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class Flag:
    """A command-line option that sets one key (the flag layer)."""

    key: str  # dotted key
    type: Callable[[str], Any] | None = None  # argparse type
    action: str | None = None  # "bool" (--x / --no-x), "true" (--x), "append"
    metavar: str | None = None
    help: str = ""  # added to the key's own description
    convert: Callable[[Any], Any] | None = None  # the option's value → the key's value


FLAGS: dict[str, Flag] = {
    "--preset": Flag("pipeline.preset", metavar="NAME", help="what it sets: ride config show --preset NAME"),
    "--prior": Flag("pipeline.prior", metavar="SPEC"),
    "--matcher": Flag("pipeline.matcher", metavar="NAME"),
    "--threads": Flag("pipeline.threads", type=int),
    "--second-pass": Flag(
        "pipeline.localizer.second_pass",
        action="bool",
        help="render again at the refined pose and re-match (more anchors, about twice the front-end time)",
    ),
    "--xfeat-top-k": Flag(
        "pipeline.matching.xfeat_top_k",
        type=int,
        metavar="K",
        help="XFeat keypoints per image; none = the matcher's own (4096 MNN, 1024 LighterGlue)",
    ),
    "--resize-max-px": Flag(
        "pipeline.matching.resize_max_px",
        type=int,
        metavar="PX",
        convert=lambda v: v or None,
        help="matcher detection size, longer side; 0 = full resolution",
    ),
    "--map": Flag("server.maps", action="append", metavar="NAME=PATH.ply", help="repeat for more maps"),
    "--host": Flag("server.host"),
    "--grpc-port": Flag("server.grpc_port", type=int),
    "--http-port": Flag("server.http_port", type=int),
    "--max-sessions": Flag("server.max_sessions", type=int),
    "--max-queued": Flag("server.max_queued_frames", type=int),
    "--idle-timeout": Flag("server.idle_timeout_s", type=float, metavar="S"),
    "--max-message-mb": Flag("server.max_message_mb", type=float, metavar="MB"),
    "--step-workers": Flag("server.step_workers", type=int, metavar="N"),
    "--foxglove-port": Flag("server.foxglove_port", type=int, metavar="PORT"),
    "--max-streams": Flag("server.max_streams", type=int, metavar="N"),
    "--api-key": Flag("server.api_keys", action="append", metavar="KEY", help="repeat for more keys"),
    "--tls-cert": Flag("server.tls_cert_file", metavar="PEM"),
    "--tls-key": Flag("server.tls_key_file", metavar="PEM"),
    "--demo": Flag("server.demo", action="true"),
    "--state-store": Flag("server.state_store", metavar="memory|redis://HOST:PORT/DB"),
    "--replica-id": Flag("server.replica_id", metavar="NAME"),
}
PIPELINE_FLAGS = ("--preset", "--prior", "--matcher", "--threads", "--second-pass", "--xfeat-top-k", "--resize-max-px")
SERVER_FLAGS = (
    "--map",
    "--host",
    "--grpc-port",
    "--http-port",
    "--max-sessions",
    "--max-queued",
    "--idle-timeout",
    "--max-message-mb",
    "--step-workers",
    "--foxglove-port",
    "--max-streams",
    "--api-key",
    "--tls-cert",
    "--tls-key",
    "--demo",
    "--state-store",
    "--replica-id",
)
_DEST = "ride_config_flag"


def _describe(key: str) -> tuple[str, Any]:
    """A key's description (section keys) and default value."""
    node: Any = RideConfig()
    tp: Any = RideConfig
    desc = ""
    for p in key.split("."):
        desc = (tp.model_fields[p].description or "") if isinstance(tp, type) and issubclass(tp, BaseModel) else ""
        tp, node = _children(tp)[p], getattr(node, p)
    return desc, node


def add_config_arguments(parser: argparse.ArgumentParser, flags: Iterable[str] = ()) -> None:
    """``--config FILE``, ``--set KEY=VALUE`` and the ``FLAGS`` named in ``flags`` on ``parser``;
    ``config_from_args`` reads them back."""
    g = parser.add_argument_group(
        "configuration",
        "defaults < --config FILE < RIDE_* environment < --set < "
        "the options below; `ride config show` prints the effective one",
    )
    g.add_argument("--config", metavar="FILE", help=f"TOML configuration file (default: ${CONFIG_ENV})")
    g.add_argument(
        "--set",
        dest="ride_config_set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set one key, e.g. --set server.max_sessions=4 or --set pipeline.localizer.render_scale=1 (repeatable)",
    )
    for opt in flags:
        f = FLAGS[opt]
        desc, default = _describe(f.key)
        shown = (
            "none"
            if default is None or default in ((), [], {})
            else str(default).lower()
            if isinstance(default, bool)
            else ",".join(map(str, default))
            if isinstance(default, (tuple, list, dict))
            else default
        )
        text = "; ".join(x for x in (desc, f.help) if x) + f" [{f.key}, default: {shown}]"
        kw: dict[str, Any] = {"dest": f"{_DEST}:{opt}", "default": None, "help": text.replace("%", "%%")}
        if f.action == "bool":
            kw["action"] = argparse.BooleanOptionalAction
        elif f.action == "true":
            kw["action"] = "store_true"
        else:
            kw |= {
                "action": "append" if f.action == "append" else "store",
                "type": f.type,
                "metavar": f.metavar or f.key.rsplit(".", 1)[-1].upper(),
            }
        g.add_argument(opt, **kw)


def config_from_args(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> RideConfig:
    """The configuration of a parsed command line (``add_config_arguments``): its --config, the
    environment, its --set and the flags it was given."""
    flags, names = {}, {}
    for dest, value in vars(args).items():
        if dest.startswith(_DEST + ":") and value is not None:
            opt = dest.split(":", 1)[1]
            f = FLAGS[opt]
            flags[f.key], names[f.key] = (f.convert(value) if f.convert else value), opt
    return load_config(
        file=getattr(args, "config", None),
        sets=getattr(args, "ride_config_set", ()),
        flags=flags,
        flag_names=names,
        environ=environ,
    )
