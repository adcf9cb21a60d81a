import numpy as np
import pytest
import torch
import torch.nn as nn

from cbfocus.config import DiffusionConfig, TrainConfig
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.policy.backends import TorchBackend
from cbfocus.policy.checkpoint import load_checkpoint
from cbfocus.policy.diffusion import training_scheduler
from cbfocus.policy.policy import FocusPolicy
from cbfocus.training.evaluate import chunk_error
from cbfocus.training.synthetic import make_dataset, task_config
from cbfocus.training.trainer import Trainer, denoising_loss


class Constant(nn.Module):
    """A 'denoiser' that always answers ``value``."""

    def __init__(self, value):
        super().__init__()
        self.value = value

    def forward(self, noisy, t, cond):
        return self.value


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_denoising_loss_target_follows_the_prediction_type(prediction):
    sched = training_scheduler(DiffusionConfig(prediction_type=prediction))
    action = torch.rand(4, 8, 3) * 2 - 1
    cond = torch.zeros(4, 5)
    exact = denoising_loss(Constant(action), cond, action, sched, torch.Generator().manual_seed(0))
    if prediction == "sample":
        assert exact.item() == 0.0        # the clean chunk is the target
    else:
        assert exact.item() > 0.1         # the noise is the target, not the chunk


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_held_out_error_of_a_trained_policy_is_far_below_an_untrained_one(tmp_path, minilm, prediction):
    torch.set_num_threads(2)
    cfg = task_config(diffusion=DiffusionConfig(prediction_type=prediction))
    store = make_dataset(str(tmp_path / "data"), 30, True, cfg, seed=0)
    train, held = list(range(24)), list(range(24, 30))
    tc = TrainConfig(num_steps=400, batch_size=64, warmup_steps=20, lr=1e-3, checkpoint_every=10**9, log_every=100)
    trainer = Trainer(store, cfg, tc, tmp_path / "run", minilm, progress=False, episodes=train)
    ck = trainer.train()
    assert load_checkpoint(ck).meta["episodes"] == train
    # the normalizer saw the training episodes only
    data, _ = store.load_episodes(train)
    np.testing.assert_allclose(trainer.normalizer.action.lo, data["action"].min(0))
    trained = FocusPolicy.from_checkpoint(ck, text_encoder=minilm)
    torch.manual_seed(1)
    untrained = FocusPolicy(cfg, trained.normalizer, TorchBackend(FocusPolicyNet(cfg)), minilm)
    e_tr = chunk_error(trained, store, held, "ddim", 4, stride=2)
    e_un = chunk_error(untrained, store, held, "ddim", 4, stride=2)
    assert e_tr.chunks == e_un.chunks > 10
    assert e_tr.executed_mse < 0.25 * e_un.executed_mse, (e_tr, e_un)
