import numpy as np
import pytest

from cbfocus.config import TextConfig
from cbfocus.models.text import CachedTextEncoder, OpenClipTextEncoder, TextEncoderError, make_text_encoder


def test_minilm_real_embeddings(minilm):
    e = minilm.encode(["pick up the red cube", "pick up the red cube", "push the stick away"])
    assert e.shape == (3, 384)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-4)
    np.testing.assert_array_equal(e[0], e[1])
    near = minilm.encode(["grasp the red block"])[0]
    assert e[0] @ near > e[2] @ near  # semantics: real weights, not hashing


def test_cache_counts():
    class Counting:
        name, dim = "count", 2
        calls = 0

        def encode(self, texts):
            Counting.calls += len(texts)
            return np.array([[len(t), 1.0] for t in texts])

    c = CachedTextEncoder(Counting(), max_entries=2)
    c.encode(["a", "bb", "a"])
    c.encode(["a"])
    assert Counting.calls == 2 and c.hits == 2 and c.misses == 2
    c.encode(["ccc"])  # evicts the oldest
    assert len(c._cache) == 2


def test_open_clip_refuses_without_checkpoint(tmp_path):
    with pytest.raises(TextEncoderError, match="local checkpoint"):
        make_text_encoder(TextConfig(encoder="open_clip", embed_dim=512))
    with pytest.raises(TextEncoderError, match="does not exist"):
        OpenClipTextEncoder(checkpoint=str(tmp_path / "nope.pt"))


def test_open_clip_random_weights_only_when_explicit(tmp_path):
    enc = OpenClipTextEncoder(allow_random_weights=True)
    e = enc.encode(["a red cube", "a blue bin"])
    assert e.shape == (2, 512) and np.isfinite(e).all()
    # the real loading path: save the text tower as safetensors and load it back
    from safetensors.torch import save_file
    sd = {k: v.contiguous() for k, v in enc.model.state_dict().items() if not k.startswith("visual.")}
    path = tmp_path / "clip.safetensors"
    save_file(sd, str(path))
    again = OpenClipTextEncoder(checkpoint=str(path))
    np.testing.assert_allclose(again.encode(["a red cube"]), e[:1], atol=1e-5)
