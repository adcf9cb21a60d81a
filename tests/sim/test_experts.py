"""Every scripted expert solves its atomic skill in its training scene on a few seeds, and the
experts in order solve every composition scene (with its distractors and variation)."""

import gymnasium as gym
import numpy as np
import pytest
import sapien

import cbfocus.sim.tasks  # noqa: F401
from cbfocus.sim.experts import (PICK_AND_PLACE, SKILL_EXPERTS, finish, grasp_pose, move, planner_for, solve,
                                 takeover)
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


@pytest.mark.parametrize("skill", ["stack_cube", "place_banana_on_ellipse"])
def test_the_expert_takes_over_a_grasp_it_did_not_make(skill):
    """An expert correction's hand-over with the object in the hand: the expert carries and
    places it from the grasp as it is (a centimetre off its own), without letting go first."""
    env = gym.make(TRAINING[skill], obs_mode="state")
    try:
        env.reset(seed=0)
        actor, _, _, grasp = PICK_AND_PLACE[skill](env)
        g = grasp if grasp is not None else grasp_pose(env, actor)
        off = sapien.Pose(np.asarray(g.p) + [0.006, 0.004, 0.0], g.q)
        planner = planner_for(env)
        try:
            assert move(planner, sapien.Pose(np.asarray(off.p) + [0, 0, 0.05], g.q)) and move(planner, off)
            planner.close_gripper()
            assert move(planner, sapien.Pose(np.asarray(off.p) + [0, 0, 0.03], g.q))
        finally:
            planner.close()
        expert = takeover(env, skill)
        assert expert not in (None, SKILL_EXPERTS[skill])
        assert finish(env, skill, expert)
    finally:
        env.close()


def test_the_expert_takes_over_a_closed_hand_only_where_it_can():
    """Fingers closed on nothing: a pick-and-place expert opens them and runs as usual; the stack
    push starts with closed fingers anyway; a tool skill's closed hand has no expert."""
    for skill, seed in (("lift_cube_to_center", 1), ("push_stack_to_center", 1), ("pull_cube_with_tool", 0)):
        env = gym.make(TRAINING[skill], obs_mode="state")
        try:
            env.reset(seed=seed)
            planner = planner_for(env)
            try:
                planner.close_gripper()
            finally:
                planner.close()
            expert = takeover(env, skill)
            if skill == "pull_cube_with_tool":
                assert expert is None
                continue
            assert expert is not None
            assert (expert is SKILL_EXPERTS[skill]) == (skill == "push_stack_to_center")
            assert finish(env, skill, expert), skill
        finally:
            env.close()
