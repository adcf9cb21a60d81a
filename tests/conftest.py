import os

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="session")
def minilm():
    from cbfocus.config import TextConfig
    from cbfocus.models.text import make_text_encoder

    return make_text_encoder(TextConfig())


@pytest.fixture
def rng():
    return np.random.default_rng(0)
