"""docker-compose.yml, parsed (no Docker engine runs here), and checked with Debian's
docker-compose where it is installed: every service has a healthcheck, the planner waits for
healthy dependencies, and each command is the one the local launcher runs."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from services.common.settings import SERVICES, StackSettings
from services.launch import ORDER

ROOT = Path(__file__).resolve().parents[2]


def load(name):
    return yaml.safe_load((ROOT / name).read_text())


def test_compose_structure_matches_the_launcher():
    c = load("docker-compose.yml")
    svc = c["services"]
    assert set(svc) == {"redis", "balancer", *SERVICES}
    defaults = StackSettings()
    replicated = {"planner": "CBF_PLANNER_REPLICAS", "policy": "CBF_POLICY_REPLICAS"}
    for name in SERVICES:
        s = svc[name]
        assert s["command"] == ["python", "-m", f"services.{name}"]  # launcher: [python, -m, services.<name>]
        assert "/readyz" in " ".join(s["healthcheck"]["test"])
        port = defaults.port(name)
        assert s["environment"]["PORT"] == str(port)
        if name in replicated:   # replicas share no host port: the balancer publishes theirs
            assert "ports" not in s and re.fullmatch(r"\$\{%s:-\d+\}" % replicated[name], str(s["deploy"]["replicas"]))
            assert f"127.0.0.1:{port}:{port}" in svc["balancer"]["ports"]
        else:
            assert s["ports"] == [f"127.0.0.1:{port}:{port}"]
        assert s["environment"]["CBF_HOST"] == "0.0.0.0"
        # auth on in compose, with no default token: compose refuses to start without one
        assert re.fullmatch(r"\$\{CBF_AUTH_TOKEN:\?[^}]+\}", s["environment"]["CBF_AUTH_TOKEN"])
        assert any(v.endswith(":/checkpoints") for v in s["volumes"])
        assert s["environment"]["CBF_MODEL_DIRS"].split(":") == ["/checkpoints", "/app/checkpoints"]
        assert s["image"] == svc["planner"]["image"]  # one image
    deps = svc["planner"]["depends_on"]
    assert set(deps) == {"redis", "perception", "relations", "graph", "policy", "balancer"}
    assert svc["planner"]["environment"]["CBF_POLICY_URL"] == f"http://balancer:{defaults.port('policy')}"
    assert all(d["condition"] == "service_healthy" for k, d in deps.items() if k != "balancer")
    assert svc["graph"]["depends_on"]["redis"]["condition"] == "service_healthy"
    assert "healthcheck" in svc["redis"] and "checkpoints" in c["volumes"]
    assert set(ORDER) == set(SERVICES)


def test_the_balancer_is_the_official_nginx_with_the_shipped_config():
    bal = load("docker-compose.yml")["services"]["balancer"]
    image, version = bal["image"].split(":")
    assert image == "nginx"
    major, minor, *_ = (int(x) for x in re.findall(r"\d+", version))
    assert (major, minor) >= (1, 27)   # the upstream `resolve` flag of deploy/nginx.conf: 1.27.3 or newer
    assert "./deploy/nginx.conf:/etc/nginx/nginx.conf:ro" in bal["volumes"]
    conf = (ROOT / "deploy" / "nginx.conf").read_text()
    for name, port in (("planner", StackSettings().port("planner")), ("policy", StackSettings().port("policy"))):
        assert re.search(rf"server {name}:{port} resolve;", conf) and f"listen {port};" in conf
    limit = float(re.search(r"client_max_body_size (\d+)m;", conf).group(1))
    assert limit > StackSettings().max_body_mb   # the services refuse an oversized body themselves, with its field


def test_gpu_override_and_dockerfile():
    g = load("docker-compose.gpu.yml")["services"]
    for name in ("graph", "policy"):
        dev = g[name]["deploy"]["resources"]["reservations"]["devices"][0]
        assert dev["driver"] == "nvidia" and "gpu" in dev["capabilities"]
        assert g[name]["environment"]["CBF_DEVICE"] == "cuda"
        # PyPI's CUDA build of torch, in an image of its own (the base image has the CPU build)
        assert g[name]["build"]["args"]["TORCH_INDEX"] == "" and g[name]["image"].endswith("-cuda")
    docker = (ROOT / "Dockerfile").read_text()
    assert re.search(r"RUN .*scripts/setup\.sh /opt/venv", docker)
    # the serving extras only: no simulator, no test tools; PyTorch's CPU build by default
    extras = re.search(r"^ARG EXTRAS=(\S+)$", docker, flags=re.M).group(1).split(",")
    assert "sim" not in extras and "all" not in extras and "dev" not in extras and {"model", "serve"} <= set(extras)
    assert re.search(r"^ARG TORCH_INDEX=https://download\.pytorch\.org/whl/cpu$", docker, flags=re.M)
    assert 'CMD ["python", "-m", "services.planner"]' in docker
    # the services run as an unprivileged user, set after the install and before the command
    users = re.findall(r"^USER (\S+)$", docker, flags=re.M)
    assert users and users[-1] not in ("root", "0") and docker.rindex("USER ") > docker.rindex("scripts/setup.sh")


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="Debian's docker-compose is not installed")
def test_docker_compose_config_accepts_the_files():
    for files in (["docker-compose.yml"], ["docker-compose.yml", "docker-compose.gpu.yml"]):
        args = [a for f in files for a in ("-f", str(ROOT / f))]
        r = subprocess.run(["docker-compose", *args, "config", "-q"], capture_output=True, text=True, timeout=60,
                           env={"CBF_AUTH_TOKEN": "t", "PATH": "/usr/bin:/bin"})
        assert r.returncode == 0, r.stderr
        r = subprocess.run(["docker-compose", *args, "config", "-q"], capture_output=True, text=True, timeout=60,
                           env={"PATH": "/usr/bin:/bin"})
        assert r.returncode != 0 and "CBF_AUTH_TOKEN" in r.stderr, r.stderr
