"""ride/config.py: one configuration, layered defaults < file < env < --set < flag, with every
value's source reported by ``ride config show``; unknown keys rejected at any depth with a
did-you-mean hint; bad values name the key and the layer."""

import re
import tomllib
from dataclasses import fields

import pytest

from ride.cli import main
from ride.config import (
    PipelineSettings,
    RideConfig,
    ServerSettings,
    env_name,
    env_names,
    format_config,
    leaf_keys,
    load_config,
)
from ride.errors import ConfigError
from ride.runtime.pipeline import PipelineConfig


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    """No RIDE_* variable of the calling shell leaks into a test."""
    import os

    for k in list(os.environ):
        if k.upper().startswith("RIDE_"):
            monkeypatch.delenv(k)


def shown(text: str) -> dict[str, tuple[object, str]]:
    """``ride config show`` output → {dotted key: (value, source)}; values through tomllib."""
    data, out, table = tomllib.loads(text), {}, ""
    for line in text.splitlines():
        if m := re.fullmatch(r"\[(.+)\]", line):
            table = m.group(1) + "."
        elif m := re.fullmatch(r"#? ?([A-Za-z_]\w*) = .*?  # (.+)", line):
            node = data
            for p in (table + m.group(1)).split(".")[:-1]:
                node = node[p]
            out[table + m.group(1)] = (node.get(m.group(1)), m.group(2))
    return out


def show(capsys, *argv) -> dict[str, tuple[object, str]]:
    assert main(["config", "show", *argv]) == 0
    return shown(capsys.readouterr().out)


def test_each_layer_overrides_the_one_before_and_show_names_it(tmp_path, monkeypatch, capsys):
    f = tmp_path / "ride.toml"
    f.write_text(
        "[server]\nmax_sessions = 3\nmax_queued_frames = 2\nidle_timeout_s = 10.0\ngrpc_port = 1234\n"
        "[pipeline.localizer]\nrender_scale = 0.8\n"
    )
    monkeypatch.setenv("RIDE_SERVER__MAX_SESSIONS", "4")
    monkeypatch.setenv("RIDE_MAX_QUEUED_FRAMES", "3")  # a short name, same layer
    monkeypatch.setenv("RIDE_SERVER__IDLE_TIMEOUT_S", "20")
    s = show(
        capsys,
        "--config",
        str(f),
        "--set",
        "server.max_sessions=5",
        "--set",
        "server.max_queued_frames=7",
        "--max-sessions",
        "6",
    )
    assert s["server.max_sessions"] == (6, "flag --max-sessions")  # flag > set > env > file
    assert s["server.max_queued_frames"] == (7, "set")  # set > env > file
    assert s["server.idle_timeout_s"] == (20.0, "env RIDE_SERVER__IDLE_TIMEOUT_S")  # env > file
    assert s["server.grpc_port"] == (1234, f"file {f}")  # file > default
    assert s["pipeline.localizer.render_scale"] == (0.8, f"file {f}")
    assert s["server.host"] == ("127.0.0.1", "default")
    assert s["pipeline.localizer.second_pass"] == (False, "default")
    assert s["server.http_port"] == (None, "default")  # None: a comment line


def test_the_file_comes_from_ride_config_unless_given(tmp_path, monkeypatch, capsys):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text('[pipeline]\nprior = "map"\n')
    b.write_text('[pipeline]\nprior = "fastdepth#flip"\n')
    monkeypatch.setenv("RIDE_CONFIG", str(a))
    assert show(capsys)["pipeline.prior"] == ("map", f"file {a}")
    assert show(capsys, "--config", str(b))["pipeline.prior"] == ("fastdepth#flip", f"file {b}")


def test_defaults_are_the_serving_defaults_and_show_round_trips(tmp_path):
    cfg = load_config(environ={})
    assert cfg == RideConfig()
    assert cfg.pipeline.prior == "fastdepth"  # ride.prior.DEFAULT_PRIOR, the packaged network
    assert cfg.pipeline.pipeline_config() == PipelineConfig()  # the runtime's own serving defaults
    assert {f.name for f in fields(PipelineConfig)} - {"matcher"} <= set(PipelineSettings.model_fields)
    f = tmp_path / "shown.toml"
    f.write_text(
        format_config(load_config(sets=["server.grpc_port=0", "pipeline.matching.xfeat_top_k=40"], environ={}))
    )
    again = load_config(file=f, environ={})
    assert again.server.grpc_port == 0 and again.pipeline.matching.xfeat_top_k == 40
    assert (
        again.model_dump()
        == load_config(sets=["server.grpc_port=0", "pipeline.matching.xfeat_top_k=40"], environ={}).model_dump()
    )


