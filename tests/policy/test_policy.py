import json
import stat

import numpy as np
import pytest
import torch

from cbfocus.config import preset
from cbfocus.graph.scene_graph import Edge, Node, Role, SceneGraph
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.policy import backends
from cbfocus.policy.backends import EXPORT_VERSION, OnnxBackend, TorchBackend, export_onnx, step_table
from cbfocus.policy.checkpoint import CheckpointError, build_net, load_checkpoint, save_checkpoint
from cbfocus.policy.diffusion import SAMPLERS, SchedulerCache
from cbfocus.policy.normalizer import PolicyNormalizer, RangeNormalizer
from cbfocus.policy.policy import FocusPolicy, PolicyInputError, smooth_joint_targets

ONNX_TOL = 1e-4  # max abs difference of actions, torch vs onnxruntime (same noise)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = preset("tiny")
    net = FocusPolicyNet(cfg).eval()
    rng = np.random.default_rng(0)
    norm = PolicyNormalizer.fit(rng.normal(size=(100, 9)), rng.uniform(-2, 3, size=(100, 8)))
    return cfg, net, norm


def graphs(cfg, rng, n=2, nodes=3):
    out = []
    for _ in range(n):
        ns = [Node("gripper", Role.GRIPPER, rng.normal(size=(cfg.points_per_node, 3)))]
        ns += [Node(f"obj{i}", Role.OBJECT if i else Role.TARGET, rng.normal(size=(cfg.points_per_node, 3)))
               for i in range(nodes - 1)]
        out.append(SceneGraph(ns, [Edge("gripper", "obj0", "grasping")], robot_state=rng.normal(size=9)))
    return out


def test_normalizer_fit_roundtrip():
    x = np.random.default_rng(0).uniform(-3, 5, size=(50, 4)).astype(np.float32)
    x[:, 2] = 1.5  # constant dim
    n = RangeNormalizer.fit(x)
    y = n.normalize(x)
    assert y[:, [0, 1, 3]].min() >= -1 - 1e-6 and y[:, [0, 1, 3]].max() <= 1 + 1e-6
    np.testing.assert_allclose(y[:, 2], 0.0)
    np.testing.assert_allclose(n.unnormalize(y), x, atol=1e-5)
    with pytest.raises(ValueError):
        RangeNormalizer.fit(np.full((3, 2), np.nan))


