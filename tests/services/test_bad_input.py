"""Bad input gets a clear 4xx JSON error naming the field, and leaves other episodes alone."""

import msgpack
import numpy as np
import pytest

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"


@pytest.fixture(scope="module")
def good(planner):
    eid = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
    r = planner.post("/act", content=wire.packb({"episode_id": eid, "step": 0,
                                                 "observation": observation(bin_scene(), default_cameras(48), 48)}),
                     headers=MP)
    assert r.status_code == 200
    return eid, planner.get(f"/episodes/{eid}").json()


def obs(**frame_changes):
    o = observation(bin_scene(), default_cameras(48), 48)
    o["frames"][0].update(frame_changes)
    return o


def post_act(planner, eid, o, step=8):
    return planner.post("/act", content=wire.packb({"episode_id": eid, "step": step, "observation": o}), headers=MP)


def check(r, status, field=None):
    assert r.status_code == status, r.text
    body = r.json()
    assert r.headers["content-type"].startswith("application/json") and body["error"]
    if field is not None:
        assert body["field"] is not None and field in body["field"], body
    return body


def test_malformed_msgpack(planner, good):
    check(planner.post("/act", content=b"\xc1\x00garbage", headers=MP), 400, "body")
    bad_ext = msgpack.packb({"episode_id": good[0], "x": msgpack.ExtType(42, b"\x93\xa3<f4\x91\x05\xc4\x01a")})
    check(planner.post("/act", content=bad_ext, headers=MP), 400, "body")


def test_wrong_dtype_and_shape(planner, good):
    eid = good[0]
    check(post_act(planner, eid, obs(depth=np.zeros((48, 48), bool))), 422, "frames.0.depth")
    check(post_act(planner, eid, obs(intrinsics=np.eye(2))), 422, "frames.0.intrinsics")
    check(post_act(planner, eid, obs(rgb=np.zeros((48, 40, 3), np.uint8))), 422, "frames.0.rgb")
    o = obs()
    o["robot_state"] = np.zeros(4, np.float32)
    check(post_act(planner, eid, o), 422, "robot_state")
    check(post_act(planner, eid, obs(depth=[[1.0, 2.0]])), 422, "frames.0.depth")


def test_nan_depth(planner, good):
    d = obs()["frames"][0]["depth"].copy()
    d[3, 3] = np.nan
    body = check(post_act(planner, good[0], obs(depth=d)), 422, "frames.0.depth")
    assert "NaN" in body["error"]


def test_missing_fields(planner, good):
    check(planner.post("/act", content=wire.packb({"episode_id": good[0], "step": 3}), headers=MP), 422, "observation")
    o = obs()
    del o["frames"][0]["intrinsics"]
    check(post_act(planner, good[0], o), 422, "intrinsics")
    check(planner.post("/episodes", json={}), 422, "instruction")


def test_unknown_episode(planner):
    check(post_act(planner, "no-such-episode", obs()), 404, "episode_id")
    check(planner.get("/episodes/no-such-episode"), 404, "episode_id")


def test_oversized_body(planner, good):
    big = wire.packb({"episode_id": good[0], "step": 1, "observation": obs(), "pad": np.zeros(2_000_000, np.float32)})
    check(planner.post("/act", content=big, headers=MP), 413, "body")


def test_unknown_object_name(planner):
    eid = planner.post("/episodes", json={
        "instruction": "put the purple cube into the bin"}).json()["episode_id"]
    body = check(post_act(planner, eid, obs(), step=0), 422, "objects")
    assert "purple cube" in body["error"]


def test_unparseable_instruction_and_bad_steps(planner, good):
    check(planner.post("/episodes", json={"instruction": "dance"}), 422, "instruction")
    check(post_act(planner, good[0], obs(), step=-1), 422, "step")
    check(planner.post("/act", content=b"{}", headers={"Content-Type": "text/plain"}), 415, "body")


def test_other_episodes_unaffected(planner, good):
    eid, before = good
    after = planner.get(f"/episodes/{eid}").json()
    assert after == before
    r = post_act(planner, eid, observation(bin_scene(), default_cameras(48), 48), step=8)
    assert r.status_code == 200 and wire.unpackb(r.content)["actions"].shape == (8, 8)
