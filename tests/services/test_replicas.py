"""Two planner processes on one Redis (each with its stages embedded): the planners keep no episode
state of their own, so one episode's requests alternated between them give what one planner
gives, and when one replica is killed mid-episode the other goes on from the state in Redis."""

import httpx
import pytest
import numpy as np

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation
from tests.stack import BIN_INSTRUCTION as INSTRUCTION, MP, alternated_episode, two_planners

pytestmark = pytest.mark.fault


def test_planners_share_episodes_through_redis(tmp_path, monkeypatch):
    with two_planners(tmp_path, monkeypatch) as (a, b):
        ca = httpx.Client(base_url=a.s.url("planner"), timeout=60)
        cb = httpx.Client(base_url=b.s.url("planner"), timeout=60)
        one, one_subs, one_status = alternated_episode([ca], "one-planner")
        both, both_subs, both_status = alternated_episode([ca, cb], "two-planners")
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