def test_checkpoint_roundtrip_and_errors(tmp_path, tiny):
    cfg, net, norm = tiny
    cid = save_checkpoint(tmp_path / "ck", net, cfg, norm, {"note": "x"})
    ck = load_checkpoint(tmp_path / "ck")
    assert ck.checkpoint_id == cid and ck.config == cfg and ck.meta["note"] == "x"
    np.testing.assert_array_equal(ck.normalizer.action.hi, norm.action.hi)
    net2 = build_net(ck)
    for (k, a), (_, b) in zip(net.state_dict().items(), net2.state_dict().items()):
        assert torch.equal(a, b), k
    # overwrite in place keeps a valid checkpoint
    save_checkpoint(tmp_path / "ck", net, cfg, norm)
    load_checkpoint(tmp_path / "ck")
    with pytest.raises(CheckpointError, match="not a folder"):
        load_checkpoint(tmp_path / "missing")
    doc = json.loads((tmp_path / "ck" / "config.json").read_text())
    doc["version"] = 99
    (tmp_path / "ck" / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(tmp_path / "ck")
    doc["version"] = 1
    assert doc["type"] == "scene_graph"               # the checkpoint names its policy type
    doc["type"] = "diffusion_policy"
    (tmp_path / "ck" / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="unknown policy type 'diffusion_policy'"):
        load_checkpoint(tmp_path / "ck")
    del doc["type"]                                   # one written before types were named: a scene-graph policy
    (tmp_path / "ck" / "config.json").write_text(json.dumps(doc))
    assert load_checkpoint(tmp_path / "ck").checkpoint_id == cid
    doc["policy"]["unet"]["down_dims"] = [48, 96]
    (tmp_path / "ck" / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="do not match"):
        build_net(load_checkpoint(tmp_path / "ck"))
    (tmp_path / "ck" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="cannot read weights"):
        load_checkpoint(tmp_path / "ck")
    (tmp_path / "ck" / "config.json").write_text("{")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(tmp_path / "ck")
    # never pickle: the weights file is safetensors (8-byte header length + JSON header)
    save_checkpoint(tmp_path / "ck2", net, cfg, norm)
    raw = (tmp_path / "ck2" / "model.safetensors").read_bytes()
    hlen = int.from_bytes(raw[:8], "little")
    json.loads(raw[8:8 + hlen])


def test_predict_shapes_history_and_settings(tiny, minilm, rng):
    cfg, net, norm = tiny
    pol = FocusPolicy(cfg, norm, TorchBackend(net), minilm)
    hist = graphs(cfg, rng)
    c = pol.predict(hist, "put the red cube into the bin", seed=1)
    assert c.actions.shape == (16, 8) and c.executable.shape == (8, 8)
    np.testing.assert_array_equal(c.executable, c.actions[1:9])
    assert (c.sampler, c.steps) == ("ddim", 1)
    # deterministic under a seed; clipped to the normalizer's range
    np.testing.assert_array_equal(pol.predict(hist, "put the red cube into the bin", seed=1).actions, c.actions)
    assert c.actions.min() >= norm.action.lo.min() - 1e-4 and c.actions.max() <= norm.action.hi.max() + 1e-4
    d = pol.predict(hist[:1], "put the red cube into the bin", sampler="ddpm", steps=5, seed=1)
    assert (d.sampler, d.steps) == ("ddpm", 5)
    f = pol.graph_features(hist)
    assert f.shape == (2, cfg.gat.out_dim)
    e = pol.predict_from_features(f, np.stack([g.robot_state for g in hist]), "put the red cube into the bin", seed=1)
    np.testing.assert_allclose(e.actions, c.actions, atol=1e-5)
    with pytest.raises(PolicyInputError, match="sampler"):
        pol.predict(hist, "x", sampler="euler")
    with pytest.raises(PolicyInputError, match="steps"):
        pol.predict(hist, "x", steps=1000)
    with pytest.raises(PolicyInputError, match="empty"):
        pol.predict([], "x")
    with pytest.raises(PolicyInputError, match="non-empty"):
        pol.predict(hist, "  ")
    with pytest.raises(PolicyInputError, match="at most"):
        pol.predict(graphs(cfg, rng, nodes=9), "x")
    with pytest.raises(PolicyInputError, match="NaN"):
        pol.predict_from_features(np.full_like(f, np.nan), np.zeros((2, 9)), "x")


def test_smoothing_keeps_the_course_of_the_joint_targets_and_drops_their_jitter():
    rng = np.random.default_rng(0)
    t = np.arange(16, dtype=np.float32)[:, None]
    course = 0.3 + 0.02 * t * np.linspace(-1, 1, 7, dtype=np.float32)[None]      # a straight move of 7 joints
    gripper = np.where(t < 8, 1.0, -1.0).astype(np.float32)                       # closes halfway: a step
    jitter = 0.01 * np.where(t % 2 == 0, 1.0, -1.0) * rng.uniform(0.5, 1.0, (16, 7))
    chunk = np.concatenate([course + jitter, gripper], 1).astype(np.float32)
    assert smooth_joint_targets(chunk, 1) is chunk
    out = smooth_joint_targets(chunk, 5)
    assert out.shape == chunk.shape and out.dtype == np.float32
    np.testing.assert_array_equal(out[:, -1], chunk[:, -1])                          # the gripper as predicted
    second = lambda x: np.abs(np.diff(x[:, :-1], 2, axis=0)).mean()  # noqa: E731
    assert second(out) < 0.2 * second(chunk)
    # away from the ends a straight course passes unchanged; only the jitter goes
    inner = slice(2, 14)
    assert np.abs(out[inner, :-1] - course[inner]).max() < 0.003             # the jitter: up to 0.01
    np.testing.assert_allclose(smooth_joint_targets(np.concatenate([course, gripper], 1), 5)[inner, :-1],
                               course[inner], atol=1e-6)
    np.testing.assert_array_equal(smooth_joint_targets(np.ones((16, 8), np.float32), 3), np.ones((16, 8)))


def test_the_served_chunk_is_the_sampled_one_smoothed(tiny, minilm, rng):
    cfg, net, norm = tiny
    hist = graphs(cfg, rng)
    raw = FocusPolicy(cfg, norm, TorchBackend(net), minilm).predict(hist, "put the red cube into the bin", seed=3)
    smooth_cfg = cfg.model_copy(update={"action_smoothing": 5})
    c = FocusPolicy(smooth_cfg, norm, TorchBackend(net), minilm).predict(hist, "put the red cube into the bin", seed=3)
    np.testing.assert_allclose(c.actions, smooth_joint_targets(raw.actions, 5), atol=1e-6)
    np.testing.assert_array_equal(c.executable, c.actions[1:9])
    assert not np.allclose(c.actions, raw.actions)
    with pytest.raises(ValueError, match="odd"):
        preset("tiny", action_smoothing=4)


def test_onnx_backend_matches_torch(tmp_path, tiny, minilm, rng):
    cfg, net, norm = tiny
    export_onnx(net, cfg, tmp_path / "onnx")
    pt = FocusPolicy(cfg, norm, TorchBackend(net), minilm)
    ox = FocusPolicy(cfg, norm, OnnxBackend(tmp_path / "onnx"), minilm)
    for nodes, n_hist in ((3, 2), (5, 1)):
        hist = graphs(cfg, rng, n=n_hist, nodes=nodes)
        np.testing.assert_allclose(ox.graph_features(hist), pt.graph_features(hist), atol=1e-5)
        for sampler in ("ddim", "ddpm"):
            a = pt.predict(hist, "stack the purple cube", sampler=sampler, steps=6, seed=3).actions
            b = ox.predict(hist, "stack the purple cube", sampler=sampler, steps=6, seed=3).actions
            assert np.abs(a - b).max() < ONNX_TOL


def test_a_low_rank_film_policy_exports_and_reloads(tmp_path, minilm, rng):
    """A policy whose FiLM layers read the condition through a shared low-rank map: its checkpoint
    rebuilds the same network, and ONNX serves what torch does (the export folds the factors)."""
    torch.manual_seed(1)
    cfg = preset("tiny")
    cfg = cfg.model_copy(update={"unet": cfg.unet.model_copy(update={"cond_rank": 24, "diffusion_step_embed_dim": 16})})
    net = FocusPolicyNet(cfg).eval()
    norm = PolicyNormalizer.fit(rng.normal(size=(100, 9)), rng.uniform(-2, 3, size=(100, 8)))
    save_checkpoint(tmp_path / "ck", net, cfg, norm, {"step": 1})
    ck = load_checkpoint(tmp_path / "ck")
    assert ck.config.unet.cond_rank == 24
    again = build_net(ck)
    export_onnx(again, ck.config, tmp_path / "onnx")
    pt = FocusPolicy(cfg, norm, TorchBackend(net), minilm)
    ox = FocusPolicy(ck.config, ck.normalizer, OnnxBackend(tmp_path / "onnx"), minilm)
    hist = graphs(cfg, rng)
    a = pt.predict(hist, "stack the purple cube", steps=3, seed=2).actions
    b = ox.predict(hist, "stack the purple cube", steps=3, seed=2).actions
    assert np.abs(a - b).max() < ONNX_TOL


def test_from_checkpoint_both_backends(tmp_path, monkeypatch, tiny, minilm, rng):
    cfg, net, norm = tiny
    monkeypatch.setenv("CBF_CACHE", str(tmp_path / "cache"))
    cid = save_checkpoint(tmp_path / "ck", net, cfg, norm)
    p1 = FocusPolicy.from_checkpoint(tmp_path / "ck", text_encoder=minilm)
    p2 = FocusPolicy.from_checkpoint(tmp_path / "ck", backend="onnx", text_encoder=minilm)
    assert (tmp_path / "cache" / "onnx" / cid / "denoiser.onnx").is_file()
    hist = graphs(cfg, rng)
    assert np.abs(p1.predict(hist, "go", seed=0).actions - p2.predict(hist, "go", seed=0).actions).max() < ONNX_TOL
    with pytest.raises(ValueError, match="backend"):
        FocusPolicy.from_checkpoint(tmp_path / "ck", backend="tensorrt", text_encoder=minilm)


def _snapshot(folder):
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, p.stat().st_size) for p in folder.rglob("*")}


