"""A real stack for the service tests: redis-server and every service as uvicorn processes
on free loopback ports (services.launch.Stack, as `make up` runs it)."""

import contextlib
import os
import socket

import httpx
import numpy as np
import pytest

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation

from services.common.settings import StackSettings
from services.launch import Stack

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
BIN_INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"
PORT_VARS = ("CBF_PLANNER_PORT", "CBF_PERCEPTION_PORT", "CBF_RELATIONS_PORT", "CBF_GRAPH_PORT",
             "CBF_POLICY_PORT", "CBF_REDIS_PORT")


def free_ports(n):
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


@contextlib.contextmanager
def running_stack(log_dir, env: dict[str, str], planner_only: bool = False):
    """Every service on free loopback ports with ``env`` set (restored afterwards), as `make up` starts them;
    ``planner_only``: Redis and the planner alone (an embedded planner runs every stage itself)."""
    # only the variables set here are put back afterwards: a library imported meanwhile may set its
    # own (SAPIEN points SAPIEN_VULKAN_LIBRARY_PATH at its Vulkan loader on import), and they stay
    changes = {**dict(zip(PORT_VARS, map(str, free_ports(len(PORT_VARS))))),
               "CBF_STATE_DIR": str(log_dir / "episodes"), **env}
    saved = {k: os.environ.get(k) for k in changes}
    log = open(log_dir / "stack.log", "w")
    os.environ.update(changes)
    st = Stack(StackSettings(), log=log)
    try:
        if planner_only:
            st.start_redis()
            st.start_service("planner")
        else:
            st.start()
        yield st
    finally:
        st.stop()
        log.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with running_stack(tmp_path_factory.mktemp("stack"), {
            # a queue of 8 the busy test (tests/services/test_act_episode.py) can fill with 24 calls
            "CBF_INFERENCE_QUEUE": "8",
            "CBF_MAX_BODY_MB": "4", "CBF_CHECKPOINT": "fresh", "CBF_POLICY_PRESET": "tiny",
            "CBF_POINTS_PER_NODE": "32", "CBF_TORCH_THREADS": "1", "HF_HUB_OFFLINE": "1"}) as st:
        yield st


@pytest.fixture(scope="module")
def planner(stack):
    with httpx.Client(base_url=stack.s.url("planner"), timeout=60) as c:
        yield c


@contextlib.contextmanager
def two_planners(tmp_path, monkeypatch):
    """Redis and two planner processes (each with its stages embedded, a tiny fresh policy) on free
    loopback ports: the replicas of one deployment. Yields the two :class:`Stack` objects; the
    first owns Redis."""
    pa, pb, r = free_ports(3)
    for k, v in {"CBF_REDIS_PORT": r, "CBF_PLANNER_MODE": "embedded", "CBF_POLICY_PRESET": "tiny",
                 "CBF_CHECKPOINT": "fresh", "CBF_POINTS_PER_NODE": 32, "CBF_TORCH_THREADS": 1,
                 "CBF_STATE_DIR": tmp_path / "episodes"}.items():
        monkeypatch.setenv(k, str(v))
    for k in ("CBF_PERCEPTION_PORT", "CBF_RELATIONS_PORT", "CBF_GRAPH_PORT", "CBF_POLICY_PORT"):
        monkeypatch.setenv(k, str(free_ports(1)[0]))   # not running: each planner runs its stages itself
    log = open(tmp_path / "log", "w")
    monkeypatch.setenv("CBF_PLANNER_PORT", str(pa))
    a = Stack(StackSettings(), log=log)
    monkeypatch.setenv("CBF_PLANNER_PORT", str(pb))
    b = Stack(StackSettings(), with_redis=False, log=log)
    a.start_redis()
    try:
        monkeypatch.setenv("CBF_PLANNER_PORT", str(pa))   # each process reads its port from its environment
        a.start_service("planner")
        monkeypatch.setenv("CBF_PLANNER_PORT", str(pb))
        b.start_service("planner")
        yield a, b
    finally:
        b.stop()
        a.stop()
        log.close()


def alternated_episode(clients, eid_prefix):
    """One episode, its requests sent to ``clients`` in turn; (actions, sub-goal indices, status)."""
    eid = clients[0].post("/episodes", json={"instruction": BIN_INSTRUCTION, "episode_id": eid_prefix}).json()["episode_id"]
    scene, cams = bin_scene(), default_cameras(48)
    actions, subs = [], []
    for i, step in enumerate(range(0, 48, 8)):
        if step == 16:
            scene.move("red cube", [0.0, -0.2, -0.005])
        if step == 32:
            scene.move("blue cube", [-0.17, -0.12, 0.005])
        c = clients[i % len(clients)]
        r = c.post("/act", content=wire.packb({"episode_id": eid, "step": step, "seed": step,
                                               "observation": observation(scene, cams, 48)}), headers=MP)
        assert r.status_code == 200, r.text
        d = wire.unpackb(r.content)
        actions.append(np.asarray(d["actions"]))
        subs.append(d["sub_goal_index"])
    status = clients[-1].get(f"/episodes/{eid}").json()
    return actions, subs, status
