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


def _ndarray_ext(dtype, shape, raw):
    return msgpack.ExtType(42, msgpack.packb([dtype, shape, raw]))


@pytest.mark.parametrize("name,payload,status,words", [
    ("undefined ext type", lambda eid: {"episode_id": eid, "step": 8, "observation": msgpack.ExtType(7, b"boo")},
     400, "ext type 7"),
    ("shape beside the buffer", lambda eid: {"episode_id": eid, "step": 8, "observation": {
        **obs(), "robot_state": _ndarray_ext("<f4", [9], b"\x00" * 12)}}, 400, "bytes"),
    ("an object dtype", lambda eid: {"episode_id": eid, "step": 8, "observation": {
        **obs(), "robot_state": _ndarray_ext("|O", [9], b"\x00" * 72)}}, 400, "dtype"),
    ("a string dtype", lambda eid: {"episode_id": eid, "step": 8, "observation": {
        **obs(), "robot_state": _ndarray_ext("<U4", [9], b"\x00" * 144)}}, 400, "dtype"),
    ("a huge declared shape", lambda eid: {"episode_id": eid, "step": 8, "observation": {
        **obs(), "robot_state": _ndarray_ext("<f4", [2**40, 2**40], b"")}}, 400, "elements"),
    ("a negative dimension", lambda eid: {"episode_id": eid, "step": 8, "observation": {
        **obs(), "robot_state": _ndarray_ext("<f4", [-9], b"")}}, 400, "shape"),
])
def test_wire_level_attacks(planner, good, name, payload, status, words):
    """Payloads beyond the schema, at the wire: each a clear 4xx at once, and the planner goes on."""
    r = planner.post("/act", content=msgpack.packb(payload(good[0]), default=_wire_default), headers=MP)
    got = check(r, status, "body")
    assert words.lower() in got["error"].lower(), (name, got)
    assert planner.get("/readyz").status_code == 200


def test_nesting_bombs(planner, good):
    """An observation nested 100,000 arrays deep, in msgpack and in JSON: a 400, and the planner goes on."""
    head = b"\x83" + b"".join(msgpack.packb(x) for x in ("episode_id", good[0], "step", 8, "observation"))
    check(planner.post("/act", content=head + b"\x91" * 100_000 + b"\xc0", headers=MP), 400, "body")
    bomb = ('{"episode_id": "%s", "step": 8, "observation": ' % good[0]) + "[" * 100_000 + "]" * 100_000 + "}"
    check(planner.post("/act", content=bomb.encode(), headers={"Content-Type": "application/json"}), 400, "body")
    assert planner.get("/readyz").status_code == 200


def _wire_default(obj):
    if isinstance(obj, np.ndarray):
        return msgpack.ExtType(42, msgpack.packb([wire._dtype_str(obj), list(obj.shape), obj.tobytes()]))
    raise TypeError(type(obj))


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


def _edit(a, index, value=None, scale=None):
    """A copy of ``a`` with ``a[index]`` set to ``value`` or multiplied by ``scale``."""
    a = np.array(a, copy=True)
    a[index] = value if scale is None else a[index] * scale
    return a


# the frame field, the bad value made from the good one, words of the error; the id says what is wrong
BAD_CAMERAS = [
    pytest.param("intrinsics", lambda K: _edit(K, (0, 0), scale=-1), "focal lengths must be positive",
                 id="negative focal length"),
    pytest.param("intrinsics", lambda K: _edit(K, (1, 1), 0.0), "focal lengths must be positive", id="zero focal length"),
    pytest.param("intrinsics", lambda K: K * 2.0, "OpenCV camera matrix", id="scaled camera matrix"),
    pytest.param("extrinsics", lambda T: _edit(T, np.s_[:3, :3], scale=1.5), "orthonormal", id="scaled rotation"),
    pytest.param("extrinsics", lambda T: _edit(T, (0, 1), T[0, 1] + 0.2), "orthonormal", id="sheared rotation"),
    pytest.param("extrinsics", lambda T: _edit(T, np.s_[:3, 0], scale=-1), "determinant +1", id="reflection"),
    pytest.param("extrinsics", lambda T: _edit(T, (3, 0), 0.2), "last row", id="bad last row"),
]


@pytest.mark.parametrize("key,bad,words", BAD_CAMERAS)
def test_unreal_cameras_act(planner, good, key, bad, words):
    o = obs()
    o["frames"][1][key] = bad(o["frames"][1][key])
    body = check(post_act(planner, good[0], o), 422, f"frames.1.{key}")
    assert words in body["error"], body


