import csv
import json

import numpy as np
import pytest
import torch

from cbfocus.config import TrainConfig
from cbfocus.graph.scene_graph import ROLES, Edge, Node, SceneGraph
from cbfocus.graph.tensors import edges_from_bits
from cbfocus.models.policy_net import longer_history
from cbfocus.policy.checkpoint import CheckpointError, load_checkpoint
from cbfocus.policy.policy import FocusPolicy
from cbfocus.relations.vocab import RELATIONS
from cbfocus.training.synthetic import make_dataset, task_config
from cbfocus.training.trainer import Trainer


def test_resume_gives_the_same_weights(tmp_path, minilm):
    cfg = task_config()
    store = make_dataset(str(tmp_path / "data"), 4, True, cfg)
    tc = TrainConfig(num_steps=6, batch_size=8, warmup_steps=2, checkpoint_every=3, log_every=1)
    full = Trainer(store, cfg, tc, tmp_path / "full", minilm, progress=False)
    full.train()
    half = Trainer(store, cfg, tc.model_copy(update={"num_steps": 3}), tmp_path / "resumed", minilm, progress=False)
    half.train()
    resumed = Trainer(store, cfg, tc, tmp_path / "resumed", minilm, progress=False)
    resumed.train(resume=True)
    assert resumed.step == 6
    for (k, a), (_, b) in zip(full.net.state_dict().items(), resumed.net.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-6), k
    rows = list(csv.DictReader(open(tmp_path / "resumed" / "loss.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert (tmp_path / "full" / "loss.png").stat().st_size > 1000
    ck = load_checkpoint(tmp_path / "full" / "checkpoint")
    assert ck.meta["step"] == 6 and ck.meta["texts"]
    # normalizer fitted from the data, not hard-coded
    data = store.load()
    np.testing.assert_allclose(ck.normalizer.action.lo, data["action"].min(0))
    np.testing.assert_allclose(ck.normalizer.state.hi, data["state"].max(0))


def test_stop_at_a_step_of_the_schedule(tmp_path, minilm):
    """``stop_at`` saves the state and policy at that step of the full schedule; the same run
    resumed from there ends with the weights of one that never stopped."""
    cfg = task_config()
    store = make_dataset(str(tmp_path / "data"), 4, True, cfg)
    tc = TrainConfig(num_steps=6, batch_size=8, warmup_steps=2, checkpoint_every=100, log_every=1)
    full = Trainer(store, cfg, tc, tmp_path / "full", minilm, progress=False)
    full.train()
    stopped = Trainer(store, cfg, tc, tmp_path / "stopped", minilm, progress=False)
    stopped.train(stop_at=4)
    assert stopped.step == 4 and load_checkpoint(tmp_path / "stopped" / "checkpoint").meta["step"] == 4
    resumed = Trainer(store, cfg, tc, tmp_path / "stopped", minilm, progress=False)
    resumed.train()
    assert resumed.step == 6
    for (k, a), (_, b) in zip(full.net.state_dict().items(), resumed.net.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6, msg=k)


def _starts_with(trainer: Trainer, weights: dict) -> None:
    for k, v in trainer.net.state_dict().items():
        torch.testing.assert_close(v, weights[k], rtol=0, atol=0, msg=k)


def test_init_from_a_checkpoint(tmp_path, minilm):
    """``init_from`` starts the weights from a policy checkpoint (fine-tuning): before the first
    step the network is that policy; the normalizer is fitted on the new store; a store with
    another count of points per node is taken, a longer history at the same spacing grows from
    the shorter one's weights; a checkpoint of another architecture is refused, naming what
    differs."""
    cfg = task_config()
    store = make_dataset(str(tmp_path / "data"), 4, True, cfg)
    tc = TrainConfig(num_steps=3, batch_size=8, warmup_steps=1, checkpoint_every=100, log_every=1)
    base = Trainer(store, cfg, tc, tmp_path / "base", minilm, progress=False)
    path = base.train()
    src = load_checkpoint(path)
    other = make_dataset(str(tmp_path / "other"), 3, True, cfg, seed=7)
    tuned = Trainer(other, cfg, tc, tmp_path / "tuned", minilm, progress=False, init_from=path)
    _starts_with(tuned, src.state_dict)
    tuned.train()
    ck = load_checkpoint(tmp_path / "tuned" / "checkpoint")
    assert ck.meta["init_from"]["checkpoint_id"] == src.checkpoint_id and ck.meta["init_from"]["step"] == 3
    np.testing.assert_allclose(ck.normalizer.action.lo, other.load()["action"].min(0))
    # the points per node shape no weight: a store with another count fine-tunes the same network
    denser = cfg.model_copy(update={"points_per_node": 2 * cfg.points_per_node})
    dense_store = make_dataset(str(tmp_path / "dense"), 3, True, denser, seed=7)
    dense = Trainer(dense_store, denser, tc, tmp_path / "dense-tuned", minilm, progress=False, init_from=path)
    _starts_with(dense, src.state_dict)
    dense.train()
    tuned_dense = load_checkpoint(tmp_path / "dense-tuned" / "checkpoint")
    assert tuned_dense.config.points_per_node == 2 * cfg.points_per_node
    assert tuned_dense.meta["init_from"]["checkpoint_id"] == src.checkpoint_id
    # a longer history at the same spacing starts from the shorter one's weights, grown
    longer = task_config(n_obs_steps=cfg.n_obs_steps + 1)
    grown = Trainer(other, longer, tc, tmp_path / "longer", minilm, progress=False, init_from=path)
    _starts_with(grown, longer_history(src.state_dict, src.config, longer))
    grown.train()
    assert load_checkpoint(tmp_path / "longer" / "checkpoint").config.n_obs_steps == cfg.n_obs_steps + 1
    with pytest.raises(ValueError, match="same spacing"):
        Trainer(other, task_config(n_obs_steps=cfg.n_obs_steps + 1, obs_stride=2 * cfg.obs_stride), tc,
                tmp_path / "spaced", minilm, progress=False, init_from=path)
    wider = cfg.model_copy(update={"unet": cfg.unet.model_copy(update={"diffusion_step_embed_dim": 16})})
    with pytest.raises(ValueError, match="unet"):
        Trainer(store, wider, tc, tmp_path / "bad", minilm, progress=False, init_from=path)


def _stored_graph(data: dict, i: int) -> SceneGraph:
    """Frame ``i`` of a loaded store as the scene graph serving would hand the policy."""
    present = np.flatnonzero(data["node_mask"][i])
    names = [f"n{k}" for k in present]
    nodes = [Node(n, ROLES[int(data["roles"][i, k])], data["points"][i, k]) for n, k in zip(names, present)]
    on = edges_from_bits(data["edge_bits"][i])[np.ix_(present, present)]
    edges = [Edge(names[s], names[d], RELATIONS[r]) for s, d, r in zip(*np.nonzero(on))]
    return SceneGraph(nodes, edges, robot_state=data["state"][i])


def test_a_frozen_encoder_trains_the_denoiser_on_the_served_features(tmp_path, minilm):
    """``freeze_encoder``: the graph feature of each stored frame is the one the served policy
    computes for that frame's graph, with either backend (train as you serve); the encoder and
    the state normalizer stay the checkpoint's while the U-Net and text projection learn; a
    saved state is refused, before any work, by a run made the other way."""
    cfg = task_config()
    store = make_dataset(str(tmp_path / "data"), 4, True, cfg)
    tc = TrainConfig(num_steps=3, batch_size=8, warmup_steps=1, checkpoint_every=100, log_every=1)
    path = Trainer(store, cfg, tc, tmp_path / "base", minilm, progress=False).train()
    src = load_checkpoint(path)
    other = make_dataset(str(tmp_path / "other"), 3, True, cfg, seed=7)
    with pytest.raises(ValueError, match="init_from"):
        Trainer(other, cfg, tc, tmp_path / "bad", minilm, progress=False, freeze_encoder=True)
    tuned = Trainer(other, cfg, tc, tmp_path / "tuned", minilm, progress=False, init_from=path, freeze_encoder=True)
    served = [FocusPolicy.from_checkpoint(path, text_encoder=minilm),
              FocusPolicy.from_checkpoint(path, "onnx", str(tmp_path / "onnx"), text_encoder=minilm)]
    data = other.load()
    observed = np.flatnonzero(data["observed"])
    assert len(observed) > 10 and "points" not in tuned.sampler.data
    for i in observed[:: max(1, len(observed) // 12)]:
        for policy in served:
            feature, _ = policy.graph_feature(_stored_graph(data, i))
            np.testing.assert_allclose(tuned.sampler.data["feature"][i], feature, rtol=1e-4, atol=1e-5)
    tuned.train()
    ck = load_checkpoint(tmp_path / "tuned" / "checkpoint")
    assert ck.meta["init_from"]["frozen_encoder"] is True
    encoder = ("node_encoder.", "gat.")
    moved = [k for k, v in ck.state_dict.items() if not torch.equal(v, src.state_dict[k])]
    assert moved and all(not k.startswith(encoder) for k in moved)
    assert any(k.startswith("unet.") for k in moved) and any(k.startswith("text_proj.") for k in moved)
    np.testing.assert_array_equal(ck.normalizer.state.lo, src.normalizer.state.lo)   # what the encoder reads
    np.testing.assert_allclose(ck.normalizer.action.hi, other.load()["action"].max(0))   # fitted on `other`
    with pytest.raises(ValueError, match=f"graph encoder of policy {src.checkpoint_id} frozen.*end to end"):
        Trainer(other, cfg, tc.model_copy(update={"num_steps": 5}), tmp_path / "tuned", minilm, progress=False,
                init_from=path)
    with pytest.raises(ValueError, match=f"end to end.*graph encoder of policy {src.checkpoint_id} frozen"):
        Trainer(other, cfg, tc, tmp_path / "base", minilm, progress=False, init_from=path, freeze_encoder=True)


def test_balanced_skills_and_the_served_timesteps(tmp_path, minilm):
    """``balance_skills`` draws every skill text about equally often, whatever its share of the
    frames; ``min_timestep`` keeps the drawn timesteps at the served end of the schedule."""
    cfg = task_config()
    store = make_dataset(str(tmp_path / "data"), 8, True, cfg)
    draws = {}
    for balance in (False, True):
        tc = TrainConfig(num_steps=2, batch_size=4096, warmup_steps=1, min_timestep=95, balance_skills=balance)
        tr = Trainer(store, cfg, tc, tmp_path / f"run{balance}", minilm, progress=False)
        picks, noise, t = tr.draw(np.random.default_rng(0), torch.Generator().manual_seed(0))
        assert noise.shape == (4096, cfg.horizon, cfg.action_dim)
        assert int(t.min()) == 95 and int(t.max()) == tr.noise_sched.config.num_train_timesteps - 1
        text = np.asarray(store.load()["text_id"])[tr.sampler.indices[picks, 0]]
        draws[balance] = np.bincount(text) / len(text)
        frames = np.bincount(np.asarray(store.load()["text_id"])[tr.sampler.indices[:, 0]])
    assert len(frames) >= 2 and frames.min() != frames.max()          # the texts' shares differ
    np.testing.assert_allclose(draws[False], frames / frames.sum(), atol=0.03)
    np.testing.assert_allclose(draws[True], 1 / len(frames), atol=0.03)
    with pytest.raises(ValueError, match="min_timestep"):
        Trainer(store, cfg, TrainConfig(num_steps=1, batch_size=4, min_timestep=100), tmp_path / "bad", minilm,
                progress=False)


def test_relative_actions_train_as_they_serve(tmp_path, minilm):
    """Relative actions: the loss fits each chunk's arm targets as offsets from its newest observed
    frame's joints, and a served policy that samples those normalized offsets adds the current
    joints back, giving the demonstrated absolute chunk; the gripper stays absolute."""
    cfg = task_config(action_space="relative")
    store = make_dataset(str(tmp_path / "data"), 4, True, cfg)
    tr = Trainer(store, cfg, TrainConfig(num_steps=2, batch_size=8, warmup_steps=1, log_every=1), tmp_path / "run",
                 minilm, progress=False)
    tr.train()
    raw = store.load()
    policy = FocusPolicy.from_checkpoint(tmp_path / "run" / "checkpoint")
    assert policy.cfg.action_space == "relative"
    np.testing.assert_array_equal(policy.normalizer.action.lo, tr.normalizer.action.lo)
    rows = np.arange(0, len(tr.sampler), 5)
    target = tr.normalizer.action.normalize(tr.sampler.chunks(rows))     # what the loss fits
    J = cfg.action_dim - 1
    absolute = raw["action"][tr.sampler.indices[rows]]
    newest = raw["state"][tr.sampler.obs_indices[rows, -1]]
    np.testing.assert_allclose(tr.sampler.chunks(rows)[..., :J], absolute[..., :J] - newest[:, None, :J], atol=1e-6)
    np.testing.assert_array_equal(tr.sampler.chunks(rows)[..., J:], absolute[..., J:])
    for r, y, want in zip(rows, target, absolute):
        policy.sample = lambda cache, sched, gen=None, noise=None, y=y: torch.from_numpy(y[None])
        obs = tr.sampler.obs_indices[r]
        chunk = policy.predict_from_features(np.zeros((len(obs), cfg.gat.out_dim), np.float32), raw["state"][obs], "t")
        np.testing.assert_allclose(chunk.actions, want, atol=1e-5)
    # an absolute policy's chunk does not move with the joints; a relative one's does, by as much
    shifted = raw["state"][tr.sampler.obs_indices[rows[0]]] + np.r_[np.full(J, 0.1), np.zeros(cfg.state_dim - J)]
    policy.sample = lambda cache, sched, gen=None, noise=None: torch.from_numpy(target[0][None])
    moved = policy.predict_from_features(np.zeros((cfg.n_obs_steps, cfg.gat.out_dim), np.float32), shifted, "t")
    np.testing.assert_allclose(moved.actions[:, :J], absolute[0][:, :J] + 0.1, atol=1e-5)


def test_a_per_skill_action_space_trains_as_it_serves(tmp_path, minilm):
    """``absolute_skills``: those skills' chunks stay absolute joint targets, with a normalizer of
    their own, and the others' are offsets from the newest frame's joints; served by the sub-goal
    text, each chunk comes back as the demonstrated absolute one."""
    cfg = task_config(action_space="relative", absolute_skills=["reach_red"])
    store = make_dataset(str(tmp_path / "data"), 6, True, cfg, skill_per_target=True)
    tr = Trainer(store, cfg, TrainConfig(num_steps=2, batch_size=8, warmup_steps=1, log_every=1), tmp_path / "run",
                 minilm, progress=False)
    tr.train()
    raw, texts = store.load(), store.texts
    policy = FocusPolicy.from_checkpoint(tmp_path / "run" / "checkpoint")
    assert policy.absolute_texts == {store.skill_texts()["reach_red"]} and len(store.skill_texts()) == 2
    rows = np.arange(len(tr.sampler))
    kept = tr.sampler.absolute_rows(rows)
    assert kept.any() and not kept.all()
    demo = raw["action"][tr.sampler.indices[rows]]
    chunks = tr.sampler.chunks(rows)
    J = cfg.action_dim - 1
    newest = raw["state"][tr.sampler.obs_indices[rows, -1]]
    np.testing.assert_array_equal(chunks[kept], demo[kept])
    np.testing.assert_allclose(chunks[~kept][..., :J], (demo[..., :J] - newest[:, None, :J])[~kept], atol=1e-6)
    # each space's normalizer is fitted on its own chunks, and travels in the checkpoint
    np.testing.assert_allclose(policy.normalizer.absolute.lo, chunks[kept].reshape(-1, cfg.action_dim).min(0))
    np.testing.assert_allclose(policy.normalizer.action.hi, chunks[~kept].reshape(-1, cfg.action_dim).max(0))
    target = tr.normalizer.normalize_chunks(chunks, kept)     # what the loss fits
    assert not np.allclose(target[kept], tr.normalizer.action.normalize(chunks[kept]))
    for r in list(np.flatnonzero(kept)[::7]) + list(np.flatnonzero(~kept)[::7]):
        policy.sample = lambda cache, sched, gen=None, noise=None, y=target[r]: torch.from_numpy(y[None])
        obs = tr.sampler.obs_indices[r]
        text = texts[int(raw["text_id"][tr.sampler.indices[r, 0]])]
        chunk = policy.predict_from_features(np.zeros((len(obs), cfg.gat.out_dim), np.float32), raw["state"][obs], text)
        np.testing.assert_allclose(chunk.actions, demo[r], atol=1e-5)
    with pytest.raises(ValueError, match="reach_green"):    # a skill the store has no text of
        Trainer(store, task_config(action_space="relative", absolute_skills=["reach_green"]),
                TrainConfig(num_steps=1, batch_size=4), tmp_path / "bad", minilm, progress=False)
    with pytest.raises(ValueError, match="relative"):       # an absolute space has nothing to keep absolute
        task_config(absolute_skills=["reach_red"])
    assert task_config(action_space="relative", absolute_skills=["reach_red", "reach_blue"]).absolute_skills \
        == ("reach_blue", "reach_red")                      # a set: one order
    shared = make_dataset(str(tmp_path / "data"), 3, True, cfg, seed=1)   # the skill "reach", the others' texts
    with pytest.raises(ValueError, match=r"skills \['reach'\] carry the text"):
        Trainer(shared, cfg, TrainConfig(num_steps=1, batch_size=4), tmp_path / "shared", minilm, progress=False)
    doc = json.loads((tmp_path / "run" / "checkpoint" / "config.json").read_text())
    doc["policy"]["absolute_skills"] = []
    (tmp_path / "run" / "checkpoint" / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="absolute"):  # a normalizer the config does not name
        load_checkpoint(tmp_path / "run" / "checkpoint")


def test_a_resumed_run_keeps_its_targets_and_draws(tmp_path, minilm):
    """A training state goes on only with the action space, FiLM conditioning, timesteps and skill
    balance it was trained with: another would resume weights that learned other targets or draws
    (or do not fit the network)."""
    cfg = task_config()
    store = make_dataset(str(tmp_path / "data"), 3, True, cfg)
    tc = TrainConfig(num_steps=2, batch_size=4, warmup_steps=1, log_every=1)
    Trainer(store, cfg, tc, tmp_path / "run", minilm, progress=False).train()
    for other_cfg, other_tc, what in ((task_config(action_space="relative"), tc, "action_space"),
                                      (task_config(action_space="relative", absolute_skills=["reach"]), tc,
                                       "absolute_skills"),
                                      (cfg, tc.model_copy(update={"min_timestep": 50}), "min_timestep"),
                                      (cfg, tc.model_copy(update={"balance_skills": True}), "balance_skills"),
                                      (cfg.model_copy(update={"unet": cfg.unet.model_copy(update={"cond_rank": 8})}),
                                       tc, "cond_rank")):
        with pytest.raises(ValueError, match=what):
            Trainer(store, other_cfg, other_tc, tmp_path / "run", minilm, progress=False)
    Trainer(store, cfg, tc, tmp_path / "run", minilm, progress=False)          # the same recipe goes on
    Trainer(store, task_config(action_space="relative"), tc, tmp_path / "run", minilm, progress=False, fresh=True)
