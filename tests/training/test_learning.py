"""A real learning test: the focused policy learns the synthetic reach task, and beats the
same policy trained without focus (the distractor's node included)."""

import pytest
import torch

from cbfocus.config import TrainConfig
from cbfocus.policy.policy import FocusPolicy
from cbfocus.training.synthetic import evaluate, make_dataset, task_config
from cbfocus.training.trainer import Trainer

FOCUS_MIN_SUCCESS = 0.8   # stated threshold for the focused policy
MIN_MARGIN = 0.3          # focused minus unfocused success rate
TRAIN = TrainConfig(num_steps=1500, batch_size=64, warmup_steps=50, lr=1e-3, checkpoint_every=10**9, log_every=100)


def train_and_eval(tmp_path, minilm, focus):
    torch.set_num_threads(2)
    cfg = task_config()
    store = make_dataset(str(tmp_path / f"data-{focus}"), 100, focus, cfg, seed=0)
    ck = Trainer(store, cfg, TRAIN, tmp_path / f"run-{focus}", minilm, progress=False).train()
    pol = FocusPolicy.from_checkpoint(ck, text_encoder=minilm)
    return evaluate(pol, 40, focus, seed=1000)


@pytest.mark.slow
def test_focus_learns_and_beats_no_focus(tmp_path, minilm):
    focused = train_and_eval(tmp_path, minilm, True)
    unfocused = train_and_eval(tmp_path, minilm, False)
    print(f"\nfocused {focused}  unfocused {unfocused}")
    assert focused["success_rate"] >= FOCUS_MIN_SUCCESS
    assert focused["success_rate"] - unfocused["success_rate"] >= MIN_MARGIN
