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
