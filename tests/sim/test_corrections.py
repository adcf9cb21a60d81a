"""The expert-correction recorder on one real episode: the policy's chunks through the library's
loop, then the scripted expert from the live state; the episode converts through the data set's
focus path, and no training sequence's current frame lies before the hand-over."""

import json

import numpy as np
import torch

from cbfocus.config import ReturnToStartConfig
from cbfocus.planner.decompose import RuleBasedDecomposer
from cbfocus.policy.policy import FocusPolicy
from cbfocus.runner import EpisodeRunner, LocalStages
from cbfocus.sim.convert import convert_demos, default_builder, recorded_states
from cbfocus.sim.corrections import CORRECTION_SEED_BASE, StateRecorder, TrajectoryWriter, correction_episode
from cbfocus.sim.env import make_env
from cbfocus.sim.registry import TRAINING
from cbfocus.training.dataset import EpisodeStore, SequenceSampler

SKILL = "take_out_of_bin"


class _Drift:
    """The policy's stages, its chunk's arm targets nudged off the current joints: a learner
    that wanders, so that the expert has something to correct."""

    def __init__(self, base) -> None:
        self.base = base
        self.calls = 0

    def __getattr__(self, name: str):
        return getattr(self.base, name)

    def predict(self, features, states, text, options):
        self.calls += 1
        self.base.predict(features, states, text, options)   # the policy really runs on the focused graph
        n = self.base.info().n_action_steps
        arm = np.asarray(states[-1][:7], np.float32) + np.linspace(0.0, 0.05, 7, dtype=np.float32)
        return np.repeat(np.r_[arm, 1.0][None], n, 0).astype(np.float32)   # the gripper action 1: open


def test_a_correction_episode_records_converts_and_trains_from_the_handover(tmp_path):
    torch.set_num_threads(1)
    policy = FocusPolicy.fresh("tiny")
    stages = _Drift(LocalStages(default_builder(policy.cfg.points_per_node), policy))
    runner = EpisodeRunner(stages, RuleBasedDecomposer(), ReturnToStartConfig(enabled=False))
    env_id = TRAINING[SKILL]
    env = StateRecorder(make_env(env_id, {"control_mode": "pd_joint_pos"}))
    seed = CORRECTION_SEED_BASE
    try:
        res = correction_episode(env, runner, SKILL, seed, chunks=3)
        assert res == {"outcome": "kept", "handover": 3 * policy.cfg.n_action_steps}, res
        assert stages.calls == 3
        assert bool(env.unwrapped.sub_skill_success()[SKILL][0])
        writer = TrajectoryWriter(tmp_path / "corr", env_id, SKILL, "test", 0)
        (tmp_path / "corr").mkdir()
        writer.add(seed, env.actions, env.states, res["handover"], True, {"handover_chunks": 3})
        actions = np.stack(env.actions)
    finally:
        env.close()
    h = res["handover"]
    doc = json.loads(writer.h5.with_suffix(".json").read_text())
    assert doc["episodes"][0]["handover_step"] == h and doc["episodes"][0]["episode_seed"] == seed
    rec_actions, states = recorded_states(writer.h5, 0)
    np.testing.assert_array_equal(rec_actions, actions)
    assert len(states) == len(actions) + 1
    # the learner's drift is what the recording holds before the hand-over: each chunk's targets
    # are the joints it was asked at, nudged; the expert's plan follows
    (robot,) = states[0]["articulations"]
    drift = np.linspace(0.0, 0.05, 7, dtype=np.float32)
    for step in (0, policy.cfg.n_action_steps):
        qpos = np.asarray(states[step]["articulations"][robot][13:20], np.float32).reshape(-1)
        np.testing.assert_allclose(actions[step, :7], qpos + drift, atol=1e-5)
    assert not np.allclose(actions[h + 1:, :7], actions[h - 1, :7])

    stats = convert_demos(tmp_path / "corr", tmp_path / "s.zarr", SKILL, points_per_node=policy.cfg.points_per_node,
                          frame_stride=4)
    assert stats["converted"] == 1, stats
    store = EpisodeStore(tmp_path / "s.zarr")
    ep = store.episodes[0]
    assert ep["first_target"] == h and ep["seed"] == seed
    data = store.load()
    np.testing.assert_array_equal(data["action"], actions)   # restored whole: the policy's frames are history
    assert not data["target"][:h].any() and data["target"][h:].all()
    cfg = policy.cfg
    seqs = SequenceSampler.for_policy(data, store.episode_ends, cfg)
    current = seqs.indices[:, cfg.n_obs_steps - 1]
    assert current.min() == h                      # the first chunk executes the expert's first action
    assert (seqs.obs_indices.min(axis=1) < h).any()   # having seen the policy's frames before it
    # a demonstration's store has no target field: every chunk of it trains, as before
    plain = {k: v for k, v in data.items() if k != "target"}
    assert SequenceSampler.for_policy(plain, store.episode_ends, cfg).indices[:, cfg.n_obs_steps - 1].min() == 0
