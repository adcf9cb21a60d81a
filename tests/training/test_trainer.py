import csv

import numpy as np
import pytest
import torch

from cbfocus.config import TrainConfig
from cbfocus.policy.checkpoint import load_checkpoint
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


def test_init_from_a_checkpoint(tmp_path, minilm):
    """``init_from`` starts the weights from a policy checkpoint (fine-tuning): before the first
    step the network is that policy; the normalizer is fitted on the new store; a checkpoint of
    another architecture is refused, naming what differs."""
    cfg = task_config()
    store = make_dataset(str(tmp_path / "data"), 4, True, cfg)
    tc = TrainConfig(num_steps=3, batch_size=8, warmup_steps=1, checkpoint_every=100, log_every=1)
    base = Trainer(store, cfg, tc, tmp_path / "base", minilm, progress=False)
    path = base.train()
    src = load_checkpoint(path)
    other = make_dataset(str(tmp_path / "other"), 3, True, cfg, seed=7)
    tuned = Trainer(other, cfg, tc, tmp_path / "tuned", minilm, progress=False, init_from=path)
    for k, v in tuned.net.state_dict().items():
        torch.testing.assert_close(v, src.state_dict[k], rtol=0, atol=0, msg=k)
    tuned.train()
    ck = load_checkpoint(tmp_path / "tuned" / "checkpoint")
    assert ck.meta["init_from"]["checkpoint_id"] == src.checkpoint_id and ck.meta["init_from"]["step"] == 3
    np.testing.assert_allclose(ck.normalizer.action.lo, other.load()["action"].min(0))
    wider = cfg.model_copy(update={"unet": cfg.unet.model_copy(update={"diffusion_step_embed_dim": 16})})
    with pytest.raises(ValueError, match="unet"):
        Trainer(store, wider, tc, tmp_path / "bad", minilm, progress=False, init_from=path)