def _chmod_tree(folder, write: bool):
    for p in [folder, *folder.rglob("*")]:
        mode = p.stat().st_mode
        p.chmod(mode | stat.S_IWUSR if write else mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def test_onnx_backend_loads_a_read_only_checkpoint(tmp_path, monkeypatch, tiny, minilm, rng):
    cfg, net, norm = tiny
    ck, cache = tmp_path / "ck", tmp_path / "cache"
    monkeypatch.setenv("CBF_CACHE", str(cache))
    cid = save_checkpoint(ck, net, cfg, norm)
    before = _snapshot(ck)
    _chmod_tree(ck, write=False)  # root ignores this: the snapshot is the real check
    try:
        ox = FocusPolicy.from_checkpoint(ck, backend="onnx", text_encoder=minilm)
        export = cache / "onnx" / cid
        stamped = _snapshot(export)
        FocusPolicy.from_checkpoint(ck, backend="onnx", text_encoder=minilm)  # the export is reused
    finally:
        _chmod_tree(ck, write=True)
    assert _snapshot(ck) == before
    assert _snapshot(export) == stamped
    assert (export / "checkpoint_id").read_text() == f"{cid} export-v{EXPORT_VERSION}"
    assert sorted(p.name for p in (cache / "onnx").iterdir()) == [cid]  # no temporary folder left
    pt = FocusPolicy.from_checkpoint(ck, text_encoder=minilm)
    hist = graphs(cfg, rng)
    assert np.abs(ox.predict(hist, "go", seed=0).actions - pt.predict(hist, "go", seed=0).actions).max() < ONNX_TOL


def test_an_export_inside_the_checkpoint_is_read_not_written(tmp_path, monkeypatch, tiny, minilm):
    cfg, net, norm = tiny
    ck, cache = tmp_path / "ck", tmp_path / "cache"
    monkeypatch.setenv("CBF_CACHE", str(cache))
    save_checkpoint(ck, net, cfg, norm)
    FocusPolicy.from_checkpoint(ck, backend="onnx", onnx_dir=str(ck / "onnx"), text_encoder=minilm)
    before = _snapshot(ck)
    FocusPolicy.from_checkpoint(ck, backend="onnx", text_encoder=minilm)
    assert _snapshot(ck) == before and not cache.exists()


def test_installing_an_export_keeps_a_current_one_and_replaces_a_stale_one(tmp_path):
    def folder(name, stamp):
        d = tmp_path / name
        d.mkdir()
        (d / backends.STAMP).write_text(stamp)
        return d

    target = folder("target", "cid export-v1")
    backends._install(folder("stale-new", "cid export-v2"), target, "cid export-v2")  # replaces a stale one
    assert (target / backends.STAMP).read_text() == "cid export-v2"
    backends._install(folder("late", "cid export-v2"), target, "cid export-v2")  # another process was first
    assert (target / backends.STAMP).read_text() == "cid export-v2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["late", "target"]  # the caller removes its own
    mine = tmp_path / "mine"  # a folder that is not an export is never replaced
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="not an ONNX export"):
        backends._install(tmp_path / "late", mine, "cid export-v2")
    assert (mine / "notes.txt").read_text() == "keep"


