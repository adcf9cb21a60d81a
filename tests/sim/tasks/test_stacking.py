"""Family 3 ("blocks stacking game"): centre, stack and lift predicates on constructed states;
the composition picks its case from the seed and lists the matching sub-skills."""

import gymnasium as gym
import pytest
import torch

import cbfocus.sim.tasks  # noqa: F401
from cbfocus.sim.tasks.shapes import CUBE_HALF
from tests.helpers import put


@pytest.fixture(scope="module")
def env():
    e = gym.make("CBF-StackingGame-v1", obs_mode="state", variation={})
    yield e
    e.close()


def test_stacking_predicates_on_constructed_states(env):
    env.reset(seed=0)
    u = env.unwrapped
    o = u.objects
    put(o["red cube"], [0.01, 0.0, CUBE_HALF])
    put(o["green cube"], [0.015, 0.0, 3 * CUBE_HALF])
    put(o["purple cube"], [-0.1, 0.2, CUBE_HALF])
    s = u.sub_skill_success()
    assert bool(s["push_stack_to_center"][0]) and not bool(s["stack_cube"][0])
    put(o["green cube"], [0.1, 0.15, CUBE_HALF])                 # green off the red cube
    put(o["purple cube"], [0.01, 0.01, 3 * CUBE_HALF])          # purple on it instead
    s = u.sub_skill_success()
    assert not bool(s["push_stack_to_center"][0]) and bool(s["stack_cube"][0])
    put(o["red cube"], [0.08, 0.0, CUBE_HALF])                   # outside the centre area
    put(o["purple cube"], [-0.1, 0.2, CUBE_HALF])
    s = u.sub_skill_success()
    assert not bool(s["lift_cube_to_center"][0]) and not bool(s["stack_cube"][0])


def test_composition_case_follows_the_seed(env):
    cases = {}
    for seed in range(8):
        env.reset(seed=seed)
        u = env.unwrapped
        skills = u.episode_skills()
        red, green = u.objects["red cube"].pose.p[0], u.objects["green cube"].pose.p[0]
        stacked = bool(u.stacked_on("green cube", "red cube")[0])
        assert skills == (["push_stack_to_center"] if stacked else ["lift_cube_to_center", "stack_cube"])
        if not stacked:   # the green cube stands between the red cube and the centre
            assert float(torch.linalg.norm(green[:2])) < float(torch.linalg.norm(red[:2]))
        cases[seed] = stacked
        env.reset(seed=seed)
        assert env.unwrapped.episode_skills() == skills            # same seed, same case
    assert set(cases.values()) == {True, False}
