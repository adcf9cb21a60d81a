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
    assert set(svc) == {"redis", *SERVICES}
    defaults = StackSettings()
    for name in SERVICES:
        s = svc[name]
        assert s["command"] == ["python", "-m", f"services.{name}"]  # launcher: [python, -m, services.<name>]
        assert "/readyz" in " ".join(s["healthcheck"]["test"])
        port = defaults.port(name)
        assert s["ports"] == [f"127.0.0.1:{port}:{port}"] and s["environment"]["PORT"] == str(port)
        assert s["environment"]["CBF_HOST"] == "0.0.0.0"
        # auth on in compose, with no default token: compose refuses to start without one
        assert re.fullmatch(r"\$\{CBF_AUTH_TOKEN:\?[^}]+\}", s["environment"]["CBF_AUTH_TOKEN"])
        assert any(v.endswith(":/checkpoints") for v in s["volumes"])
        assert s["image"] == svc["planner"]["image"]  # one image
    deps = svc["planner"]["depends_on"]
    assert set(deps) == {"redis", "perception", "relations", "graph", "policy"}
    assert all(d["condition"] == "service_healthy" for d in deps.values())
    assert svc["graph"]["depends_on"]["redis"]["condition"] == "service_healthy"
    assert "healthcheck" in svc["redis"] and "checkpoints" in c["volumes"]
    assert set(ORDER) == set(SERVICES)


def test_gpu_override_and_dockerfile():
    g = load("docker-compose.gpu.yml")["services"]
    for name in ("graph", "policy"):
        dev = g[name]["deploy"]["resources"]["reservations"]["devices"][0]
        assert dev["driver"] == "nvidia" and "gpu" in dev["capabilities"]
        assert g[name]["environment"]["CBF_DEVICE"] == "cuda"
    docker = (ROOT / "Dockerfile").read_text()
    assert re.search(r"RUN .*scripts/setup\.sh /opt/venv", docker)
    assert 'CMD ["python", "-m", "services.planner"]' in docker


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
