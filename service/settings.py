"""Deployment settings of ``ride serve`` (gRPC and HTTP), from ``RIDE_*`` environment variables
and the command line: pydantic-settings with ``extra="forbid"``.

pydantic-settings ignores environment variables it does not know even with ``extra="forbid"``
(forbid only covers keyword arguments and dotenv files), so ``Settings()`` also checks that
every ``RIDE_*`` variable names a field and fails with a did-you-mean otherwise: a typo such as
``RIDE_MAX_SESSION=4`` must not silently run with the default.

    RIDE_MAPS="room=out/demo/seq/map.ply,lab=lab.ply" RIDE_HTTP_PORT=8080 ride serve ...
    settings = Settings()                         # env only
    settings = Settings(grpc_port=0, maps={...})  # env + explicit values (CLI wins over env)

Lists (``RIDE_MAPS``, ``RIDE_API_KEYS``) are comma-separated or a JSON list / object.

API keys: ``api_keys`` empty = no authentication. Otherwise every call must present one of the
keys; ``service.auth.ApiKeys.match`` turns a key into the owner identity passed as ``owner=`` to
``SessionManager`` (a digest, so session metadata never holds the key itself). Both transports
use it, so a session created over gRPC with a key is the same key's session over HTTP.
"""

from __future__ import annotations

import difflib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from ride.errors import ConfigError

ENV_PREFIX = "RIDE_"
MiB = 2**20


def _split_list(value: Any) -> Any:
    """``"a,b"`` or ``'["a", "b"]'`` → list; anything else unchanged (pydantic checks it)."""
    if isinstance(value, str):
        s = value.strip()
        if s.startswith("["):
            try:
                return json.loads(s)
            except ValueError:
                raise ValueError(f"not a JSON list: {s[:40]!r}") from None
        return [x.strip() for x in s.split(",") if x.strip()]
    return value


class Settings(BaseSettings):
    """One replica's deployment settings. Every field is ``RIDE_<NAME>`` in the environment."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", case_sensitive=False,
                                      validate_default=True, frozen=True)

    # what is served
    maps: Annotated[dict[str, Path], NoDecode] = Field(
        default_factory=dict, description="maps by name: NAME=PATH.ply, comma-separated (or a JSON object)")
    prior: str = Field("map", description="prior backend: map | onnx:PATH (simulated needs ground truth)")
    matcher: str | None = Field(None, description="matcher name; None = the runtime's default")
    threads: int = Field(2, ge=1, description="onnxruntime intra-op threads")
    second_pass: bool = Field(False, description="relocalize twice: render again at the refined pose and re-match "
                                                 "(more anchors and better depth, about twice the front-end time)")
    demo: bool = Field(False, description="generate a small synthetic world at start-up: its map is served as "
                                          "'demo' and the dashboard can play its route (/v1/demo/frames/{i})")
    # where
    host: str = Field("127.0.0.1", description="interface to listen on (0.0.0.0: all)")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port (0 = any free port)")
    http_port: int | None = Field(None, ge=0, le=65535, description="HTTP port; None = no HTTP app")
    # limits
    max_sessions: int = Field(16, ge=1, description="live sessions (ACTIVE + DETACHED)")
    max_queued_frames: int = Field(4, ge=1, description="frames of one session waiting to start")
    idle_timeout_s: float = Field(300.0, gt=0, description="a session unused this long is evicted")
    max_message_mb: float = Field(16.0, gt=0, description="largest gRPC message and HTTP upload, MiB")
    # access
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, repr=False, description="accepted API keys, comma-separated; empty = no auth")
    tls_cert_file: Path | None = Field(None, description="PEM certificate chain; with tls_key_file enables TLS")
    tls_key_file: Path | None = Field(None, description="PEM private key of tls_cert_file")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO", description="root log level")

    def __init__(self, **values: Any):
        check_env(os.environ)
        super().__init__(**values)

    @field_validator("maps", mode="before")
    @classmethod
    def _parse_maps(cls, value: Any) -> Any:
        if isinstance(value, str) and value.strip().startswith("{"):
            try:
                return json.loads(value)
            except ValueError:
                raise ValueError(f"not a JSON object: {value[:40]!r}") from None
        value = _split_list(value)
        if isinstance(value, list):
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

    @field_validator("api_keys", mode="before")
    @classmethod
    def _parse_keys(cls, value: Any) -> Any:
        return _split_list(value)

    @field_validator("api_keys")
    @classmethod
    def _keys_nonempty(cls, value: list[str]) -> list[str]:
        if any(not k for k in value):
            raise ValueError("an API key is empty")
        return value

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper(cls, value: Any) -> Any:
        return value.upper() if isinstance(value, str) else value

    @field_validator("prior")
    @classmethod
    def _servable_prior(cls, value: str) -> str:
        if value.startswith("simulated"):
            raise ValueError("simulated needs each frame's ground-truth depth, which served frames do not carry; "
                             "use map or onnx:PATH")
        return value

    @model_validator(mode="after")
    def _tls_pair(self) -> Settings:
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError("tls_cert_file and tls_key_file must be set together")
        for f in (self.tls_cert_file, self.tls_key_file):
            if f is not None and not f.is_file():
                raise ValueError(f"TLS file {f} is not a file")
        return self

    # ---- derived values -------------------------------------------------------------------------

    @property
    def tls(self) -> bool:
        return self.tls_cert_file is not None

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * MiB)

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)


def check_env(environ: Mapping[str, str]) -> None:
    """ConfigError naming every ``RIDE_*`` variable that is not a ``Settings`` field, with a did-you-mean."""
    known = {ENV_PREFIX + name.upper() for name in Settings.model_fields}
    bad = sorted(k for k in environ if k.upper().startswith(ENV_PREFIX) and k.upper() not in known)
    if bad:
        hints = []
        for k in bad:
            close = difflib.get_close_matches(k.upper(), sorted(known), n=1, cutoff=0.6)
            hints.append(f"{k}" + (f" (did you mean {close[0]}?)" if close else ""))
        raise ConfigError(f"unknown setting{'s' if len(bad) > 1 else ''} in the environment: {', '.join(hints)}; "
                          f"known: {', '.join(sorted(known))}")


def load_settings(**overrides: Any) -> Settings:
    """``Settings`` from the environment plus explicit values (the command line; None values are
    left to the environment); every problem as one ConfigError naming the setting(s)."""
    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as e:
        problems = "; ".join(f"{ENV_PREFIX}{'.'.join(map(str, err['loc'])).upper() or '?'}: {err['msg']}"
                             for err in e.errors())
        raise ConfigError(f"bad settings: {problems}") from None
