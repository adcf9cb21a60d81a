"""The perception service with the learned segmenter (CBF_SEGMENTER=learned), as its own uvicorn
process in a real stack: a frame of a real ManiSkill scene gets the masks of known names, an
unknown name a clear 422, and the simulator's ids in the frame are not what an object's mask comes from."""

import httpx
import numpy as np
import pytest

from cbfocus import wire
from tests.stack import running_stack

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}


@pytest.fixture(scope="module")
def learned_stack(segmenter_checkpoint, tmp_path_factory):
    with running_stack(tmp_path_factory.mktemp("stack"), {
            "CBF_CHECKPOINT": "fresh", "CBF_POLICY_PRESET": "tiny", "CBF_TORCH_THREADS": "1",
            "CBF_SEGMENTER": "learned", "CBF_SEGMENTER_CHECKPOINT": str(segmenter_checkpoint),
            "HF_HUB_OFFLINE": "1"}) as st:
        yield st


@pytest.fixture(scope="module")
def perception(learned_stack):
    with httpx.Client(base_url=learned_stack.s.url("perception"), timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def frame(segmenter_frames):
    """A real observation of the put_into_bin training scene, as the sim client sends it."""
    from harness.sim import observation
    from cbfocus.sim.env import make_env

    env = make_env("CBF-PutIntoBin-v1")
    try:
        obs, _ = env.reset(seed=0)
        return observation(env, obs)
    finally:
        env.close()


def segment(perception, o, names, **kw):
    body = {"frames": o["frames"], "objects": [{"name": n} for n in names], "gripper": o["gripper"], **kw}
    return perception.post("/segment", content=wire.packb(body), headers=MP)


def test_known_names_get_masks_unknown_names_a_422(perception, frame):
    assert perception.get("/readyz").json().get("segmenter") == "learned"
    r = segment(perception, frame, ["bin", "yellow tool"], keep_hidden=True)
    assert r.status_code == 200, r.text
    nodes = {n["name"]: n for n in wire.unpackb(r.content)["nodes"]}
    assert set(nodes) == {"gripper", "bin", "yellow tool"}
    assert nodes["bin"]["mask_area"] > 50 and len(nodes["bin"]["points"]) > 0
    r = segment(perception, frame, ["bin", "purple elephant"])
    assert r.status_code == 422, r.text
    assert "purple elephant" in r.json()["error"] and r.json()["field"] == "objects"


def test_the_simulator_ids_are_not_read(perception, frame):
    a = wire.unpackb(segment(perception, frame, ["bin"], keep_hidden=True).content)
    blind = {**frame, "frames": [{**f, "segmentation": np.zeros_like(f["segmentation"]), "id_to_name": {0: "nothing"}}
                                 for f in frame["frames"]]}
    b = wire.unpackb(segment(perception, blind, ["bin"], keep_hidden=True).content)
    pick = lambda r: next(n for n in r["nodes"] if n["name"] == "bin")   # noqa: E731
    assert pick(a)["mask_area"] == pick(b)["mask_area"] > 0
    assert np.allclose(pick(a)["points"], pick(b)["points"])


def test_the_scene_prompt_travels_and_unknown_scene_names_are_refused(perception, frame):
    """The planner tells perception the episode's other objects (``scene``); the bin's mask with
    the scene is the one the library's segmenter gives with it, and an unknown name there is a 422."""
    r = segment(perception, frame, ["bin"], keep_hidden=True, scene=["red cube", "bin"])
    assert r.status_code == 200, r.text
    assert next(n for n in wire.unpackb(r.content)["nodes"] if n["name"] == "bin")["mask_area"] > 50
    r = segment(perception, frame, ["bin"], scene=["red cube", "purple elephant"])
    assert r.status_code == 422 and "purple elephant" in r.json()["error"], r.text
    assert r.json()["field"] == "scene"
    r = segment(perception, frame, ["bin"], scene=[""])
    assert r.status_code == 422 and "scene" in r.text, r.text


def test_the_planner_says_the_policy_learned_other_masks(learned_stack):
    """A policy trained on the simulator's ids, served beside the learned segmenter: the planner's
    /metadata says so (and logs it), where a matching pair says nothing (tests/clients/test_shipped.py)."""
    meta = httpx.get(learned_stack.s.url("planner") + "/metadata", timeout=60).json()
    assert meta["segmenter"] == "learned" and meta["masks"] == "oracle"
    assert "CBF_SEGMENTER=learned" in meta["masks_warning"] and meta["checkpoint_id"] in meta["masks_warning"]
