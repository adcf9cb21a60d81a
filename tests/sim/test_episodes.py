"""Composition episodes in closed loop, before any policy is trained: the plan made over HTTP
from each composition scene's first observation is the scene's own sub-skill sequence, and
with the scripted experts' actions served in place of a policy the episode runner completes
the scenes in process and over HTTP with the same results, its verdicts agreeing with the env."""

import numpy as np
import pytest
import torch

from clients import FocusClient
from harness.sim import observation as http_observation
from harness.sim import run_episode as run_http
from cbfocus.config import ReturnToStartConfig
from cbfocus.planner.decompose import RuleBasedDecomposer
from cbfocus.policy.policy import FocusPolicy
from cbfocus.runner import EpisodeRunner, LocalStages
from cbfocus.sim.convert import default_builder
from cbfocus.sim.episodes import ExpertChunks, expert_actions, run_episode
from cbfocus.sim.env import make_env
from cbfocus.sim.registry import COMPOSITIONS
from tests.stack import stack  # noqa: F401

PLAN_SEEDS = range(20)
EVAL_SEED = 1000      # beyond the demonstrations' seeds


def test_plan_from_the_scene_over_http(stack):  # noqa: F811
    with FocusClient(stack.s.url("planner"), timeout=120) as c:
        for env_id in COMPOSITIONS:
            env = make_env(env_id)
            try:
                for seed in PLAN_SEEDS:
                    obs, _ = env.reset(seed=seed)
                    u = env.unwrapped
                    resp = c.new_episode(u.instruction, observation=http_observation(env, obs))
                    got = [[g["skill"], [o["name"] for o in g["objects"]]] for g in resp["plan"]["sub_goals"]]
                    want = [[s, [u.episode_bindings()[s][slot] for slot, _ in _roles(s)]] for s in u.episode_skills()]
                    assert got == want, f"{env_id} seed {seed}"
                    seen = {o["name"] for o in resp["scene"]["objects"]}   # the scene it was planned from
                    assert {n for _, objs in want for n in objs} <= seen
            finally:
                env.close()


def _roles(skill):
    from cbfocus.planner.skills import SKILLS

    return SKILLS[skill].roles


@pytest.mark.parametrize("env_id", list(COMPOSITIONS))
def test_expert_episode_in_process_and_over_http(env_id, stack):  # noqa: F811
    torch.set_num_threads(1)
    actions, ok = expert_actions(env_id, EVAL_SEED)
    assert all(ok.values())
    policy = FocusPolicy.fresh("tiny")          # the stack's stand-in: the same seeded weights
    stages = ExpertChunks(LocalStages(default_builder(policy.cfg.points_per_node), policy), actions)
    env = make_env(env_id)
    try:
        # the recorded actions are one unbroken demonstration: no return between its sub-goals (nor over HTTP)
        local = run_episode(EpisodeRunner(stages, RuleBasedDecomposer(), ReturnToStartConfig(enabled=False)), env, EVAL_SEED)
    finally:
        env.close()
    with FocusClient(stack.s.url("planner"), timeout=120) as c:
        remote = run_http(c, env_id, EVAL_SEED, expert=True)
    assert local["plan"] == local["expected_plan"] == remote["plan"]
    assert local["score"] == remote["score"] == 1.0
    # the planner's verdicts are the same in both paths; where they miss the env's (a stack the arm
    # hides from the one camera), they miss in both: bench/composition_expert.py measures the rate
    assert local["agreement"] == remote["agreement"], (remote["agreement"], remote["planner"])
    assert [a["skill"] for a in local["agreement"]] == [s for s, _ in local["expected_plan"]]
    assert [(r["skill"], r["success"], r["end_step"]) for r in local["planner"]] == \
        [(r["skill"], r["success"], r["end_step"]) for r in remote["planner"]]
    assert np.isclose(local["steps"], remote["steps"])


class _Hold:
    """Stages whose predict holds the arm where it is, the hand open: no sub-goal ever completes."""

    def __init__(self, base) -> None:
        self.base = base

    def __getattr__(self, name: str):
        return getattr(self.base, name)

    def predict(self, features, states, text, options):
        n = self.base.info().n_action_steps
        return np.repeat(np.r_[np.asarray(states[-1][:7], np.float32), 0.04][None], n, 0)


