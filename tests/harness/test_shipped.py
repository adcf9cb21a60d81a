"""The shipped checkpoint through the running stack (every service its own uvicorn process, as
`make up` starts it): one composition episode of the benchmark, driven by the simulated robot
client and scored by the env's own predicates."""

import json

import httpx
import pytest

from clients import FocusClient
from harness.evaluate import EVAL_SEED_BASE
from harness.sim import run_episode
from services.common.settings import SHIPPED_CHECKPOINT, StackSettings
from services.launch import Stack
from tests.stack import PORT_VARS, free_ports


SWAPPED_SEED = EVAL_SEED_BASE + 4   # a ToolsUsage seed whose plan pulls the green cube back


def first_chunk_of(client, env_id: str, seed: int):
    from harness.sim import observation
    from cbfocus.sim.env import make_env

    env = make_env(env_id)
    try:
        obs, _ = env.reset(seed=seed)
        o = observation(env, obs)
        ep = client.new_episode(env.unwrapped.instruction, observation=o)
        return client.act(ep["episode_id"], 0, o, seed=0)
    finally:
        env.close()


def test_composition_episode_with_the_shipped_checkpoint(tmp_path, monkeypatch):
    shipped = json.loads((SHIPPED_CHECKPOINT / "config.json").read_text())
    for k, v in zip(PORT_VARS, map(str, free_ports(len(PORT_VARS)))):
        monkeypatch.setenv(k, v)
    monkeypatch.delenv("CBF_CHECKPOINT", raising=False)      # the default: the shipped checkpoint
    monkeypatch.delenv("CBF_POINTS_PER_NODE", raising=False)
    monkeypatch.delenv("CBF_RETURN_TO_START", raising=False)   # the default: the arm returns between sub-goals
    monkeypatch.delenv("CBF_RELEASE_AFTER_FAILURE", raising=False)   # and opens the hand after a failed one
    monkeypatch.setenv("CBF_PLANNER_MODE", "http")
    monkeypatch.setenv("CBF_TORCH_THREADS", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    st = Stack(StackSettings(), log=open(tmp_path / "stack.log", "w"))
    try:
        st.start()
        policy = httpx.get(st.s.url("policy") + "/metadata").json()
        with FocusClient(st.s.url("planner"), timeout=120) as c:
            meta = c.metadata()
            rec = run_episode(c, "CBF-CubeOutAndIn-v1", EVAL_SEED_BASE, sample_seed=EVAL_SEED_BASE)
            swapped = first_chunk_of(c, "CBF-ToolsUsage-v1", SWAPPED_SEED)
    finally:
        st.stop()
    # a sub-goal binding the green cube where the skill's demonstrations pulled the blue one: the
    # policy over HTTP is conditioned on the skill's training text, the binding reaches it as the focus
    assert swapped.sub_goal == "pull back the green cube with the red tool"
    assert swapped.policy_text == shipped["meta"]["skill_texts"]["pull_cube_with_tool"] \
        == "pull back the blue cube with the red tool"
    assert {n["name"] for n in swapped.focus} == {"gripper", "green cube", "red tool"}
    assert policy["fresh"] is False and policy["checkpoint_id"] == meta["checkpoint_id"] == shipped["checkpoint_id"]
    assert meta["mode"] == "http" and meta["conditioning"] == "skill text"
    # the planner's description of the policy is the policy service's, field for field
    assert {k: meta[k] for k in policy} == policy and policy["masks"] == "oracle" and meta["masks_warning"] == ""
    assert meta["skill_texts"] == shipped["meta"]["skill_texts"] and len(meta["skill_texts"]) == 13
    assert rec["plan"] == rec["expected_plan"] == [["take_out_of_bin", ["red cube", "bin"]],
                                                   ["put_into_bin", ["blue cube", "bin"]]]
    subs = rec["sub_skills"]
    assert set(subs) == {"take_out_of_bin", "put_into_bin"}
    assert rec["score"] == pytest.approx(sum(subs.values()) / len(subs))   # the paper's score: the env's predicates
    # the policy does the first sub-skill (49 of 50 seeds in results/, 47 of 50 in its single scene)
    assert subs["take_out_of_bin"], rec
    held = rec["first_held"]   # when each sub-skill's predicate first held, beside its value at the end
    assert set(held) == set(subs) and 0 < held["take_out_of_bin"] <= rec["steps"]
    assert all(h is not None for s, h in held.items() if subs[s])
    assert [r["skill"] for r in rec["planner"]][:1] == ["take_out_of_bin"] and rec["planner"][0]["success"]
    # the arm went back to where the episode began before the next sub-goal started (the default)
    assert meta["return_to_start"] is True and meta["release_after_failure"] is True and len(rec["planner"]) == 2
    assert rec["planner"][1]["start_step"] > rec["planner"][0]["end_step"]



def test_composition_episode_with_the_learned_segmenter(tmp_path, monkeypatch):
    """The same scene through the stack with CBF_SEGMENTER=learned (the shipped segmenter) and the
    policy the README names for it (trained on its masks): the plan is made from the objects it
    finds, every focused node from its masks (or node memory), and the episode is scored by the
    env's predicates."""
    from services.common.settings import SHIPPED_SEGMENTER

    policy = SHIPPED_CHECKPOINT.parent / "cbf-cpu-13skills-learned-masks"
    for k, v in zip(PORT_VARS, map(str, free_ports(len(PORT_VARS)))):
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("CBF_CHECKPOINT", str(policy))
    monkeypatch.delenv("CBF_POINTS_PER_NODE", raising=False)
    monkeypatch.delenv("CBF_SEGMENTER_CHECKPOINT", raising=False)   # the default: the shipped segmenter
    monkeypatch.setenv("CBF_SEGMENTER", "learned")
    monkeypatch.setenv("CBF_PLANNER_MODE", "embedded")
    monkeypatch.setenv("CBF_TORCH_THREADS", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert (SHIPPED_SEGMENTER / "segmenter.onnx").is_file()
    st = Stack(StackSettings(), log=open(tmp_path / "stack.log", "w"))
    events = []
    try:
        st.start_redis()
        st.start_service("planner")
        with FocusClient(st.s.url("planner"), timeout=120) as c:
            meta = c.metadata()
            rec = run_episode(c, "CBF-CubeOutAndIn-v1", EVAL_SEED_BASE, sample_seed=EVAL_SEED_BASE,
                              on_event=events.append)
    finally:
        st.stop()
    assert meta["segmenter"] == "learned" and meta["mode"] == "embedded"
    trained = json.loads((policy / "config.json").read_text())
    assert meta["checkpoint_id"] == trained["checkpoint_id"]
    assert meta["masks"] == f"learned {trained['meta']['segmenter']['weights']}" and meta["masks_warning"] == ""
    # its masks: those of the segmenter served here (weights, ONNX graph and config alike)
    from cbfocus.perception.learned import LearnedSegmenter
    assert trained["meta"]["segmenter"]["weights"] == LearnedSegmenter(SHIPPED_SEGMENTER).record()["weights"]
    # the learned segmenter found the scene's cubes and bin, and the plan is the scene's own
    assert rec["plan"] == rec["expected_plan"], rec["plan"]
    subs = rec["sub_skills"]
    assert rec["score"] == pytest.approx(sum(subs.values()) / len(subs))
    assert len(rec["planner"]) == 2 and rec["steps"] > 0
