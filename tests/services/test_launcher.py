"""`python -m services.launch` (what `make up` runs): starts everything, prints the URLs, stops
every process cleanly on Ctrl-C, restarts a process that died while the others keep serving,
refuses taken ports, and leaves nothing behind when it is killed hard.

Deadlines below only guard against hangs; nothing asserts on how long anything took."""

import os
import re
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest

from tests.stack import PORT_VARS, free_ports

HANG_GUARD_S = 240


def _env(ports):
    return {**os.environ, **ports, "CBF_POLICY_PRESET": "tiny", "CBF_POINTS_PER_NODE": "32",
            "CBF_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}


def _launch(tmp_path, ports):
    log = open(tmp_path / "launch.log", "w+")
    return subprocess.Popen([sys.executable, "-m", "services.launch"], env=_env(ports), stdout=log,
                            stderr=subprocess.STDOUT)


def _out(tmp_path):
    return (tmp_path / "launch.log").read_text()


def _wait_up(p, tmp_path):
    deadline = time.time() + HANG_GUARD_S
    while "Press Ctrl-C" not in _out(tmp_path):
        assert p.poll() is None, _out(tmp_path)[-3000:]
        assert time.time() < deadline, "launcher never came up:\n" + _out(tmp_path)[-3000:]
        time.sleep(0.5)


def _until(cond, what, tmp_path, every=None):
    """Poll ``cond`` (a hang guard, not a time bound); ``every`` runs on each round too."""
    deadline = time.time() + HANG_GUARD_S
    while True:
        if every is not None:
            every()
        if cond():
            return
        assert time.time() < deadline, f"never: {what}\n" + _out(tmp_path)[-3000:]
        time.sleep(0.2)


def _listens(port):
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", int(port))) == 0


def _pids(out):
    """Latest pid of each child, from the launcher's 'started, pid N' / 'restarted ..., pid N' lines."""
    return {name: int(pid) for name, pid in
            re.findall(r"^\s*(\S+) \| (?:started|restarted \(restart \d+\)), pid (\d+)$", out, re.M)}


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie is dead, only not reaped yet
    except OSError:
        return False


def _ours(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read()
    except OSError:
        return False
    return b"redis-server" in cmd or b"services." in cmd


def _redis_pong(port):
    try:
        with socket.create_connection(("127.0.0.1", int(port)), timeout=1) as s:
            s.sendall(b"PING\r\n")
            return s.recv(64).startswith(b"+PONG")
    except OSError:
        return False


def test_launcher_up_and_ctrl_c(tmp_path):
    ports = dict(zip(PORT_VARS, map(str, free_ports(len(PORT_VARS)))))
    p = _launch(tmp_path, ports)
    try:
        _wait_up(p, tmp_path)
        out = _out(tmp_path)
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
        assert not _listens(port), f"something still listens on {port}"


def test_launcher_refuses_a_taken_port(tmp_path):
    ports = dict(zip(PORT_VARS, map(str, free_ports(len(PORT_VARS)))))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", int(ports["CBF_RELATIONS_PORT"])))
        taken.listen()
        p = _launch(tmp_path, ports)
        try:
            assert p.wait(timeout=120) != 0
        finally:
            if p.poll() is None:
                p.kill()
        out = _out(tmp_path)
        assert f"port {ports['CBF_RELATIONS_PORT']} (relations, CBF_RELATIONS_PORT)" in out
        assert "started, pid" not in out and "Press Ctrl-C" not in out  # nothing was started
        for var, port in ports.items():
            if var != "CBF_RELATIONS_PORT":
                assert not _listens(port), f"{var} {port} listens"


@pytest.mark.fault
def test_launcher_restarts_the_dead_and_dies_with_all_when_killed(tmp_path):
    ports = dict(zip(PORT_VARS, map(str, free_ports(len(PORT_VARS)))))
    planner = f"http://127.0.0.1:{ports['CBF_PLANNER_PORT']}"
    redis_port = ports["CBF_REDIS_PORT"]

    def planner_alive():  # called on every polling round: the planner never stops answering
        r = httpx.get(planner + "/healthz", timeout=10)
        assert r.status_code == 200 and r.json()["status"] == "alive"

    def planner_ready():
        r = httpx.get(planner + "/readyz", timeout=10)
        return r.status_code == 200 and r.json()["status"] == "ready"

    p = _launch(tmp_path, ports)
    try:
        _wait_up(p, tmp_path)
        pids = _pids(_out(tmp_path))
        assert set(pids) == {"redis", "perception", "relations", "graph", "policy", "planner"}
        assert _redis_pong(redis_port)

        # Redis dies: it comes back, and the planner answers all along
        os.kill(pids["redis"], signal.SIGKILL)
        _until(lambda: not _alive(pids["redis"]), "old redis-server gone", tmp_path, planner_alive)
        _until(lambda: "redis | restarted (restart 1)" in _out(tmp_path) and _redis_pong(redis_port),
               "redis back", tmp_path, planner_alive)
        assert "redis | exited with code -9 (SIGKILL); restarting in" in _out(tmp_path)

        # a service dies: it comes back and the planner is ready again
        os.kill(pids["graph"], signal.SIGKILL)   # one the planner's readiness depends on
        _until(lambda: "graph | restarted (restart 1)" in _out(tmp_path) and planner_ready(),
               "graph back, planner ready", tmp_path, planner_alive)
        assert "graph | exited with code -9 (SIGKILL)" in _out(tmp_path)
        assert p.poll() is None  # the launcher kept running through both

        # the launcher is killed hard: every child goes with it
        pids = _pids(_out(tmp_path))
        assert all(_alive(pid) for pid in pids.values())
        p.kill()
        p.wait(timeout=60)
        _until(lambda: not any(_listens(port) for port in ports.values())
               and not any(_alive(pid) for pid in pids.values()), "children gone after SIGKILL", tmp_path)
    finally:
        if p.poll() is None:
            p.kill()
        for pid in _pids(_out(tmp_path)).values():  # never leave strays behind, even on failure
            if _alive(pid) and _ours(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass


def test_restart_backoff_doubles_caps_and_resets(monkeypatch, tmp_path):
    """The schedule alone, with fake processes and a fake clock (no process is started)."""
    from services import launch

    class Dead:
        pid = 1

        def poll(self):
            return 1

    clock = [1000.0]
    monkeypatch.setattr(launch.time, "monotonic", lambda: clock[0])
    st = launch.Stack(log=open(tmp_path / "log", "w+"))
    spawned = []

    def fake_spawn(name, cmd, what="started"):
        spawned.append((name, clock[0]))
        st.procs[name], st._started[name] = Dead(), clock[0]

    monkeypatch.setattr(st, "_spawn", fake_spawn)
    st.procs["graph"], st.cmds["graph"], st._started["graph"] = Dead(), ["x"], clock[0]
    delays = []
    for _ in range(7):  # dies at once, every time
        st.supervise()
        delays.append(st._due["graph"] - clock[0])
        clock[0] = st._due["graph"]
        st.supervise()
    assert delays == [0.5, 1, 2, 4, 8, 10, 10]
    assert st.restarts["graph"] == 7 and len(spawned) == 7
    clock[0] += launch.RESTART_RESET_S  # stayed up a while before dying: back to the first delay
    st.supervise()
    assert st._due["graph"] - clock[0] == 0.5
    st.stop()
    assert not st._due and not st.procs  # a pending restart is dropped on stop
    assert "graph | exited with code 1; restarting in 10 s" in (tmp_path / "log").read_text()
