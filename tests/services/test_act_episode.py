"""One full episode through /act on a synthetic scene, every stage exercised, over real
uvicorn processes and a real redis-server; plus the other endpoints of every service."""

import httpx
import numpy as np

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"


def act(planner, eid, step, obs, **kw):
    return planner.post("/act", content=wire.packb({"episode_id": eid, "step": step, "observation": obs, **kw}), headers=MP)


def test_full_episode(planner, stack):
    r = planner.post("/episodes", json={"instruction": INSTRUCTION})
    assert r.status_code == 201
    eid = r.json()["episode_id"]
    assert [g["skill"] for g in r.json()["plan"]["sub_goals"]] == ["take_out_of_bin", "put_into_bin"]
    scene, cams = bin_scene(), default_cameras(64)
    seen, keys = [], []
    for step in range(0, 200, 8):
        if step == 16:
            scene.move("red cube", [0.0, -0.2, -0.005])     # the red cube leaves the bin
        if step == 40:
            scene.move("blue cube", [-0.17, -0.12, 0.005])  # the blue cube lands in it
        r = act(planner, eid, step, observation(scene, cams, 64), seed=step)
        assert r.status_code == 200, r.text
        d = wire.unpackb(r.content)
        seen.append((d["sub_goal_index"], d["sub_goal_done"], d["episode_done"]))
        if d["episode_done"]:
            assert d["actions"].shape == (0, 8)
            break
        assert d["actions"].shape == (8, 8) and d["actions"].dtype == np.float32
        assert {"perception", "relations", "graph", "policy", "completion"} <= set(d["timing_ms"])
        keys.append(d["graph_key"])
    assert seen[0] == (0, False, False)
    assert (1, True, False) in seen and seen[-1] == (2, True, True)
    status = planner.get(f"/episodes/{eid}").json()
    assert status["score"] == 1.0 and status["episode_done"] and status["state_backend"] == "redis"
    assert [r["success"] for r in status["results"]] == [True, True]
    # the graph of a frame is stored and drawn; its feature is cached
    g = httpx.get(stack.s.url("graph") + f"/graphs/{keys[-1]}").json()
    assert [n["name"] for n in g["nodes"]] == ["gripper", "blue cube", "bin"]
    png = httpx.get(stack.s.url("graph") + f"/graphs/{keys[-1]}.png")
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    again = httpx.post(stack.s.url("graph") + "/encode", json={"key": keys[-1]})
    assert again.status_code == 200 and again.json()["cached"] is True
    metrics = httpx.get(stack.s.url("graph") + "/metrics").text
    assert 'cbf_graph_cache_total{cache="feature",result="hit"}' in metrics
    meta = httpx.get(stack.s.url("policy") + "/metadata").json()
    assert meta["fresh"] is True and meta["preset"] == "tiny" and meta["n_action_steps"] == 8
    # geometric relations ran in the planner: the points went perception -> planner -> graph only
    assert 'route="/segment"' in httpx.get(stack.s.url("perception") + "/metrics").text
    assert 'route="/relations"' not in httpx.get(stack.s.url("relations") + "/metrics").text


def test_an_episode_chooses_whether_the_arm_returns_between_sub_goals(planner):
    meta = planner.get("/metadata").json()
    plain = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
    assert planner.get(f"/episodes/{plain}").json()["return_to_start"] is meta["return_to_start"] is True
    assert meta["release_after_failure"] is True    # the hand opens on the way back after a failure (the default)
    assert meta["retry_failed"] is False            # first attempts only, as the paper scores (the default)
    eid = planner.post("/episodes", json={"instruction": INSTRUCTION, "return_to_start": False}).json()["episode_id"]
    assert planner.get(f"/episodes/{eid}").json()["return_to_start"] is False
    bad = planner.post("/episodes", json={"instruction": INSTRUCTION, "return_to_start": "sometimes"})
    assert bad.status_code == 422 and "return_to_start" in bad.text


