"""Two checkpoints of one policy mixed in weight space: the ends give the parents back, the
middle is the weights' mean, and checkpoints that are not one policy are refused."""

import json

import numpy as np
import pytest
import torch

from cbfocus.config import preset
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.policy.checkpoint import build_net, load_checkpoint, save_checkpoint
from cbfocus.policy.normalizer import PolicyNormalizer
from cbfocus.training.interpolate import interpolate, main, merge_manifests


def _ckpt(path, seed, norm=None, texts=None, cfg=None):
    torch.manual_seed(seed)
    cfg = cfg or preset("tiny")
    rng = np.random.default_rng(0)
    norm = norm or PolicyNormalizer.fit(rng.normal(size=(50, 9)), rng.uniform(-1, 1, size=(50, 8)))
    save_checkpoint(path, FocusPolicyNet(cfg).eval(), cfg, norm,
                    {"skill_texts": texts or {"put_into_bin": "put it in"}}, weights_dtype=torch.float16)
    return load_checkpoint(path)


def test_the_ends_give_the_parents_back_and_the_middle_is_the_mean(tmp_path):
    a, b = _ckpt(tmp_path / "a", 0), _ckpt(tmp_path / "b", 1)
    (tmp_path / "a" / "dataset.json").write_text(json.dumps({"seeds": {"s": [0, 1]}, "store_seeds": {"s": [0, 1]}}))
    (tmp_path / "b" / "dataset.json").write_text(json.dumps({"seeds": {"s": [1, 30000]}, "frame_stride": 4}))
    for alpha, want in ((0.0, a), (1.0, b)):
        mixed = load_checkpoint(interpolate(tmp_path / "a", tmp_path / "b", alpha, tmp_path / f"m{alpha}"))
        for k, w in want.state_dict.items():
            torch.testing.assert_close(mixed.state_dict[k], w, rtol=0, atol=0)
    half = load_checkpoint(interpolate(tmp_path / "a", tmp_path / "b", 0.5, tmp_path / "half"))
    k = next(k for k, w in a.state_dict.items() if w.is_floating_point() and w.abs().sum() > 0)
    torch.testing.assert_close(half.state_dict[k], ((a.state_dict[k] + b.state_dict[k]) / 2).half().float())
    assert half.meta["interpolated"] == {"start": a.checkpoint_id, "fine_tuned": b.checkpoint_id, "alpha": 0.5,
                                         "start_path": str(tmp_path / "a"), "fine_tuned_path": str(tmp_path / "b")}
    assert half.meta["skill_texts"] == {"put_into_bin": "put it in"}
    build_net(half)   # loads as one network
    # an evaluation of the mix keeps clear of both parents' demonstration seeds
    manifest = json.loads((tmp_path / "half" / "dataset.json").read_text())
    assert manifest["seeds"] == {"s": [0, 1, 30000]} and manifest["frame_stride"] == 4
    card = (tmp_path / "half" / "MODEL_CARD.md").read_text()
    assert f"Policy `{a.checkpoint_id}` and its fine-tune `{b.checkpoint_id}`" in card and "Not evaluated yet" in card


def test_checkpoints_that_are_not_one_policy_are_refused(tmp_path, capsys):
    _ckpt(tmp_path / "a", 0)
    rng = np.random.default_rng(1)
    _ckpt(tmp_path / "other-norm", 1, norm=PolicyNormalizer.fit(rng.normal(size=(50, 9)), rng.normal(size=(50, 8))))
    _ckpt(tmp_path / "other-texts", 1, texts={"put_into_bin": "something else"})
    wide = preset("tiny")
    wide = wide.model_copy(update={"diffusion": wide.diffusion.model_copy(update={"num_inference_steps": 3})})
    _ckpt(tmp_path / "other-config", 1, cfg=wide)
    for other, what in (("other-norm", "normalizer"), ("other-texts", "skill texts"), ("other-config", "policy config")):
        with pytest.raises(ValueError, match=what):
            interpolate(tmp_path / "a", tmp_path / other, 0.5, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="alpha"):
        interpolate(tmp_path / "a", tmp_path / "a", 1.5, tmp_path / "out")
    with pytest.raises(SystemExit):
        main([str(tmp_path / "a"), str(tmp_path / "missing"), "--alpha", "0.5", "--out", str(tmp_path / "out")])
    assert "is not a folder" in capsys.readouterr().err


def test_merged_manifests_name_every_seed_once():
    merged = merge_manifests([{"seeds": {"a": [2, 0]}, "episodes": 2}, {"seeds": {"a": [0, 5], "b": [1]}, "episodes": 3}])
    assert merged == {"seeds": {"a": [0, 2, 5], "b": [1]}, "episodes": 3}
