"""Two checkpoints of one policy mixed in weight space: the ends give the parents back, a point
between is the weights' mix, and checkpoints that are not a policy and its fine-tune are refused
without touching the output folder."""

import json

import numpy as np
import pytest
import torch

from cbfocus.config import preset
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.policy.checkpoint import build_net, load_checkpoint, save_checkpoint
from cbfocus.policy.normalizer import PolicyNormalizer
from cbfocus.training.interpolate import interpolate, main, merge_manifests


def _ckpt(path, seed, start=None, norm=None, texts=None, cfg=None):
    torch.manual_seed(seed)
    cfg = cfg or preset("tiny")
    rng = np.random.default_rng(0)
    norm = norm or PolicyNormalizer.fit(rng.normal(size=(50, 9)), rng.uniform(-1, 1, size=(50, 8)))
    meta = {"skill_texts": texts or {"put_into_bin": "put it in"},
            **({"init_from": {"checkpoint_id": start.checkpoint_id}} if start else {})}
    save_checkpoint(path, FocusPolicyNet(cfg).eval(), cfg, norm, meta, weights_dtype=torch.float16)
    return load_checkpoint(path)


def _pair(tmp_path):
    a = _ckpt(tmp_path / "a", 0)
    return a, _ckpt(tmp_path / "b", 1, start=a)


def test_the_ends_give_the_parents_back_and_between_is_the_mix(tmp_path):
    a, b = _pair(tmp_path)
    (tmp_path / "a" / "dataset.json").write_text(json.dumps({"seeds": {"s": [0, 1]}, "store_seeds": {"s": [0, 1]}}))
    (tmp_path / "b" / "dataset.json").write_text(json.dumps({"seeds": {"s": [1, 30000]}, "frame_stride": 4}))
    for alpha, want in ((0.0, a), (1.0, b)):
        mixed = load_checkpoint(interpolate(tmp_path / "a", tmp_path / "b", alpha, tmp_path / f"m{alpha}"))
        for k, w in want.state_dict.items():
            torch.testing.assert_close(mixed.state_dict[k], w, rtol=0, atol=0)
    quarter = load_checkpoint(interpolate(tmp_path / "a", tmp_path / "b", 0.25, tmp_path / "quarter"))
    mixed = [k for k, w in a.state_dict.items() if w.is_floating_point() and not torch.equal(w, b.state_dict[k])]
    assert len(mixed) > 10
    for k in mixed:
        torch.testing.assert_close(quarter.state_dict[k],
                                   (0.75 * a.state_dict[k] + 0.25 * b.state_dict[k]).half().float())
    info = quarter.meta["interpolated"]
    assert (info["start"], info["fine_tuned"], info["alpha"]) == (a.checkpoint_id, b.checkpoint_id, 0.25)
    assert quarter.meta["skill_texts"] == {"put_into_bin": "put it in"}
    build_net(quarter)   # loads as one network
    # an evaluation of the mix keeps clear of both parents' demonstration seeds
    manifest = json.loads((tmp_path / "quarter" / "dataset.json").read_text())
    assert manifest["seeds"] == {"s": [0, 1, 30000]} and manifest["store_seeds"] == {"s": [0, 1]}
    assert manifest["parents"][b.checkpoint_id]["frame_stride"] == 4
    card = (tmp_path / "quarter" / "MODEL_CARD.md").read_text()
    assert f"Policy `{a.checkpoint_id}` and its fine-tune `{b.checkpoint_id}`" in card and "Not evaluated yet" in card
    assert "0.75 × the first plus 0.25 × the second" in card


def test_what_is_not_a_policy_and_its_fine_tune_is_refused_and_out_stays_as_it_was(tmp_path, capsys):
    a, b = _pair(tmp_path)
    rng = np.random.default_rng(1)
    _ckpt(tmp_path / "other-norm", 1, a, norm=PolicyNormalizer.fit(rng.normal(size=(50, 9)), rng.normal(size=(50, 8))))
    _ckpt(tmp_path / "other-texts", 1, a, texts={"put_into_bin": "something else"})
    tiny = preset("tiny")
    _ckpt(tmp_path / "other-config", 1, a, cfg=tiny.model_copy(update={"n_action_steps": tiny.n_action_steps - 1}))
    _ckpt(tmp_path / "unrelated", 1)
    interpolate(tmp_path / "a", tmp_path / "b", 0.5, tmp_path / "out")
    before = {f.name: f.read_bytes() for f in (tmp_path / "out").iterdir()}
    for other, what in (("other-norm", "normalizer"), ("other-texts", "skill texts"),
                        ("other-config", "policy config \\(n_action_steps\\)"), ("unrelated", "started from")):
        with pytest.raises(ValueError, match=what):
            interpolate(tmp_path / "a", tmp_path / other, 0.5, tmp_path / "out")
    with pytest.raises(ValueError, match="started from"):    # the parents the wrong way round
        interpolate(tmp_path / "b", tmp_path / "a", 0.5, tmp_path / "out")
    with pytest.raises(ValueError, match="one of the two checkpoints"):
        interpolate(tmp_path / "a", tmp_path / "b", 0.5, tmp_path / "b")
    (tmp_path / "a" / "dataset.json").write_text("{not json")
    with pytest.raises(ValueError, match="not readable JSON"):
        interpolate(tmp_path / "a", tmp_path / "b", 0.5, tmp_path / "out")
    assert {f.name: f.read_bytes() for f in (tmp_path / "out").iterdir()} == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    assert load_checkpoint(tmp_path / "b").checkpoint_id == b.checkpoint_id
    # the command line: a clear message and exit status 2, no traceback
    for argv, message in (([str(tmp_path / "a"), str(tmp_path / "missing")], "is not a folder"),
                          ([str(tmp_path / "a"), str(tmp_path / "b"), "--alpha", "1.5"], "alpha must lie in")):
        argv = argv if "--alpha" in argv else argv + ["--alpha", "0.5"]
        with pytest.raises(SystemExit) as exit_:
            main(argv + ["--out", str(tmp_path / "cli")])
        assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_an_evaluation_of_other_weights_stays_out_of_the_card(tmp_path, capsys):
    _pair(tmp_path)
    (tmp_path / "res").mkdir()
    (tmp_path / "res" / "table.json").write_text(json.dumps({"scene_graph": {"checkpoint_sha256": "0" * 64}}))
    out = interpolate(tmp_path / "a", tmp_path / "b", 0.5, tmp_path / "out", results=tmp_path / "res")
    assert "Not evaluated yet" in (out / "MODEL_CARD.md").read_text()
    assert "evaluated other weights" in capsys.readouterr().err


def test_merged_manifests_name_every_seed_once():
    merged = merge_manifests({"x": {"seeds": {"a": [2, 0]}, "episodes": 2}, "y": {"seeds": {"a": [0, 5], "b": [1]}}})
    assert merged["seeds"] == {"a": [0, 2, 5], "b": [1]} and merged["store_seeds"] == {}
    assert merged["parents"]["x"]["episodes"] == 2
