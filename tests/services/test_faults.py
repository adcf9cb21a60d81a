"""Faults: Redis dies mid-episode (the episode finishes, degraded), or dies and comes back empty
(the episode goes on from the planner's newer copy, which is written back); the graph service dies
(/act answers 503 naming it; after a restart the episode goes on with no state lost); the planner
is killed and restarted while Redis is down (the episode goes on from its spilled state)."""

import httpx
import pytest

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"

pytestmark = pytest.mark.fault


def act(planner, eid, step, scene):
    return planner.post("/act", content=wire.packb({"episode_id": eid, "step": step,
                                                    "observation": observation(scene, default_cameras(48), 48)}),
                        headers=MP)


def first_sub_goal_without_redis(planner, stack):
    """An episode's first step with Redis up, then Redis stopped and the second step (the first
    sub-goal holds, the plan goes on, degraded): (episode id, its scene)."""
    eid = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
    scene = bin_scene()
    assert act(planner, eid, 0, scene).status_code == 200
    stack.stop("redis")
    scene.move("red cube", [0.0, -0.2, -0.005])
    r = act(planner, eid, 8, scene)
    assert r.status_code == 200 and wire.unpackb(r.content)["sub_goal_index"] == 1
    return eid, scene


def test_graph_service_killed_then_restarted(planner, stack):
    eid = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
    scene = bin_scene()
    assert act(planner, eid, 0, scene).status_code == 200
    before = planner.get(f"/episodes/{eid}").json()
    stack.stop("graph")
    r = act(planner, eid, 8, scene)
    assert r.status_code == 503
    assert "graph service unavailable" in r.json()["error"]
    ready = planner.get("/readyz")
    assert ready.status_code == 503 and ready.json()["dependencies"]["graph"].startswith("unreachable"), ready.text
    assert planner.get(f"/episodes/{eid}").json() == before  # nothing half-applied
    stack.start_service("graph")
    r = act(planner, eid, 8, scene)
    assert r.status_code == 200 and wire.unpackb(r.content)["sub_goal_index"] == 0
    assert planner.get(f"/episodes/{eid}").json()["last_step"] == 8


def test_redis_restarted_empty_mid_episode(planner, stack):
    """Redis killed (SIGKILL) and started again with nothing in it: once the planner sees it back
    (its /readyz), the episode goes on from the state the planner wrote last, which is back in
    Redis after the next step."""
    eid = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
    scene = bin_scene()
    assert act(planner, eid, 0, scene).status_code == 200
    stack.procs["redis"].kill()
    stack.procs["redis"].wait(timeout=30)
    scene.move("red cube", [0.0, -0.2, -0.005])
    r = act(planner, eid, 8, scene)
    assert r.status_code == 200 and wire.unpackb(r.content)["sub_goal_index"] == 1
    stack.start_redis()                                  # the same port, an empty store
    import time

    import redis
    client = redis.Redis.from_url(stack.s.redis())
    for _ in range(200):   # the planner tries Redis again within a few seconds; its /readyz pings it
        if planner.get("/readyz").json()["status"] == "ready":
            break
        time.sleep(0.1)
    assert planner.get("/readyz").json()["status"] == "ready" and client.dbsize() == 0
    scene.move("blue cube", [-0.17, -0.12, 0.005])
    d = wire.unpackb(act(planner, eid, 16, scene).content)
    assert d["episode_done"]
    status = planner.get(f"/episodes/{eid}").json()
    assert status["score"] == 1.0 and status["last_step"] == 16 and status["state_backend"] == "redis"
    assert any(k.decode().endswith(eid) for k in client.keys("*")), client.keys("*")   # written back


def test_redis_killed_mid_episode(planner, stack):
    eid, scene = first_sub_goal_without_redis(planner, stack)
    scene.move("blue cube", [-0.17, -0.12, 0.005])
    d = wire.unpackb(act(planner, eid, 16, scene).content)
    assert d["episode_done"]
    status = planner.get(f"/episodes/{eid}").json()
    assert status["score"] == 1.0 and status["state_backend"] == "memory"
    for name in ("planner", "graph"):
        ready = httpx.get(stack.s.url(name) + "/readyz", timeout=60)
        assert ready.status_code == 200 and ready.json()["status"] == "degraded", ready.text
        assert "status degraded" in httpx.get(stack.s.url(name) + "/metrics").text
    assert 'cbf_graph_cache_total{cache="feature",result="bypass"}' in httpx.get(stack.s.url("graph") + "/metrics").text
    # a new episode works without Redis too
    eid2 = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
    assert act(planner, eid2, 0, bin_scene()).status_code == 200


def test_planner_restarted_while_redis_is_down(planner, stack):
    """Redis down, then the planner killed (SIGKILL) and started again: the episode goes on from
    the state the planner spilled to its folder, and is written back once Redis returns."""
    if "redis" not in stack.procs:   # an earlier test left it stopped
        stack.start_redis()
    eid, scene = first_sub_goal_without_redis(planner, stack)
    stack.procs["planner"].kill()
    stack.procs["planner"].wait(timeout=30)
    stack.procs.pop("planner")
    stack.start_service("planner")
    status = planner.get(f"/episodes/{eid}").json()
    assert status["sub_goal_index"] == 1 and status["last_step"] == 8 and status["state_backend"] == "memory"
    scene.move("blue cube", [-0.17, -0.12, 0.005])
    d = wire.unpackb(act(planner, eid, 16, scene).content)
    assert d["episode_done"]
    stack.start_redis()
    import time

    for _ in range(200):
        if planner.get("/readyz").json()["status"] == "ready":
            break
        time.sleep(0.1)
    status = planner.get(f"/episodes/{eid}").json()
    assert status["score"] == 1.0 and status["last_step"] == 16
