"""Two planner processes on one Redis (each with its stages embedded): the planners keep no episode
state of their own, so one episode's requests alternated between them give what one planner
gives, and when one replica is killed mid-episode the other goes on from the state in Redis."""

import httpx
import numpy as np

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation
from services.common.settings import StackSettings
from services.launch import Stack
from tests.stack import free_ports

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"


def _episode(clients, eid_prefix):
    """One episode, its requests sent to ``clients`` in turn; (actions, sub-goal indices, status)."""
    eid = clients[0].post("/episodes", json={"instruction": INSTRUCTION, "episode_id": eid_prefix}).json()["episode_id"]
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


def test_planners_share_episodes_through_redis(tmp_path, monkeypatch):
    pa, pb, r = free_ports(3)
    for k, v in {"CBF_REDIS_PORT": r, "CBF_PLANNER_MODE": "embedded", "CBF_POLICY_PRESET": "tiny",
                 "CBF_CHECKPOINT": "fresh", "CBF_POINTS_PER_NODE": 32, "CBF_TORCH_THREADS": 1}.items():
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
        ca = httpx.Client(base_url=a.s.url("planner"), timeout=60)
        cb = httpx.Client(base_url=b.s.url("planner"), timeout=60)
        one, one_subs, one_status = _episode([ca], "one-planner")
        both, both_subs, both_status = _episode([ca, cb], "two-planners")
        assert one_subs == both_subs and one_status["episode_done"] == both_status["episode_done"]
        assert one_status["score"] == both_status["score"] and one_status["last_step"] == both_status["last_step"]
        for x, y in zip(one, both):
            np.testing.assert_allclose(x, y, atol=1e-5)
        # a replica killed mid-episode: the other goes on from the episode's state in Redis
        eid = ca.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
        scene = bin_scene()
        obs = lambda: wire.packb({"episode_id": eid, "step": step, "seed": step,  # noqa: E731
                                  "observation": observation(scene, default_cameras(48), 48)})
        step = 0
        assert ca.post("/act", content=obs(), headers=MP).status_code == 200
        a.procs["planner"].kill()                                # SIGKILL: no graceful shutdown
        a.procs["planner"].wait(timeout=30)
        scene.move("red cube", [0.0, -0.2, -0.005])
        step = 8
        d = wire.unpackb(cb.post("/act", content=obs(), headers=MP).content)
        assert d["sub_goal_index"] == 1                          # the first sub-goal held: the plan went on
        st = cb.get(f"/episodes/{eid}").json()
        assert st["last_step"] == 8 and st["state_backend"] == "redis"
    finally:
        b.stop()
        a.stop()
        log.close()