def test_json_and_msgpack_agree(planner):
    eid = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
    obs = observation(bin_scene(), default_cameras(48), 48)
    j = planner.post("/act", content=wire.dumps_json({"episode_id": eid, "step": 0, "observation": obs, "seed": 1}),
                     headers={"Content-Type": "application/json"})
    assert j.status_code == 200 and j.headers["content-type"].startswith("application/json")
    a = wire.loads_json(j.content)["actions"]
    m = act(planner, eid, 0, obs, seed=1)
    np.testing.assert_allclose(wire.unpackb(m.content)["actions"], a, atol=1e-5)


def test_health_ready_metrics_and_docs(stack):
    for name in ("planner", "perception", "relations", "graph", "policy"):
        base = stack.s.url(name)
        assert httpx.get(base + "/healthz").json()["status"] == "alive"
        assert httpx.get(base + "/readyz").json()["status"] == "ready"
        m = httpx.get(base + "/metrics")
        assert m.status_code == 200 and f"cbf_{name}_requests_total" in m.text
        assert httpx.get(base + "/openapi.json").status_code == 200
        assert "X-Request-ID" in httpx.get(base + "/healthz", headers={"X-Request-ID": "abc"}).headers


def test_inference_off_the_event_loop_and_bounded(stack):
    """Health checks answer while chunks are denoised; beyond workers + queue: 503 busy."""
    import threading
    import time

    meta = httpx.get(stack.s.url("policy") + "/metadata").json()
    body = wire.packb({"features": np.zeros((2, meta["graph_feature_dim"]), np.float32),
                       "states": np.zeros((2, meta["state_dim"]), np.float32), "text": "stack the cube",
                       "sampler": "ddpm", "steps": 100})
    ends = []  # (status, time the answer came)

    def slow():
        r = httpx.post(stack.s.url("policy") + "/predict", content=body, headers=MP, timeout=120)
        ends.append((r.status_code, time.perf_counter()))

    threads = [threading.Thread(target=slow) for _ in range(24)]
    for t in threads:
        t.start()
    time.sleep(0.05)
    t0 = time.perf_counter()
    h = httpx.get(stack.s.url("policy") + "/healthz", timeout=10)
    t_health = time.perf_counter()
    for t in threads:
        t.join()
    codes = [c for c, _ in ends]
    assert h.status_code == 200
    # answered while chunks were still queued and being denoised (not after the backlog drained);
    # no wall-clock bound: on a loaded 2-core box the absolute time says nothing
    assert sum(t > t_health for c, t in ends if c == 200) >= 2, (t_health - t0, ends)
    assert 200 in codes and 503 in codes     # 2 workers + 8 queued; the rest are told to retry
    assert set(codes) <= {200, 503}


def test_precondition_looks_beyond_the_focus(planner):
    """'stack the purple cube ... if there is no other cube on it': the green cube is not a
    focused object of that sub-goal, yet lying on the red cube it makes the planner skip it."""
    from cbfocus.scenes import BoxScene

    text = ("move the red cube to the center while avoiding the green cube, and then stack the purple cube "
            "on top of the red cube if there is no other cube on it")
    for green_on_red, expect in ((True, [True, False]), (False, [True])):
        s = BoxScene().add("red cube", [-0.02, -0.02, 0.0], [0.02, 0.02, 0.04], (220, 20, 20))
        s.add("purple cube", [0.12, 0.1, 0.0], [0.16, 0.14, 0.04], (150, 40, 200))
        if green_on_red:
            s.add("green cube", [-0.02, -0.02, 0.041], [0.02, 0.02, 0.081], (30, 200, 30))
        else:
            s.add("green cube", [-0.15, 0.1, 0.0], [-0.11, 0.14, 0.04], (30, 200, 30))
        eid = planner.post("/episodes", json={"instruction": text}).json()["episode_id"]
        d = wire.unpackb(act(planner, eid, 0, observation(s, default_cameras(64), 64)).content)
        results = planner.get(f"/episodes/{eid}").json()["results"]
        assert [r["success"] for r in results] == expect, results
        if green_on_red:
            assert d["episode_done"] and "precondition" in results[1]["reason"]
        else:
            assert d["sub_goal_index"] == 1 and d["actions"].shape == (8, 8)
