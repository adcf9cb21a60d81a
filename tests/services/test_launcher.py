"""`python -m services.launch` (what `make up` runs): starts everything, prints the URLs, and
stops every process cleanly on Ctrl-C."""

import os
import signal
import socket
import subprocess
import sys
import time

import httpx

from tests.stack import PORT_VARS, free_ports


def test_launcher_up_and_ctrl_c(tmp_path):
    ports = dict(zip(PORT_VARS, map(str, free_ports(len(PORT_VARS)))))
    env = {**os.environ, **ports, "CBF_POLICY_PRESET": "tiny", "CBF_POINTS_PER_NODE": "32"}
    log = open(tmp_path / "launch.log", "w+")
    p = subprocess.Popen([sys.executable, "-m", "services.launch"], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and "Press Ctrl-C" not in (tmp_path / "launch.log").read_text():
            assert p.poll() is None, (tmp_path / "launch.log").read_text()[-2000:]
            time.sleep(0.5)
        out = (tmp_path / "launch.log").read_text()
        assert f"planner     http://127.0.0.1:{ports['CBF_PLANNER_PORT']}" in out
        assert "UNTRAINED" in out
        assert " policy | " in out  # logs carry a service prefix
        planner = f"http://127.0.0.1:{ports['CBF_PLANNER_PORT']}"
        assert httpx.get(planner + "/readyz").json()["status"] == "ready"
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=60) == 0
    finally:
        if p.poll() is None:
            p.kill()
    time.sleep(0.5)
    for port in ports.values():  # every process is gone: nothing listens any more
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", int(port))) != 0, f"something still listens on {port}"
