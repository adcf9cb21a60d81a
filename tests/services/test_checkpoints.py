"""The graph service's features and the policy must come from one checkpoint: a planner whose
graph and policy services run different weights answers 503 naming both ids, and nothing is
predicted from the mixed pair."""

import os

import httpx

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation
from services.common.settings import StackSettings
from services.launch import Stack
from tests.stack import PORT_VARS, free_ports

MP = {"Content-Type": "application/msgpack"}   # answers in JSON


def test_graph_and_policy_on_different_checkpoints_is_a_503(tmp_path, monkeypatch):
    for k, v in zip(PORT_VARS, map(str, free_ports(len(PORT_VARS)))):
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("CBF_TORCH_THREADS", "1")
    monkeypatch.setenv("CBF_POLICY_PRESET", "tiny")
    st = Stack(StackSettings(), log=open(tmp_path / "log", "w"))
    try:
        st.start_redis()
        st.start_service("perception", "relations", "policy")
        os.environ["CBF_POLICY_PRESET"] = "cpu"          # the graph service on other weights
        st.start_service("graph")
        os.environ["CBF_POLICY_PRESET"] = "tiny"
        st.start_service("planner")
        url = st.s.url("planner")
        obs = observation(bin_scene(), default_cameras(64), 64)
        eid = httpx.post(url + "/episodes", content=wire.packb({"instruction": "put the blue cube into the bin",
                                                                "observation": obs}), headers=MP).json()["episode_id"]
        r = httpx.post(url + "/act", content=wire.packb({"episode_id": eid, "step": 0, "observation": obs}),
                       headers=MP, timeout=60)
        assert r.status_code == 503, r.text
        err = r.json()["error"]
        assert "fresh-cpu-seed0" in err and "fresh-tiny-seed0" in err
        status = httpx.get(url + f"/episodes/{eid}").json()
        assert status["last_step"] == -1      # the episode state is untouched: the same call succeeds once fixed
    finally:
        st.stop()
