import os

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
# stacks the tests start serve the fresh stand-in of the preset they name, not the shipped checkpoint
# (tests/services/test_settings.py checks the shipped default)
os.environ.setdefault("CBF_CHECKPOINT", "fresh")


@pytest.fixture(scope="session")
def minilm():
    from cbfocus.config import TextConfig
    from cbfocus.models.text import make_text_encoder

    return make_text_encoder(TextConfig())


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def segmenter_frames(tmp_path_factory):
    """A frame store rendered from two real put_into_bin demonstrations in their training scene with
    every variation on (three frames each)."""
    from cbfocus.sim.demos import generate
    from cbfocus.sim.segframes import build

    root = tmp_path_factory.mktemp("segmenter")
    assert generate("put_into_bin", root / "demos" / "put_into_bin", 2, workers=1, progress=False) == 2
    stats = build(root / "demos", root / "frames.zarr", per_skill=2, n_frames=3, workers=1, skills=["put_into_bin"],
                  progress=False)
    assert stats["frames"] == 6
    return root / "frames.zarr"


@pytest.fixture(scope="session")
def segmenter_checkpoint(segmenter_frames, tmp_path_factory):
    """A small segmenter trained a few steps on those frames and released (ONNX and weights)."""
    from cbfocus.config import SegmenterConfig, SegmenterTrainConfig
    from cbfocus.training.segframes import FrameStore
    from cbfocus.training.segmenter import SegmenterTrainer, release

    root = tmp_path_factory.mktemp("segmenter-run")
    store = FrameStore(segmenter_frames)
    cfg = SegmenterConfig(channels=(8, 16, 16, 16))
    tcfg = SegmenterTrainConfig(steps=120, batch_size=4, prompts=3, lr=5e-3, warmup_steps=10, val_fraction=0.0,
                                log_every=40, checkpoint_every=60)
    SegmenterTrainer(store, root / "run", cfg, tcfg, progress=False).train()
    release(root / "run", root / "ckpt", store)
    return root / "ckpt"