def test_onnx_export_follows_the_checkpoint_weights(tmp_path, tiny, minilm, rng):
    cfg, net, norm = tiny
    save_checkpoint(tmp_path / "ck", net, cfg, norm)
    ox_dir = str(tmp_path / "ox")
    FocusPolicy.from_checkpoint(tmp_path / "ck", backend="onnx", onnx_dir=ox_dir, text_encoder=minilm)
    torch.manual_seed(5)
    other = FocusPolicyNet(cfg).eval()
    save_checkpoint(tmp_path / "ck", other, cfg, norm)
    ox = FocusPolicy.from_checkpoint(tmp_path / "ck", backend="onnx", onnx_dir=ox_dir, text_encoder=minilm)
    pt = FocusPolicy.from_checkpoint(tmp_path / "ck", text_encoder=minilm)
    hist = graphs(cfg, rng)
    assert np.abs(ox.predict(hist, "go", seed=0).actions - pt.predict(hist, "go", seed=0).actions).max() < ONNX_TOL


def test_feature_cache_encodes_each_frame_once(tiny, minilm, rng):
    cfg, net, norm = tiny

    class Counting(TorchBackend):
        graphs = 0

        def encode_graphs(self, points, *a):
            Counting.graphs += len(points)
            return super().encode_graphs(points, *a)

    pol = FocusPolicy(cfg, norm, Counting(net), minilm)
    g = graphs(cfg, rng, n=3)
    first = pol.graph_features(g[:2])
    again = pol.graph_features(g[1:3])          # closed loop: the previous frame comes back
    assert Counting.graphs == 3
    np.testing.assert_array_equal(again[0], first[1])
    off = FocusPolicy(cfg, norm, Counting(net), minilm, feature_cache=0)
    np.testing.assert_allclose(off.graph_features(g[1:3]), again, atol=1e-6)
    assert Counting.graphs == 5


