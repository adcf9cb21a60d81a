"""Scale-out behind a real balancer: compose's nginx configuration (deploy/nginx.conf), with its
upstreams pointed at two planner processes on one Redis, runs as a real nginx process. One
episode's requests through it alternate between the planners and give what one planner gives."""

import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.stack import alternated_episode, free_ports, two_planners

ROOT = Path(__file__).resolve().parents[2]
NGINX = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if os.access(p, os.X_OK)), None)
pytestmark = [pytest.mark.fault,
              pytest.mark.skipif(NGINX is None, reason="nginx is not installed (make test installs Debian's)")]


def local_config(folder: Path, planners: list[int], port: int, policy_port: int, name: str = "nginx.conf",
                 rate: tuple[str, int] | None = None) -> Path:
    """deploy/nginx.conf with loopback upstreams: Docker's resolver and the `resolve` flag (nginx
    1.27.3 or newer, compose's image) dropped, every other directive kept as compose runs it;
    ``rate``: another (rate, burst) for the per-client limit."""
    text = (ROOT / "deploy" / "nginx.conf").read_text()
    if rate is not None:
        text, n = re.subn(r"rate=\d+r/s", f"rate={rate[0]}", text)
        text, m = re.subn(r"burst=\d+", f"burst={rate[1]}", text)
        assert n == 1 and m == 2, "deploy/nginx.conf no longer limits the rate as this test expects"
    text = re.sub(r"^\s*resolver .*$", "", text, flags=re.M)
    text = re.sub(r"^\s*zone .*$", "", text, flags=re.M)
    servers = "\n".join(f"        server 127.0.0.1:{p};" for p in planners)
    text, n = re.subn(r"^\s*server planner:8000 resolve;$", servers, text, flags=re.M)
    assert n == 1, "deploy/nginx.conf no longer names the planner upstream as this test expects"
    text, n = re.subn(r"^\s*server policy:8004 resolve;$", f"        server 127.0.0.1:{policy_port};", text, flags=re.M)
    assert n == 1
    text = text.replace("listen 8000;", f"listen 127.0.0.1:{port};").replace("listen 8004;",
                                                                             f"listen 127.0.0.1:{policy_port + 1};")
    text = text.replace("/tmp/", f"{folder}/")
    conf = folder / name
    conf.write_text(text)
    return conf


def served(client: httpx.Client) -> int:
    """How many POST /act this planner answered with 200, from its own metrics."""
    m = re.search(r'cbf_planner_requests_total\{(?=[^}]*route="/act")(?=[^}]*method="POST")(?=[^}]*status="200")'
                      r'[^}]*\} (\S+)', client.get("/metrics").text)
    return int(float(m.group(1))) if m else 0


def start_nginx(folder: Path, conf: Path, port: int) -> tuple[subprocess.Popen, httpx.Client]:
    check = subprocess.run([NGINX, "-t", "-q", "-p", str(folder), "-c", str(conf)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    proc = subprocess.Popen([NGINX, "-p", str(folder), "-c", str(conf), "-g", "daemon off;"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lb = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
    for _ in range(300):
        try:
            lb.get("/healthz")
            break
        except httpx.TransportError:
            time.sleep(0.1)
    return proc, lb


def test_two_planners_behind_nginx_answer_as_one(tmp_path, monkeypatch):
    # nginx's workers (user nobody when the master is root) write a large body's temporary file
    # here: a folder they can reach, not under pytest's private tmp_path
    folder = Path(tempfile.mkdtemp(prefix="cbf-nginx-"))
    folder.chmod(0o777)
    with two_planners(tmp_path, monkeypatch) as (a, b):
        port, policy_port = free_ports(2)
        conf = local_config(folder, [a.s.port("planner"), b.s.port("planner")], port, policy_port)
        proc, lb = start_nginx(folder, conf, port)
        strict = None
        try:
            ca = httpx.Client(base_url=a.s.url("planner"), timeout=60)
            cb = httpx.Client(base_url=b.s.url("planner"), timeout=60)
            one, one_subs, one_status = alternated_episode([ca], "one-planner")
            before = served(ca), served(cb)
            through, subs, status = alternated_episode([lb], "through-the-balancer")
            after = served(ca), served(cb)
            # round robin: both replicas answered this episode's six requests
            got = after[0] - before[0], after[1] - before[1]
            assert sum(got) == 6 and min(got) >= 2, got
            assert subs == one_subs and status["score"] == one_status["score"]
            assert status["last_step"] == one_status["last_step"] and status["episode_done"] == one_status["episode_done"]
            for x, y in zip(one, through):
                np.testing.assert_allclose(x, y, atol=1e-5)
            # a body over the services' own limit (32 MB) but under nginx's passes the balancer: the
            # planner refuses it with its own error body
            big = lb.post("/act", content=b"\0" * int(32.5 * 1024 * 1024), headers={"Content-Type": "application/msgpack"})
            assert big.status_code == 413 and "error" in big.json(), big.text
            # the per-client rate limit, with a rate no test outruns (one a minute) and a burst of 5:
            # the first 6 pass, the rest get 429
            proc.terminate()
            proc.wait(timeout=30)
            port2, policy2 = free_ports(2)
            conf2 = local_config(folder, [a.s.port("planner")], port2, policy2, "strict.conf", ("1r/m", 5))
            strict, lb2 = start_nginx(folder, conf2, port2)
            codes = [lb2.get("/healthz").status_code for _ in range(12)]
            assert codes.count(429) >= 5 and set(codes) <= {200, 429}, codes
        finally:
            for p in (proc, strict):
                if p is not None and p.poll() is None:
                    p.terminate()
                    p.wait(timeout=30)
            shutil.rmtree(folder, ignore_errors=True)
