"""A dependency that hangs (the policy service stopped with SIGSTOP, so it takes connections and
answers nothing): the planner's calls time out, are retried a bounded number of times, and /act
answers 503 naming the service, with the episode's state untouched; once the service answers
again the same step goes through once, and no sub-goal is advanced twice."""

import os
import signal

import httpx
import pytest

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation
from tests.stack import running_stack

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"

pytestmark = pytest.mark.fault


def test_a_hanging_policy_service(tmp_path):
    with running_stack(tmp_path, {"CBF_CHECKPOINT": "fresh", "CBF_POLICY_PRESET": "tiny", "CBF_POINTS_PER_NODE": "32",
                                  "CBF_TORCH_THREADS": "1", "HF_HUB_OFFLINE": "1", "CBF_REQUEST_TIMEOUT_S": "1",
                                  "CBF_RETRIES": "1"}) as st:
        planner = httpx.Client(base_url=st.s.url("planner"), timeout=120)
        eid = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
        scene = bin_scene()

        def act(step):
            return planner.post("/act", content=wire.packb({"episode_id": eid, "step": step, "seed": step,
                                                            "observation": observation(scene, default_cameras(48), 48)}),
                                headers=MP)

        assert act(0).status_code == 200
        scene.move("red cube", [0.0, -0.2, -0.005])       # the first sub-goal now holds
        before = planner.get(f"/episodes/{eid}").json()
        pid = st.procs["policy"].pid
        os.kill(pid, signal.SIGSTOP)
        try:
            r = act(8)
        finally:
            os.kill(pid, signal.SIGCONT)
        assert r.status_code == 503 and "policy" in r.json()["error"], r.text
        assert planner.get(f"/episodes/{eid}").json() == before        # nothing half-applied
        r = act(8)
        assert r.status_code == 200, r.text
        d = wire.unpackb(r.content)
        after = planner.get(f"/episodes/{eid}").json()
        assert d["sub_goal_index"] == 1 and after["last_step"] == 8
        done = [x for x in after["results"] if x["skill"] == "take_out_of_bin"]
        assert len(done) == 1 and done[0]["success"], after["results"]   # advanced once, not twice
