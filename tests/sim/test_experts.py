"""Every scripted expert solves its atomic skill in its training scene on a few seeds, and the
experts in order solve every composition scene (with its distractors and variation)."""

import gymnasium as gym
import pytest

import cbfocus.sim.tasks  # noqa: F401
from cbfocus.sim.experts import SKILL_EXPERTS, solve
from cbfocus.sim.registry import COMPOSITIONS, TRAINING


def test_every_skill_has_an_expert():
    assert set(TRAINING) <= set(SKILL_EXPERTS)


@pytest.mark.parametrize("skill", list(TRAINING))
def test_expert_solves_its_skill(skill):
    env = gym.make(TRAINING[skill], obs_mode="state")
    try:
        results = [solve(env, seed=seed) for seed in range(2)]
    finally:
        env.close()
    assert all(r == {skill: True} for r in results), results


@pytest.mark.parametrize("env_id", list(COMPOSITIONS))
def test_experts_solve_the_composition(env_id):
    env = gym.make(env_id, obs_mode="state")
    try:
        r = solve(env, seed=0)
    finally:
        env.close()
    assert r and all(r.values()), r