@pytest.mark.parametrize("sampler", SAMPLERS)
@pytest.mark.parametrize("steps", [1, 2, 8, 100])
def test_sampling_starts_at_the_last_training_timestep(tiny, sampler, steps):
    cfg, net, _ = tiny
    n_train = cfg.diffusion.num_train_timesteps
    ts = SchedulerCache(cfg.diffusion).get(sampler, steps).timesteps.tolist()
    assert len(ts) == steps and ts[0] == n_train - 1
    assert all(a > b for a, b in zip(ts, ts[1:])) and ts[-1] >= 0


def test_step_film_table_covers_every_timestep_the_samplers_use(tiny):
    cfg, net, _ = tiny
    table = step_table(net)
    cache = SchedulerCache(cfg.diffusion)
    used = set()
    for s in SAMPLERS:
        for k in range(1, cfg.diffusion.num_train_timesteps + 1):
            ts = cache.get(s, k).timesteps.tolist()
            assert len(ts) == k and ts[0] == cfg.diffusion.num_train_timesteps - 1, (s, k, ts)
            assert all(a > b for a, b in zip(ts, ts[1:])), (s, k, ts)
            used.update(ts)
    assert min(used) >= 0 and max(used) < len(table) == cfg.diffusion.num_train_timesteps
    ts = torch.tensor(sorted(used))
    with torch.no_grad():
        assert (table[ts] - net.unet.step_film(ts)).abs().max() < 1e-5


@pytest.mark.parametrize("gat", [{"encoder": "concat"}, {"relations": False}], ids=["no-gnn", "no-edges"])
def test_the_graph_encoder_ablations_export_and_reload(tmp_path, minilm, rng, gat):
    """The paper's ablations of the graph encoder are checkpoints like any other: the config
    rebuilds the network, and ONNX serves what torch does."""
    torch.manual_seed(2)
    cfg = preset("tiny")
    cfg = cfg.model_copy(update={"gat": type(cfg.gat).model_validate({**cfg.gat.model_dump(), **gat})})
    net = FocusPolicyNet(cfg).eval()
    norm = PolicyNormalizer.fit(rng.normal(size=(100, 9)), rng.uniform(-2, 3, size=(100, 8)))
    save_checkpoint(tmp_path / "ck", net, cfg, norm, {"step": 1})
    ck = load_checkpoint(tmp_path / "ck")
    assert ck.config.gat == cfg.gat
    export_onnx(build_net(ck), ck.config, tmp_path / "onnx")
    pt = FocusPolicy(cfg, norm, TorchBackend(net), minilm)
    ox = FocusPolicy(ck.config, ck.normalizer, OnnxBackend(tmp_path / "onnx"), minilm)
    for nodes in (3, 5):
        hist = graphs(cfg, rng, nodes=nodes)
        np.testing.assert_allclose(ox.graph_features(hist), pt.graph_features(hist), atol=1e-5)
        a = pt.predict(hist, "stack the purple cube", steps=3, seed=2).actions
        b = ox.predict(hist, "stack the purple cube", steps=3, seed=2).actions
        assert np.abs(a - b).max() < ONNX_TOL
