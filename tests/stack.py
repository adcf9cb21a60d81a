"""A real stack for the service tests: redis-server and every service as uvicorn processes
on free loopback ports (services.launch.Stack, as `make up` runs it)."""

import contextlib
import os
import socket

import httpx
import pytest

from services.common.settings import StackSettings
from services.launch import Stack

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
def running_stack(log_dir, env: dict[str, str]):
    """Every service on free loopback ports with ``env`` set (restored afterwards), as `make up` starts them."""
    # only the variables set here are put back afterwards: a library imported meanwhile may set its
    # own (SAPIEN points SAPIEN_VULKAN_LIBRARY_PATH at its Vulkan loader on import), and they stay
    changes = {**dict(zip(PORT_VARS, map(str, free_ports(len(PORT_VARS))))), **env}
    saved = {k: os.environ.get(k) for k in changes}
    log = open(log_dir / "stack.log", "w")
    os.environ.update(changes)
    st = Stack(StackSettings(), log=log)
    try:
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
            "CBF_MAX_BODY_MB": "4", "CBF_CHECKPOINT": "fresh", "CBF_POLICY_PRESET": "tiny",
            "CBF_POINTS_PER_NODE": "32", "CBF_TORCH_THREADS": "1", "HF_HUB_OFFLINE": "1"}) as st:
        yield st


@pytest.fixture(scope="module")
def planner(stack):
    with httpx.Client(base_url=stack.s.url("planner"), timeout=60) as c:
        yield c