def test_text_values_are_read_by_the_key_type(tmp_path):
    (tmp_path / "a.ply").write_bytes(b"")
    env = {
        "RIDE_MAPS": f"room={tmp_path / 'a.ply'},lab={tmp_path / 'a.ply'}",
        "RIDE_API_KEYS": "key-one-123,key-two-456",
        "RIDE_PIPELINE__LOCALIZER__SECOND_PASS": "true",
        "RIDE_HTTP_PORT": "none",
        "RIDE_PIPELINE__MATCHING__RESIZE_MAX_PX": "null",
        "RIDE_PIPELINE__PROVIDERS": '["CPUExecutionProvider"]',
    }
    cfg = load_config(environ=env, sets=["pipeline.localizer.pnp.refine=none"])
    assert set(cfg.server.maps) == {"room", "lab"} and cfg.server.api_keys == ("key-one-123", "key-two-456")
    assert cfg.pipeline.localizer.second_pass is True and cfg.server.http_port is None
    assert cfg.pipeline.matching.resize_max_px is None
    assert cfg.pipeline.localizer.pnp.refine == "none"  # a string key keeps the word
    assert cfg.source("server.maps") == "env RIDE_MAPS"
    assert load_config(environ={"RIDE_API_KEYS": ""}).server.api_keys == ()  # compose's ${RIDE_API_KEYS:-}
    assert cfg.source("pipeline.localizer.second_pass") == "env RIDE_PIPELINE__LOCALIZER__SECOND_PASS"


@pytest.mark.parametrize(
    "layer, expected",
    [
        (
            {"file": "[pipeline.localizer.pnp]\nmethd = 'epnp'\n"},
            r"unknown key 'pipeline.localizer.pnp.methd' \(in .*\); did you mean 'pipeline.localizer.pnp.method'\?",
        ),
        ({"file": "[serer]\nhost = 'x'\n"}, r"unknown key 'serer' .*; did you mean 'server'\?"),
        (
            {"sets": ["pipeline.localizr.second_pass=true"]},
            r"unknown key 'pipeline.localizr' .*did you mean "
            r"'pipeline.localizer'\?",
        ),
        ({"sets": ["pipeline.flow.presett=fast"]}, r"did you mean 'pipeline.flow.preset'\?"),
        (
            {"environ": {"RIDE_PIPELINE__MATCHING__XFEAT_TOPK": "40"}},
            r"RIDE_PIPELINE__MATCHING__XFEAT_TOPK; did you mean 'RIDE_PIPELINE__MATCHING__XFEAT_TOP_K'\?",
        ),
        ({"environ": {"RIDE_MAX_SESION": "3"}}, r"RIDE_MAX_SESION; did you mean 'RIDE_MAX_SESSIONS'\?"),
    ],
)
def test_unknown_keys_are_rejected_with_a_hint_at_any_depth(tmp_path, layer, expected):
    kw = {"environ": layer.get("environ", {}), "sets": layer.get("sets", ())}
    if "file" in layer:
        (tmp_path / "c.toml").write_text(layer["file"])
        kw["file"] = tmp_path / "c.toml"
    with pytest.raises(ConfigError, match=expected):
        load_config(**kw)