@pytest.fixture(scope="module")
def perception(stack):
    import httpx

    with httpx.Client(base_url=stack.s.url("perception"), timeout=60) as c:
        yield c


def segment(perception, o):
    body = {"frames": o["frames"], "objects": [{"name": "blue cube"}, {"name": "bin", "role": "object"}],
            "gripper": o["gripper"]}
    return perception.post("/segment", content=wire.packb(body), headers=MP)


@pytest.mark.parametrize("key,bad,words", BAD_CAMERAS)
def test_unreal_cameras_segment(perception, key, bad, words):
    o = obs()
    o["frames"][0][key] = bad(o["frames"][0][key])
    body = check(segment(perception, o), 422, f"frames.0.{key}")
    assert body["field"] == f"frames.0.{key}" and words in body["error"], body


def test_real_cameras_pass(perception):
    o = obs()
    assert segment(perception, o).status_code == 200
    o["frames"][0]["intrinsics"] = _edit(o["frames"][0]["intrinsics"], (0, 1), 0.5)   # skew is allowed
    o["frames"][1]["extrinsics"] = o["frames"][1]["extrinsics"].astype(np.float32)   # float32 round-off is rigid
    r = segment(perception, o)
    assert r.status_code == 200, r.text
    assert {n["name"] for n in wire.unpackb(r.content)["nodes"]} >= {"blue cube", "bin"}


def scene_points(perception, o, **kw):
    body = {"frames": o["frames"], "points": 64, "lo": [-0.45, -0.5, 0.004], "hi": [0.45, 0.5, 0.6], **kw}
    return perception.post("/scene_points", content=wire.packb(body), headers=MP)


def test_scene_points_and_its_bad_input(perception):
    """The whole scene's points (a dp3 policy's observation): the box's points, and a 422 naming
    the field for a box turned inside out, one that holds nothing, too many points or a bad camera."""
    o = obs()
    r = scene_points(perception, o)
    assert r.status_code == 200, r.text
    d = wire.unpackb(r.content)
    assert d["points"].shape == (64, 3) and d["mask_area"] > 64 and (d["points"][:, 2] >= 0.004).all()
    check(scene_points(perception, o, lo=[0.5, -0.5, 0.0], hi=[0.4, 0.5, 0.6]), 422, "hi")
    body = check(scene_points(perception, o, lo=[2.0, 2.0, 2.0], hi=[3.0, 3.0, 3.0]), 422, "frames")
    assert "workspace" in body["error"]
    check(scene_points(perception, o, points=100_000), 422, "points")
    o["frames"][0]["extrinsics"] = _edit(o["frames"][0]["extrinsics"], (3, 0), 0.2)
    check(scene_points(perception, o), 422, "frames.0.extrinsics")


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


def test_a_gripper_position_alone_names_the_gripper(planner):
    """A gripper given by its position alone, in frames that do not show the hand links: the
    gripper node cannot be built, and the 422 names observation.gripper and what it needs."""
    o = obs()
    o["gripper"] = {"position": [0.0, 0.0, 0.25], "width": 0.08, "closing": False}
    body = check(planner.post("/episodes", content=wire.packb({"instruction": INSTRUCTION, "observation": o}),
                              headers=MP), 422, "observation.gripper")
    assert body["field"] == "observation.gripper" and "tcp_pose" in body["error"], body
    eid = planner.post("/episodes", json={"instruction": INSTRUCTION}).json()["episode_id"]
    body = check(post_act(planner, eid, o, step=0), 422, "observation.gripper")
    assert body["field"] == "observation.gripper" and "tcp_pose" in body["error"], body


def test_unparseable_instruction_and_bad_steps(planner, good):
    check(planner.post("/episodes", json={"instruction": "dance"}), 422, "instruction")
    check(post_act(planner, good[0], obs(), step=-1), 422, "step")
    # integers past 64 bits (JSON has no bound) are refused before they reach msgpack or torch
    for key in ("step", "seed"):
        body = {"episode_id": good[0], "step": 8, "observation": obs(), key: 2**64}
        r = planner.post("/act", content=wire.dumps_json(body), headers={"Content-Type": "application/json"})
        check(r, 422, key)
    check(planner.post("/act", content=b"{}", headers={"Content-Type": "text/plain"}), 415, "body")


def test_other_episodes_unaffected(planner, good):
    eid, before = good
    after = planner.get(f"/episodes/{eid}").json()
    assert after == before
    r = post_act(planner, eid, observation(bin_scene(), default_cameras(48), 48), step=8)
    assert r.status_code == 200 and wire.unpackb(r.content)["actions"].shape == (8, 8)
