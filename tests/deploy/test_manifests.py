"""deploy/ and docker/compose.yaml without a cluster or a Docker engine: every Kubernetes manifest
parses and is listed by the kustomization; the replicas' probes ask the gRPC health service on the
serving port (readiness and start-up ``ride.v1.Ride``, liveness ``""``); the grace period outlasts
preStop + drain; the PDB and the Services select the Deployment's pods; the pods take no service
links; the replicas' environment loads as a configuration (with the service links the kubelet
would inject for the manifests' Services beside it); compose runs two replicas on one Redis and
one secret behind nginx; nginx accepts the rendered balancer template (``nginx -t``)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ride.config import env_names, load_config
from tests.fleet import NGINX_TEMPLATE, Balancer, find_program

yaml = pytest.importorskip("yaml")

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "kubernetes"
COMPOSE = REPO / "docker" / "compose.yaml"
POD_NAME = "ride-5d8c7b9f4-x2x7q"


def _docs() -> list[tuple[Path, dict]]:
    out = []
    for path in sorted(K8S.glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            assert isinstance(doc, dict), f"{path.name}: an empty or non-mapping document"
            out.append((path, doc))
    return out


def _kind(kind: str, name: str | None = None) -> list[dict]:
    docs = [d for p, d in _docs() if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)]
    assert docs, f"no {kind} {name or ''} in deploy/kubernetes"
    return docs


def _one(kind: str, name: str) -> dict:
    (doc,) = _kind(kind, name)
    return doc


def _ride() -> tuple[dict, dict, dict]:
    dep = _one("Deployment", "ride")
    pod = dep["spec"]["template"]
    (container,) = [c for c in pod["spec"]["containers"] if c["name"] == "ride"]
    return dep, pod, container


def _env(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container.get("env", [])}


def _port(container: dict, name: str) -> int:
    (p,) = [p["containerPort"] for p in container["ports"] if p["name"] == name]
    return p


def service_links(svc: dict, cluster_ip: str) -> dict[str, str]:
    """The variables the kubelet injects for Service ``svc`` (pkg/kubelet/envvars): none for a
    headless one."""
    if svc["spec"].get("clusterIP") == "None":
        return {}
    name = svc["metadata"]["name"].upper().replace("-", "_")
    ports = svc["spec"]["ports"]
    first = ports[0]
    out = {f"{name}_SERVICE_HOST": cluster_ip, f"{name}_SERVICE_PORT": str(first["port"])}
    out[f"{name}_PORT"] = f"{first.get('protocol', 'TCP').lower()}://{cluster_ip}:{first['port']}"
    for p in ports:
        proto = p.get("protocol", "TCP")
        if p.get("name"):
            out[f"{name}_SERVICE_PORT_{p['name'].upper().replace('-', '_')}"] = str(p["port"])
        pre = f"{name}_PORT_{p['port']}_{proto}"
        out |= {
            pre: f"{proto.lower()}://{cluster_ip}:{p['port']}",
            f"{pre}_PROTO": proto.lower(),
            f"{pre}_PORT": str(p["port"]),
            f"{pre}_ADDR": cluster_ip,
        }
    return out


def test_every_manifest_parses_and_the_kustomization_lists_them():
    kinds = {(d["kind"], d["metadata"]["name"]) for p, d in _docs() if p.name != "kustomization.yaml"}
    assert {("Deployment", "ride"), ("Deployment", "redis"), ("Service", "ride"), ("Service", "redis")} <= kinds
    assert ("PodDisruptionBudget", "ride") in kinds and ("Namespace", "ride") in kinds
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    listed = set(kust["resources"])
    on_disk = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    examples = {n for n in on_disk if n.endswith(".example.yaml")}
    assert listed == on_disk - examples, (listed, on_disk)
    assert all((K8S / r).is_file() for r in listed)
    for path, doc in _docs():
        if path.name == "kustomization.yaml":
            continue
        assert doc.get("apiVersion") and doc.get("kind") and doc.get("metadata", {}).get("name"), path.name


def test_replicas_probe_the_grpc_health_service_on_the_serving_port():
    dep, pod, c = _ride()
    assert dep["spec"]["replicas"] == 2
    grpc_port = _port(c, "grpc")
    assert _env(c)["RIDE_GRPC_PORT"]["value"] == str(grpc_port) == "50051"
    assert _env(c)["RIDE_HTTP_PORT"]["value"] == str(_port(c, "http"))
    services = {"startupProbe": "ride.v1.Ride", "readinessProbe": "ride.v1.Ride", "livenessProbe": ""}
    for probe, service in services.items():
        p = c[probe]
        assert set(p) & {"grpc", "httpGet", "tcpSocket", "exec"} == {"grpc"}, (probe, p)
        assert p["grpc"]["port"] == grpc_port and p["grpc"].get("service", "") == service, (probe, p)
    # the start-up probe gives the model load minutes; liveness never kills a replica faster
    start = c["startupProbe"]
    assert start["periodSeconds"] * start["failureThreshold"] >= 60
    live = c["livenessProbe"]
    assert live["periodSeconds"] * live["failureThreshold"] >= 30
    assert c["readinessProbe"]["periodSeconds"] <= 5


def test_the_grace_period_outlasts_prestop_and_the_drain():
    _, pod, c = _ride()
    env = _env(c)
    drain = float(env["RIDE_DRAIN_TIMEOUT_S"]["value"]) if "RIDE_DRAIN_TIMEOUT_S" in env else None
    if drain is None:
        drain = float(load_config(environ={}).server.model_dump().get("drain_timeout_s", 10.0))
    cmd = c["lifecycle"]["preStop"]["exec"]["command"]
    assert cmd[0] == "sleep", cmd
    pre_stop = float(cmd[1])
    assert pre_stop >= 3  # time for the endpoint removal to reach kube-proxy and the balancers
    grace = pod["spec"]["terminationGracePeriodSeconds"]
    # the replica's own stop: the drain, then flushing the states and releasing the leases (and
    # the gRPC server's 5 s grace): a margin of 10 s beside the drain budget
    assert grace > pre_stop + drain + 10, (grace, pre_stop, drain)
    strategy = _one("Deployment", "ride")["spec"]["strategy"]
    assert strategy["rollingUpdate"]["maxUnavailable"] == 0


def test_pdb_and_services_select_the_replicas():
    dep, pod, c = _ride()
    labels = pod["metadata"]["labels"]
    selector = dep["spec"]["selector"]["matchLabels"]
    assert selector.items() <= labels.items()
    pdb = _one("PodDisruptionBudget", "ride")
    assert pdb["spec"]["selector"]["matchLabels"] == selector
    assert pdb["spec"]["minAvailable"] == 1 < dep["spec"]["replicas"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    for name in ("ride", "ride-headless"):
        svc = _one("Service", name)
        assert svc["spec"]["selector"].items() <= labels.items(), name
        for p in svc["spec"]["ports"]:
            assert p["targetPort"] in ports and ports[p["targetPort"]] == p["port"], (name, p)
    assert {p["name"]: p["port"] for p in _one("Service", "ride")["spec"]["ports"]} == {"grpc": 50051, "http": 8080}
    assert _one("Service", "ride-headless")["spec"]["clusterIP"] == "None"
    # the Redis Service selects the Redis pods, on the port RIDE_STATE_STORE names
    redis = _one("Deployment", "redis")
    rsvc = _one("Service", "redis")
    assert rsvc["spec"]["selector"].items() <= redis["spec"]["template"]["metadata"]["labels"].items()
    store = _env(c)["RIDE_STATE_STORE"]["value"]
    m = re.fullmatch(r"redis://([a-z0-9-]+):(\d+)/(\d+)", store)
    assert m and m.group(1) == "redis" and int(m.group(2)) == rsvc["spec"]["ports"][0]["port"], store
    assert redis["spec"]["template"]["spec"]["containers"][0]["image"].startswith("redis:7")


def test_pods_take_no_service_links_and_mount_secrets_and_maps():
    for dep in _kind("Deployment"):
        assert dep["spec"]["template"]["spec"]["enableServiceLinks"] is False, dep["metadata"]["name"]
    _, pod, c = _ride()
    env = _env(c)
    assert env["RIDE_REPLICA_ID"]["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name"
    volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
    mounts = {m["mountPath"]: m for m in c["volumeMounts"]}
    secret = volumes[mounts["/etc/ride/secrets"]["name"]]["secret"]
    example = _one("Secret", secret["secretName"])
    for var in ("RIDE_SNAPSHOT_SECRET_FILE", "RIDE_API_KEYS_FILE"):
        path = Path(env[var]["value"])
        assert str(path.parent) == "/etc/ride/secrets" and path.name in example["stringData"], var
    maps = volumes[mounts["/maps"]["name"]]
    assert mounts["/maps"]["readOnly"] is True
    claim = maps["persistentVolumeClaim"]["claimName"]
    assert _one("PersistentVolumeClaim", claim)["spec"]["accessModes"] == ["ReadOnlyMany"]
    assert all(p.split("=", 1)[1].startswith("/maps/") for p in env["RIDE_MAPS"]["value"].split(","))
    # what a replica needs (docs/RESULTS.md): 2 cores, ~1 GB at 8 sessions: at least 2 GiB
    req, lim = c["resources"]["requests"], c["resources"]["limits"]
    assert str(req["cpu"]) == "2" and req["memory"] == "2Gi" and lim["memory"] in ("3Gi", "4Gi")
    assert c["image"].split(":")[0] == "ride-serve" == yaml.safe_load(COMPOSE.read_text())["x-ride"]["image"]
    assert c["args"][:2] == ["ride", "serve"]


def _container_environ(c: dict, tmp_path: Path, mounts: dict[str, Path]) -> dict[str, str]:
    """The container's environment as the kubelet makes it, its mounted paths moved under
    ``tmp_path`` (maps as empty files, secrets of 40 bytes)."""
    out = {}
    for name, e in _env(c).items():
        if "valueFrom" in e:
            assert e["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name", e
            out[name] = POD_NAME
        else:
            out[name] = str(e["value"])
    for name, value in out.items():
        for mount, local in mounts.items():
            value = re.sub(rf"(?<![\w/]){re.escape(mount)}/", f"{local}/", value)
        out[name] = value
    for local in mounts.values():
        local.mkdir(parents=True, exist_ok=True)
    for value in out.values():
        for part in re.split(r"[,=]", value):
            if any(part.startswith(f"{local}/") for local in mounts.values()):
                Path(part).write_text("k" * 40 + "\n")
    return out


def test_the_replicas_environment_starts_up_beside_the_kubelets_service_links(tmp_path, caplog):
    """The exact environment of a replica (with the variables that ``enableServiceLinks: true``
    would add for every Service here) loads as a configuration, through the serve command line."""
    import logging

    from ride.config import config_from_args
    from service.main import _serve_parser

    _, pod, c = _ride()
    env = _container_environ(c, tmp_path, {"/maps": tmp_path / "maps", "/etc/ride/secrets": tmp_path / "secrets"})
    known = set(env_names())
    assert set(env) <= known, sorted(set(env) - known)
    links: dict[str, str] = {}
    for i, svc in enumerate(_kind("Service")):
        links |= service_links(svc, f"10.96.0.{10 + i}")
    assert {"RIDE_SERVICE_HOST", "RIDE_PORT", "RIDE_PORT_50051_TCP_ADDR", "RIDE_SERVICE_PORT_GRPC"} <= set(links)
    assert not set(links) & known
    with caplog.at_level(logging.DEBUG, logger="ride.config"):
        cfg = config_from_args(_serve_parser().parse_args(c["args"][2:]), environ=env | links)
    s = cfg.server
    assert s.grpc_port == 50051 and s.http_port == 8080 and s.host == "0.0.0.0"
    assert s.state_store == "redis://redis:6379/0" and s.replica_id == POD_NAME
    assert s.snapshot_secret == b"k" * 40 and s.api_keys and set(s.maps) == {"room"}
    ride_links = {k for k in links if k.startswith("RIDE_")}
    assert ride_links and all(any(k in r.getMessage() for r in caplog.records) for k in ride_links)


# ---- compose and nginx -------------------------------------------------------------------------


def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_runs_two_replicas_on_one_redis_and_one_secret_behind_nginx(tmp_path):
    doc = _compose()
    svcs = doc["services"]
    assert {"serve", "ride-a", "ride-b", "redis", "nginx"} <= set(svcs)
    assert "profiles" not in svcs["serve"]  # `docker compose up` is still the one replica
    fleet = ("ride-a", "ride-b", "redis", "nginx")
    assert all(svcs[n]["profiles"] == ["fleet"] for n in fleet)
    known = set(env_names())
    ids = set()
    for name in ("ride-a", "ride-b"):
        svc = svcs[name]
        env = svc["environment"]
        assert set(env) <= known, (name, sorted(set(env) - known))
        assert env["RIDE_STATE_STORE"] == "redis://redis:6379/0"
        assert svc["depends_on"]["redis"]["condition"] == "service_healthy"
        assert svc["secrets"] == ["ride_snapshot_secret"]
        assert env["RIDE_SNAPSHOT_SECRET_FILE"] == "/run/secrets/ride_snapshot_secret"
        assert svc["build"]["dockerfile"] == "docker/Dockerfile.serve" and svc["image"] == "ride-serve"
        assert int(str(svc["stop_grace_period"]).rstrip("s")) > float(env["RIDE_DRAIN_TIMEOUT_S"]) + 10
        ids.add(env["RIDE_REPLICA_ID"])
        # the replica's environment loads (its files moved under tmp_path)
        local = {k: v for k, v in env.items() if k != "RIDE_API_KEYS" or v}
        local["RIDE_MAPS"] = f"room={tmp_path / 'room.ply'}"
        local["RIDE_SNAPSHOT_SECRET_FILE"] = str(tmp_path / "secret")
        (tmp_path / "room.ply").write_bytes(b"")
        (tmp_path / "secret").write_text("s" * 40)
        cfg = load_config(environ=local).server
        assert cfg.replica_id == name and cfg.state_store.startswith("redis://")
    assert ids == {"ride-a", "ride-b"}
    secret_file = (COMPOSE.parent / doc["secrets"]["ride_snapshot_secret"]["file"]).resolve()
    assert secret_file.is_relative_to(REPO / "out")  # git- and docker-ignored
    # nginx: the template mounted where the image renders it, every placeholder given
    ng = svcs["nginx"]
    (mount,) = [v for v in ng["volumes"] if v["target"].startswith("/etc/nginx/templates/")]
    assert (COMPOSE.parent / mount["source"]).resolve() == NGINX_TEMPLATE and mount["target"].endswith(".template")
    placeholders = set(re.findall(r"\$\{([A-Z][A-Z0-9_]*)\}", NGINX_TEMPLATE.read_text()))
    assert placeholders == set(ng["environment"]), placeholders
    ups = re.findall(r"server ([\w-]+):(\d+)", ng["environment"]["UPSTREAMS"])
    assert sorted(ups) == [("ride-a", "50051"), ("ride-b", "50051")]
    http_ups = re.findall(r"server ([\w-]+):(\d+)", ng["environment"]["HTTP_UPSTREAMS"])
    assert sorted(http_ups) == [("ride-a", "8080"), ("ride-b", "8080")]
    published = {str(p).split(":")[-1] for p in ng["ports"]}
    assert {ng["environment"]["LISTEN_PORT"], ng["environment"]["HTTP_LISTEN_PORT"]} == published
    # the fleet's published ports do not collide with the single replica's
    assert not {str(p).split(":")[0] for p in ng["ports"]} & {str(p).split(":")[0] for p in svcs["serve"]["ports"]}


def test_the_balancer_template_passes_nginx_t(tmp_path):
    find_program("nginx", "nginx")
    check = Balancer(["127.0.0.1:50061", "127.0.0.1:50062"], tmp_path / "harness").check()
    assert check.returncode == 0 and "test is successful" in check.stderr, check.stderr
    # compose's values, the replica names pointed at this host
    ng = _compose()["services"]["nginx"]["environment"]
    lb = Balancer([], tmp_path / "compose")
    values = {k: v.replace("ride-a:", "127.0.0.1:").replace("ride-b:", "127.0.0.2:") for k, v in ng.items()}
    lb.values = lambda: values  # type: ignore[method-assign]
    check = lb.check()
    assert check.returncode == 0 and "test is successful" in check.stderr, check.stderr
    conf = (lb.dir / "ride.conf").read_text()
    assert "grpc_pass grpc://ride_replicas;" in conf and "client_max_body_size 17m;" in conf
    assert re.search(r"location = /ride\.v1\.Ride/StreamFrames \{[^}]*grpc_read_timeout 1h;", conf)
