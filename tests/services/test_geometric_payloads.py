"""Geometric payloads a real robot sends, against the real stack: objects of no point or one
point, an object whose mask is empty, and a sub-goal whose object stays out of view for longer
than the node memory carries it. Each is refused with a 4xx naming the field or handled with a
clear result; none is a 5xx, and none hangs (every call has the client's timeout)."""

import numpy as np

from cbfocus import wire
from cbfocus.graph.builder import NodeMemory
from cbfocus.scenes import bin_scene, default_cameras, observation

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"


def _hidden(o: dict, name: str) -> dict:
    """``o`` with ``name``'s pixels gone from every frame's segmentation (out of view)."""
    for f in o["frames"]:
        ids = [k for k, v in f["id_to_name"].items() if v == name]
        f["segmentation"] = np.where(np.isin(f["segmentation"], ids), 0, f["segmentation"])
    return o


def _post(client, path, body):
    return client.post(path, content=wire.packb(body), headers=MP)


def test_objects_of_no_point_or_one_point(stack):
    import httpx

    with httpx.Client(base_url=stack.s.url("relations"), timeout=60) as c:
        cube = np.array([[0.0, 0.0, 0.02], [0.02, 0.02, 0.04], [0.0, 0.02, 0.0], [0.02, 0.0, 0.03]], np.float32)
        empty = _post(c, "/relations", {"objects": [{"name": "cube", "points": cube},
                                                    {"name": "ghost", "points": np.zeros((0, 3), np.float32)}]})
        assert empty.status_code == 422, empty.text
        assert empty.json()["field"] == "objects.1.points" and "point" in empty.json()["error"]
        one = _post(c, "/relations", {"objects": [{"name": "cube", "points": cube},
                                                  {"name": "speck", "points": np.array([[0.01, 0.01, 0.06]], np.float32)}]})
        assert one.status_code == 200, one.text            # one point is a place: relations are judged from it
        edges = wire.unpackb(one.content)["edges"]
        assert {(e["src"], e["dst"]) for e in edges} <= {("cube", "speck"), ("speck", "cube")}


def test_an_empty_mask(stack):
    import httpx

    o = _hidden(observation(bin_scene(), default_cameras(48), 48), "blue cube")
    body = {"frames": o["frames"], "objects": [{"name": "blue cube"}, {"name": "bin"}], "gripper": o["gripper"]}
    with httpx.Client(base_url=stack.s.url("perception"), timeout=60) as c:
        r = _post(c, "/segment", body)
        assert r.status_code == 422 and r.json()["field"] == "objects", r.text
        assert "blue cube" in r.json()["error"] and "not visible" in r.json()["error"]
        kept = _post(c, "/segment", {**body, "keep_hidden": True})
        assert kept.status_code == 200, kept.text
        nodes = {n["name"]: n for n in wire.unpackb(kept.content)["nodes"]}
        assert nodes["blue cube"]["mask_area"] == 0 and len(nodes["blue cube"]["points"]) == 0
        assert nodes["bin"]["mask_area"] > 0


def test_an_object_out_of_view_for_many_frames(planner):
    """The red cube is seen when the episode starts, then never again: the node memory carries it
    for its frames, then the sub-goal that needs it fails ("focus lost") and the next one starts;
    every call answers 200 in the client's time."""
    scene, cams = bin_scene(), default_cameras(48)
    eid = wire.unpackb(_post(planner, "/episodes", {"instruction": INSTRUCTION,
                                                    "observation": observation(scene, cams, 48)}).content)["episode_id"]
    done = None
    for step in range(NodeMemory().max_age + 10):
        o = observation(scene, cams, 48) if step == 0 else _hidden(observation(scene, cams, 48), "red cube")
        r = _post(planner, "/act", {"episode_id": eid, "step": step, "observation": o})
        assert r.status_code == 200, (step, r.text)
        d = wire.unpackb(r.content)
        if d["sub_goal_done"]:
            done = (step, d)
            break
    assert done is not None, "the lost object's sub-goal never ended"
    step, d = done
    assert d["completion"].startswith("focus lost") and "red cube" in d["completion"], d["completion"]
    assert step >= NodeMemory().max_age and not d["episode_done"]
    status = planner.get(f"/episodes/{eid}").json()
    assert [r["success"] for r in status["results"]] == [False] and status["sub_goal_index"] == 1
