"""Family 1 ("cube out and in") on real ManiSkill environments: scenes build, reset and render
offline; the success predicates are right on constructed states; the experts solve their skills;
an observation converts into a scene graph whose nodes are exactly the skill's objects."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import cbfocus.sim.tasks  # noqa: F401  (registers the envs, prepares Vulkan)
from cbfocus.sim.convert import skill_graph
from cbfocus.sim.experts import solve
from cbfocus.sim.tasks.cube_bin import BIN_WALL, CUBE_HALF

ENVS = {"CBF-TakeOutOfBin-v1": ["take_out_of_bin"], "CBF-PutIntoBin-v1": ["put_into_bin"],
        "CBF-CubeOutAndIn-v1": ["take_out_of_bin", "put_into_bin"]}


@pytest.fixture(scope="module")
def envs():
    made = {n: gym.make(n, obs_mode="rgb+depth+segmentation") for n in ENVS}
    yield made
    for e in made.values():
        e.close()


@pytest.mark.parametrize("name", list(ENVS))
def test_scene_builds_resets_and_renders(envs, name):
    obs, info = envs[name].reset(seed=0)
    cam = obs["sensor_data"]["base_camera"]
    assert cam["rgb"].shape == (1, 128, 128, 3) and cam["depth"].shape == (1, 128, 128, 1)
    seg_ids = set(np.unique(cam["segmentation"].cpu().numpy()).tolist())
    names = {v.name for k, v in envs[name].unwrapped.segmentation_id_map.items() if k in seg_ids}
    want = {"bin"} | ({"red_cube"} if "take_out_of_bin" in ENVS[name] else set()) | \
        ({"blue_cube"} if "put_into_bin" in ENVS[name] else set())
    assert want <= names  # every object of the scene is in view
    assert float(cam["rgb"].float().std()) > 5  # a real rendering, not a blank frame
    ev = envs[name].unwrapped.evaluate()
    assert not bool(ev["success"][0]) and float(ev["score"][0]) == 0.0


def _place(actor, xyz):
    from mani_skill.utils.structs import Pose
    actor.set_pose(Pose.create_from_pq(p=torch.tensor([xyz], dtype=torch.float32), q=[1, 0, 0, 0]))


def test_predicates_on_constructed_states(envs):
    env = envs["CBF-CubeOutAndIn-v1"]
    env.reset(seed=1)
    u = env.unwrapped
    b = u.bin.pose.p[0].tolist()
    _place(u.red, [b[0] - 0.2, b[1], CUBE_HALF])                        # out, on the table
    _place(u.blue, [b[0], b[1], 2 * BIN_WALL + CUBE_HALF])              # in the bin
    s = u.sub_skill_success()
    assert bool(s["take_out_of_bin"][0]) and bool(s["put_into_bin"][0])
    assert float(u.evaluate()["score"][0]) == 1.0
    _place(u.blue, [b[0], b[1], 0.3])                                  # above the bin: not inside
    _place(u.red, [b[0] + 0.01, b[1], 2 * BIN_WALL + CUBE_HALF])        # back inside
    s = u.sub_skill_success()
    assert not bool(s["take_out_of_bin"][0]) and not bool(s["put_into_bin"][0])
    _place(u.red, [b[0] - 0.2, b[1], 0.2])                             # out but in the air: not done
    assert not bool(u.sub_skill_success()["take_out_of_bin"][0])


@pytest.mark.parametrize("name", list(ENVS))
def test_experts_solve_their_skills(name):
    env = gym.make(name, obs_mode="state")
    try:
        results = [solve(env, ENVS[name], seed) for seed in range(3)]
    finally:
        env.close()
    assert all(all(r.values()) for r in results), results


def test_observation_converts_to_the_focused_graph(envs):
    env = envs["CBF-CubeOutAndIn-v1"]
    obs, _ = env.reset(seed=2)
    g = skill_graph(env, obs, "take_out_of_bin", {"obj": "red cube", "bin": "bin"})
    assert g.names == ["gripper", "red cube", "bin"]          # the blue cube is out of focus
    assert g.has("red cube", "inside", "bin")
    red = env.unwrapped.red.pose.p[0].numpy()
    assert np.linalg.norm(g.node("red cube").centroid[:2] - red[:2]) < 0.02
    g2 = skill_graph(env, obs, "put_into_bin", {"obj": "blue cube", "bin": "bin"})
    assert g2.names == ["gripper", "blue cube", "bin"] and not g2.has("blue cube", "inside", "bin")
    assert g.robot_state.shape == (9,)
