"""Family 1 ("cube out and in") on real ManiSkill environments: the success predicates are right
on constructed states; an observation converts into a scene graph whose nodes are exactly the
skill's objects, the other cube out of focus."""

import gymnasium as gym
import numpy as np
import pytest

import cbfocus.sim.tasks  # noqa: F401  (registers the envs, prepares Vulkan)
from cbfocus.sim.convert import skill_graph
from cbfocus.sim.tasks.cube_bin import BIN_WALL, CUBE_HALF
from tests.helpers import put

@pytest.fixture(scope="module")
def env():
    e = gym.make("CBF-CubeOutAndIn-v1", obs_mode="rgb+depth+segmentation", variation={})
    yield e
    e.close()


def test_predicates_on_constructed_states(env):
    env.reset(seed=1)
    u = env.unwrapped
    b = u.bin.pose.p[0].tolist()
    put(u.red, [b[0] - 0.2, b[1], CUBE_HALF])                        # out, on the table
    put(u.blue, [b[0], b[1], 2 * BIN_WALL + CUBE_HALF])              # in the bin
    s = u.sub_skill_success()
    assert bool(s["take_out_of_bin"][0]) and bool(s["put_into_bin"][0])
    assert float(u.evaluate()["score"][0]) == 1.0
    put(u.blue, [b[0], b[1], 0.3])                                  # above the bin: not inside
    put(u.red, [b[0] + 0.01, b[1], 2 * BIN_WALL + CUBE_HALF])        # back inside
    s = u.sub_skill_success()
    assert not bool(s["take_out_of_bin"][0]) and not bool(s["put_into_bin"][0])
    put(u.red, [b[0] - 0.2, b[1], 0.2])                             # out but in the air: not done
    assert not bool(u.sub_skill_success()["take_out_of_bin"][0])


def test_observation_converts_to_the_focused_graph(env):
    obs, _ = env.reset(seed=2)
    g = skill_graph(env, obs, "take_out_of_bin", {"obj": "red cube", "bin": "bin"})
    assert g.names == ["gripper", "red cube", "bin"]          # the blue cube is out of focus
    assert g.has("red cube", "inside", "bin")
    red = env.unwrapped.red.pose.p[0].numpy()
    assert np.linalg.norm(g.node("red cube").centroid[:2] - red[:2]) < 0.02
    g2 = skill_graph(env, obs, "put_into_bin", {"obj": "blue cube", "bin": "bin"})
    assert g2.names == ["gripper", "blue cube", "bin"] and not g2.has("blue cube", "inside", "bin")
    assert g.robot_state.shape == (9,)
