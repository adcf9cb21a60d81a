"""The planner with every stage in its process (CBF_PLANNER_MODE=embedded) runs the same episode."""

import httpx

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation
from services.common.settings import StackSettings
from services.launch import Stack
from tests.stack import free_ports

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}

def test_embedded_episode(tmp_path, monkeypatch):
    p, r = free_ports(2)
    for k, v in {"CBF_PLANNER_PORT": p, "CBF_REDIS_PORT": r, "CBF_PLANNER_MODE": "embedded",
                 "CBF_POLICY_PRESET": "tiny", "CBF_POINTS_PER_NODE": 32}.items():
        monkeypatch.setenv(k, str(v))
    # the other services are not running: their ports point nowhere
    for k in ("CBF_PERCEPTION_PORT", "CBF_RELATIONS_PORT", "CBF_GRAPH_PORT", "CBF_POLICY_PORT"):
        monkeypatch.setenv(k, str(free_ports(1)[0]))
    st = Stack(StackSettings(), log=open(tmp_path / "log", "w"))
    st.start_redis()
    st.start_service("planner")
    try:
        c = httpx.Client(base_url=st.s.url("planner"), timeout=60)
        eid = c.post("/episodes", json={"instruction": "put the blue cube into the bin so that only the blue cube "
                                                       "remains inside"}).json()["episode_id"]
        scene, cams = bin_scene(), default_cameras(48)
        done = None
        for step in range(0, 64, 8):
            if step == 8:
                scene.move("red cube", [0.0, -0.2, -0.005])
            if step == 16:
                scene.move("blue cube", [-0.17, -0.12, 0.005])
            if step == 0:   # a gripper by its position alone: refused, naming the field, and the episode goes on
                o = observation(scene, cams, 48)
                o["gripper"] = {"position": [0.0, 0.0, 0.25], "width": 0.08, "closing": False}
                bad = c.post("/act", content=wire.packb({"episode_id": eid, "step": step, "observation": o}), headers=MP)
                assert bad.status_code == 422 and bad.json()["field"] == "observation.gripper", bad.text
            d = wire.unpackb(c.post("/act", content=wire.packb({"episode_id": eid, "step": step,
                                                                 "observation": observation(scene, cams, 48)}),
                                    headers=MP).content)
            if d["episode_done"]:
                done = step
                break
            assert d["actions"].shape == (8, 8)
        assert done == 16
        assert c.get(f"/episodes/{eid}").json()["score"] == 1.0
        assert c.get("/readyz").json()["status"] == "ready"
    finally:
        st.stop()
