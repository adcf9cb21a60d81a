"""The text-prompted segmenter's network: a frame's names share one image pass, the exported ONNX
graph computes what torch does, and the preprocessing is the one both use."""

import numpy as np
import pytest
import torch

from cbfocus.config import SegmenterConfig
from cbfocus.models.segmenter import OneImageSegmenter, TextSegmenterNet, export_onnx, image_tensor


def small():
    torch.manual_seed(0)
    return TextSegmenterNet(SegmenterConfig(channels=(8, 16, 16), image_size=32, text_dim=12, text_hidden=16)).eval()


def test_each_name_gets_its_own_mask_from_one_image_pass():
    net = small()
    images, texts = torch.rand(2, 4, 32, 32), torch.randn(2, 3, 12)
    with torch.no_grad():
        out = net(images, texts)
        assert out.shape == (2, 3, 32, 32)
        one = OneImageSegmenter(net)(images[1:], texts[1])        # the served form: one image, K names
        alone = net(images[1:], texts[1:, 2:])                    # one name alone
    assert torch.allclose(one, out[1], atol=1e-5)
    assert torch.allclose(alone[0, 0], out[1, 2], atol=1e-5)
    assert not torch.allclose(out[1, 0], out[1, 1])               # the text changes the mask


def test_the_onnx_graph_computes_what_torch_does(tmp_path):
    import onnxruntime as ort

    net = small()
    export_onnx(net, tmp_path / "s.onnx")
    sess = ort.InferenceSession(str(tmp_path / "s.onnx"), providers=["CPUExecutionProvider"])
    img, txt = np.random.rand(1, 4, 32, 32).astype(np.float32), np.random.randn(5, 12).astype(np.float32)
    got = sess.run(None, {"image": img, "texts": txt})[0]                        # K is dynamic: 5, exported with 2
    with torch.no_grad():
        want = OneImageSegmenter(net)(torch.from_numpy(img), torch.from_numpy(txt)).numpy()
    assert got.shape == (5, 32, 32) and np.abs(got - want).max() < 1e-4


def test_the_image_preprocessing():
    cfg = SegmenterConfig(image_size=32, channels=(8, 16))
    rgb = np.full((64, 64, 3), 255, np.uint8)
    depth = np.full((64, 64), 1000, np.int32)                     # 1 m, in millimetres
    x = image_tensor(rgb, depth, cfg)
    assert x.shape == (4, 32, 32) and x.dtype == np.float32
    assert np.allclose(x[:3], 1.0) and np.allclose(x[3], 1.0 / cfg.max_depth)
    assert np.allclose(image_tensor(rgb, None, cfg)[3], 0.0)     # no depth: zeros
    assert image_tensor(rgb, np.full((64, 64), 10**6), cfg)[3].max() == 1.0   # far: clipped


def test_config_refuses_shapes_the_network_cannot_take():
    with pytest.raises(ValueError, match="multiples"):
        SegmenterConfig(channels=(8, 12))
    with pytest.raises(ValueError, match="divisible"):
        SegmenterConfig(image_size=48, channels=(8, 8, 8, 8, 8))