@pytest.mark.parametrize("on_budget", ["next", "end"])
def test_a_spent_budget_moves_on_to_the_next_sub_goal(on_budget):
    """The paper's scoring: the first sub-goal spends its budget and fails, the second still gets
    its own, and the planner ends the episode after it (not the env at the first budget). The rule
    before (``on_budget="end"``) ends the episode there."""
    from cbfocus.planner.skills import SKILLS

    torch.set_num_threads(1)
    policy = FocusPolicy.fresh("tiny")
    runner = EpisodeRunner(_Hold(LocalStages(default_builder(policy.cfg.points_per_node), policy)),
                           RuleBasedDecomposer(), ReturnToStartConfig())
    env = make_env("CBF-CubeOutAndIn-v1", {"variation": {}, "on_budget": on_budget})
    try:
        rec = run_episode(runner, env, EVAL_SEED)
    finally:
        env.close()
    first, second = (SKILLS[s].step_budget for s in ("take_out_of_bin", "put_into_bin"))
    assert rec["score"] == 0.0
    if on_budget == "end":
        assert rec["ended"] == "sub-skill budget" and rec["steps"] == first
        # the one last look at the end: the planner too finds the first budget spent; the second never starts
        assert [(r["skill"], r["success"]) for r in rec["planner"]] == [("take_out_of_bin", False)]
        return
    assert rec["ended"] == "planner done"
    assert [(r["skill"], r["success"]) for r in rec["planner"]] == [("take_out_of_bin", False), ("put_into_bin", False)]
    assert all("step budget" in r["reason"] for r in rec["planner"])
    assert rec["planner"][1]["end_step"] - rec["planner"][1]["start_step"] >= second
    assert rec["steps"] >= first + second


def test_the_step_limit_is_the_scenes_own():
    """The loop reads each episode's limit from the scene (the sum of its sub-skills' budgets and
    the steps between them). ManiSkill keeps ``gym.make``'s time limit on its own wrapper, so
    ``env.spec.max_episode_steps`` is None, and a fixed fallback of 1,000 steps once cut the last
    sub-goal short in the three-skill scenes."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from cbfocus.planner.skills import SKILLS
    from cbfocus.sim.episodes import step_limit
    from cbfocus.sim.tasks.base import AFTER_LAST_SUB_SKILL, BETWEEN_SUB_SKILLS

    for env_id in ("CBF-SortByColor-v1", "CBF-ToolsUsage-v1", "CBF-ObstacleAvoidance-v1", "CBF-StackingGame-v1",
                   "CBF-PutIntoBin-v1"):
        env = make_env(env_id, {"obs_mode": "state"})
        try:
            for seed in range(3):
                env.reset(seed=seed)
                skills = env.unwrapped.episode_skills()
                want = (sum(SKILLS[s].step_budget for s in skills) + BETWEEN_SUB_SKILLS * (len(skills) - 1)
                        + AFTER_LAST_SUB_SKILL)
                assert step_limit(env) == want <= REGISTERED_ENVS[env_id].max_episode_steps
        finally:
            env.close()
    env = make_env("CBF-SortByColor-v1", {"obs_mode": "state"})
    try:
        env.reset(seed=0)
        assert step_limit(env) > 1000   # three sub-skills: more than the old fallback
    finally:
        env.close()


def test_the_last_of_three_sub_goals_gets_its_whole_budget():
    """SortByColor with the arm held still: every sub-goal spends its budget, and the third still
    runs its whole budget before the episode ends (the planner ends it, not the step limit)."""
    from cbfocus.planner.skills import SKILLS

    torch.set_num_threads(1)
    policy = FocusPolicy.fresh("tiny")
    runner = EpisodeRunner(_Hold(LocalStages(default_builder(policy.cfg.points_per_node), policy)),
                           RuleBasedDecomposer(), ReturnToStartConfig())
    env = make_env("CBF-SortByColor-v1", {"variation": {}})
    try:
        rec = run_episode(runner, env, EVAL_SEED)
    finally:
        env.close()
    assert rec["score"] == 0.0 and rec["ended"] == "planner done", rec["ended"]
    assert [r["skill"] for r in rec["planner"]] == [s for s, _ in rec["expected_plan"]]
    for r in rec["planner"]:
        assert not r["success"] and r["end_step"] - r["start_step"] >= SKILLS[r["skill"]].step_budget
    assert rec["episode_limit"] > rec["steps"] > 1000