def test_unknown_key_through_the_command_line_is_one_line(tmp_path, capsys):
    assert main(["config", "show", "--set", "server.max_sesions=2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "did you mean 'server.max_sessions'?" in err


@pytest.mark.parametrize(
    "kw, expected",
    [
        (
            {"sets": ["server.max_sessions=0"]},
            r"server.max_sessions \(set\): Input should be greater than or equal to 1",
        ),
        (
            {"environ": {"RIDE_SECOND_PASS": "maybe"}},
            r"pipeline.localizer.second_pass \(env RIDE_SECOND_PASS\): Input should be a valid boolean",
        ),
        (
            {"environ": {"RIDE_PIPELINE__LOCALIZER__RENDER_SCALE": "5"}},
            r"pipeline.localizer \(env RIDE_PIPELINE__LOCALIZER__RENDER_SCALE\): reloc.render_scale must be in \[0.25, 1\]",
        ),
        (
            {"flags": {"pipeline.matcher": "xfeat_mn"}, "flag_names": {"pipeline.matcher": "--matcher"}},
            r"pipeline.matcher \(flag --matcher\): unknown matcher 'xfeat_mn'; did you mean 'xfeat_mnn'\?",
        ),
        ({"sets": ["pipeline.prior=onx:model.onnx"]}, r"pipeline.prior \(set\): unknown prior 'onx'"),
        (
            {"sets": ["server.tls_cert_file=x.pem"]},
            r"server \(set\): tls_cert_file and tls_key_file must be set together",
        ),
        ({"sets": ["pipeline.localizer=1"]}, r"pipeline.localizer is a table, not a value"),
    ],
)
def test_a_bad_value_names_the_key_and_its_layer(kw, expected):
    with pytest.raises(ConfigError, match=expected):
        load_config(**({"environ": {}} | kw))


def test_a_bad_value_in_a_file_names_the_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[server]\nmax_sessions = 'many'\n")
    with pytest.raises(
        ConfigError,
        match=rf"server.max_sessions \(file {re.escape(str(f))}\): Input should be a "
        r"valid integer",
    ):
        load_config(file=f, environ={})
    f.write_text("[server\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(file=f, environ={})
    with pytest.raises(ConfigError, match="configuration file .*missing.toml"):
        load_config(file=tmp_path / "missing.toml", environ={})


def test_one_key_two_environment_names_is_an_error():
    with pytest.raises(ConfigError, match="RIDE_GRPC_PORT and RIDE_SERVER__GRPC_PORT both set server.grpc_port"):
        load_config(environ={"RIDE_GRPC_PORT": "1", "RIDE_SERVER__GRPC_PORT": "2"})


def test_every_key_has_an_environment_name():
    names = set(env_names())
    assert {env_name(k) for k in leaf_keys()} <= names
    assert {
        "RIDE_CONFIG",
        "RIDE_MAPS",
        "RIDE_GRPC_PORT",
        "RIDE_HTTP_PORT",
        "RIDE_API_KEYS",
        "RIDE_PRIOR",
        "RIDE_SECOND_PASS",
        "RIDE_PIPELINE__LOCALIZER__PNP__METHOD",
    } <= names
    for key in leaf_keys():  # and every one of them reaches its key
        assert load_config(environ={}).source(key) == "default"


def test_api_keys_are_never_printed():
    cfg = load_config(environ={"RIDE_API_KEYS": "secret-key-123"})
    text = format_config(cfg)
    assert "secret-key-123" not in text and "# api_keys = <1 key, not shown>" in text


def test_api_keys_from_a_file_join_the_others_and_are_never_printed(tmp_path):
    """RIDE_API_KEYS_FILE (a mounted secret): one key a line, blank lines and # comments skipped,
    added to api_keys without duplicates; an unreadable or empty file stops start-up naming it."""
    f = tmp_path / "keys"
    f.write_text("# fleet\nfile-key-0001\n\n  file-key-0002  \nenv-key-00001\n")
    cfg = load_config(environ={"RIDE_API_KEYS_FILE": str(f), "RIDE_API_KEYS": "env-key-00001"})
    assert cfg.server.api_keys == ("env-key-00001", "file-key-0001", "file-key-0002") and cfg.server.auth_enabled
    text = format_config(cfg)
    assert "file-key" not in text and "# api_keys = <3 keys, not shown>" in text
    (tmp_path / "empty").write_text("# nothing yet\n\n")
    for path, why in ((tmp_path / "nope", "No such file"), (tmp_path / "empty", "holds no key")):
        with pytest.raises(ConfigError, match=rf"RIDE_API_KEYS_FILE.*{path.name}.*{why}"):
            load_config(environ={"RIDE_API_KEYS_FILE": str(path)})


def test_snapshot_secret_comes_from_a_file_of_at_least_32_bytes(tmp_path):
    f = tmp_path / "secret"
    f.write_text("x" * 40 + "\n")
    cfg = load_config(environ={"RIDE_SNAPSHOT_SECRET_FILE": str(f)})
    assert cfg.server.snapshot_secret == b"x" * 40 and "x" * 40 not in format_config(cfg)
    assert load_config(environ={}).server.snapshot_secret is None
    f.write_text("short")
    with pytest.raises(ConfigError, match="RIDE_SNAPSHOT_SECRET_FILE.*holds 5 bytes; at least 32"):
        load_config(environ={"RIDE_SNAPSHOT_SECRET_FILE": str(f)})


def test_log_format_is_text_or_json():
    assert load_config(environ={}).server.log_format == "text"
    assert load_config(environ={"RIDE_LOG_FORMAT": "JSON"}).server.log_format == "json"
    with pytest.raises(ConfigError, match="log_format"):
        load_config(environ={"RIDE_LOG_FORMAT": "xml"})


def test_server_settings_are_the_server_section():
    s = ServerSettings(max_sessions=2, max_message_mb=4.0, warmup=False)
    assert s.max_message_bytes == 4 * 2**20 and not s.tls and not s.auth_enabled
    with pytest.raises(ValueError, match="must be set together"):
        ServerSettings(tls_cert_file="cert.pem")


# what the kubelet injects for a Service named `ride` (ports grpc 50051, http 8080) and one named
# `ride-redis`, into every container of the namespace that does not set enableServiceLinks: false
K8S_SERVICE_LINKS = {
    "RIDE_SERVICE_HOST": "10.0.0.1",
    "RIDE_SERVICE_PORT": "50051",
    "RIDE_SERVICE_PORT_GRPC": "50051",
    "RIDE_SERVICE_PORT_HTTP": "8080",
    "RIDE_PORT": "tcp://10.0.0.1:50051",
    "RIDE_PORT_50051_TCP": "tcp://10.0.0.1:50051",
    "RIDE_PORT_50051_TCP_PROTO": "tcp",
    "RIDE_PORT_50051_TCP_PORT": "50051",
    "RIDE_PORT_50051_TCP_ADDR": "10.0.0.1",
    "RIDE_PORT_8080_TCP": "tcp://10.0.0.1:8080",
    "RIDE_PORT_8080_TCP_PROTO": "tcp",
    "RIDE_PORT_8080_TCP_PORT": "8080",
    "RIDE_PORT_8080_TCP_ADDR": "10.0.0.1",
    "RIDE_REDIS_SERVICE_HOST": "fd00::2",
    "RIDE_REDIS_SERVICE_PORT": "6379",
    "RIDE_REDIS_PORT": "tcp://[fd00::2]:6379",
    "RIDE_REDIS_PORT_6379_TCP_PROTO": "tcp",
}


def test_kubernetes_service_link_variables_are_skipped_and_typos_still_stop(caplog):
    """The service links of a Service named ``ride`` are not settings: they are skipped (logged at
    DEBUG) and start-up goes on with the real settings beside them; an unknown RIDE_* variable
    that is not one of them, or one with the name but not the value of a link, is still an error."""
    import logging

    with caplog.at_level(logging.DEBUG, logger="ride.config"):
        cfg = load_config(environ=K8S_SERVICE_LINKS | {"RIDE_GRPC_PORT": "50052", "RIDE_MAX_SESSIONS": "3"})
    assert cfg.server.grpc_port == 50052 and cfg.server.max_sessions == 3
    skipped = {r.args[0] for r in caplog.records if r.levelno == logging.DEBUG and "service-link" in r.getMessage()}
    assert skipped == set(K8S_SERVICE_LINKS)
    assert not [r for r in caplog.records if r.levelno > logging.DEBUG]
    for var, value in {
        "RIDE_GRCP_PORT": "50051",  # a typo of RIDE_GRPC_PORT
        "RIDE_PORT": "8080",  # a link's name, a setting's value: the kubelet writes tcp://IP:PORT
        "RIDE_SERVICE_HOST": "ride.default.svc",  # the kubelet writes the cluster IP
        "RIDE_SERVER__SERVICE_HOST": "10.0.0.1",  # a nested name is never a link
        "RIDE_SERVICE_PORT": "http",
    }.items():
        with pytest.raises(ConfigError, match=rf"unknown setting in the environment: {var}\b"):
            load_config(environ=K8S_SERVICE_LINKS | {var: value})


def test_the_state_store_is_memory_or_a_redis_url():
    assert (
        load_config(environ={"RIDE_STATE_STORE": "redis://redis:6379/0"}).server.state_store == "redis://redis:6379/0"
    )
    assert load_config(sets=["server.state_store=memory"], environ={}).server.state_store == "memory"
    with pytest.raises(ConfigError, match="memory or redis://HOST:PORT/DB"):
        load_config(environ={"RIDE_STATE_STORE": "redis:/nowhere"})
