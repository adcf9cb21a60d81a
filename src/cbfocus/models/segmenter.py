"""A text-prompted segmenter small enough for a CPU: an RGB-D image and one object's name (its
text embedding) give that object's mask logits.

A U-Net over the image (Ronneberger et al.) gives per-pixel features without the text; the
text gives the weights of a small per-pixel MLP over them (a dynamic mask head, as in CondInst,
Tian et al. 2020). So one image pass serves every name a frame is asked for, and each name costs
a few multiply-adds a pixel. The text is the embedding of the
object's name by the encoder the policy uses (MiniLM by default); the serving backend
(:class:`cbfocus.perception.learned.LearnedSegmenter`) keeps a table of the names it was
trained on.

:func:`image_tensor` is the one preprocessing of a camera frame, for training and serving.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cbfocus.config import SegmenterConfig


def image_tensor(rgb: np.ndarray, depth_mm: np.ndarray | None, cfg: SegmenterConfig) -> np.ndarray:
    """(4, S, S) float32: RGB in [0, 1] and depth in metres over ``cfg.max_depth``, clipped to
    [0, 1] (0 where there is none), each resized to ``cfg.image_size``."""
    s = cfg.image_size
    rgb = np.asarray(rgb)[..., :3]
    if rgb.shape[:2] != (s, s):
        rgb = cv2.resize(np.ascontiguousarray(rgb, np.uint8), (s, s), interpolation=cv2.INTER_AREA)
    out = np.empty((4, s, s), np.float32)
    out[:3] = np.asarray(rgb, np.float32).transpose(2, 0, 1) / 255.0
    if depth_mm is None:
        out[3] = 0.0
    else:
        d = np.asarray(depth_mm, np.float32)
        if d.ndim == 3:
            d = d[..., 0]
        if d.shape != (s, s):
            d = cv2.resize(d, (s, s), interpolation=cv2.INTER_NEAREST)
        out[3] = np.clip(d / (1000.0 * cfg.max_depth), 0.0, 1.0)
    return out


class _ConvGN(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, groups: int, stride: int = 1) -> None:
        super().__init__(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.GroupNorm(groups, c_out), nn.ReLU())


class _Up(nn.Module):
    """Upsample, join the skip connection, convolve twice."""

    def __init__(self, c_low: int, c_skip: int, groups: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(_ConvGN(c_low + c_skip, c_skip, groups), _ConvGN(c_skip, c_skip, groups))

    def forward(self, low: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(low, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], dim=1))


class TextSegmenterNet(nn.Module):
    """``forward(images (B, 4, S, S), texts (B, P, D)) -> logits (B, P, S, S)``: P names a frame.

    :meth:`encode` maps an image to per-pixel features at half resolution (``channels[0]`` of
    them), through a U-Net that never sees the text. :meth:`mask_head` maps a name's text
    embedding to the weights of a small per-pixel MLP over those features (a dynamic mask head,
    as in CondInst), and :meth:`decode` runs it: each name costs a few multiply-adds a pixel, so
    a frame's names share one image pass."""

    def __init__(self, cfg: SegmenterConfig) -> None:
        super().__init__()
        self.cfg = cfg
        C, g = cfg.channels, cfg.groups
        self.stem = nn.Sequential(_ConvGN(4, C[0], g, stride=2), _ConvGN(C[0], C[0], g))
        self.down = nn.ModuleList(nn.Sequential(_ConvGN(C[i - 1], C[i], g, stride=2), _ConvGN(C[i], C[i], g))
                                  for i in range(1, len(C)))
        self.up = nn.ModuleList(_Up(C[i + 1], C[i], g) for i in range(len(C) - 2, -1, -1))
        self.pixel = nn.Conv2d(C[0], C[0], 1)
        d, h = C[0], cfg.head_hidden
        self.head_sizes = [h * d, h, h, 1]   # first layer's weights and biases, second layer's
        self.text = nn.Sequential(nn.Linear(cfg.text_dim, cfg.text_hidden), nn.ReLU(),
                                  nn.Linear(cfg.text_hidden, sum(self.head_sizes)))

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Per-pixel features (B, channels[0], S/2, S/2) of the images (the text plays no part)."""
        feats = [self.stem(images)]
        for d in self.down:
            feats.append(d(feats[-1]))
        x = feats[-1]
        for up, skip in zip(self.up, reversed(feats[:-1])):
            x = up(x, skip)
        return self.pixel(x)

    def decode(self, feats: torch.Tensor, texts: torch.Tensor) -> torch.Tensor:
        """Mask logits (N, S, S) of ``texts`` (N, D) over ``feats`` (N, C, h, w): image i with text i."""
        n, c = feats.shape[:2]
        w1, b1, w2, b2 = torch.split(self.text(texts), self.head_sizes, dim=1)
        hidden = torch.einsum("nkc,nchw->nkhw", w1.reshape(n, -1, c), feats) + b1[..., None, None]
        logits = torch.einsum("nk,nkhw->nhw", w2, F.relu(hidden)) + b2[..., None]
        s = self.cfg.image_size
        return F.interpolate(logits[:, None], size=(s, s), mode="bilinear", align_corners=False)[:, 0]

    def forward(self, images: torch.Tensor, texts: torch.Tensor) -> torch.Tensor:
        B, P = texts.shape[:2]
        feats = self.encode(images).repeat_interleave(P, dim=0)
        return self.decode(feats, texts.reshape(B * P, -1)).reshape(B, P, *images.shape[-2:])


class OneImageSegmenter(nn.Module):
    """The exported form: one image (1, 4, S, S) and K text embeddings (K, D) -> logits (K, S, S);
    the image is encoded once."""

    def __init__(self, net: TextSegmenterNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor, texts: torch.Tensor) -> torch.Tensor:
        feats = self.net.encode(image)
        return self.net.decode(feats.expand(texts.shape[0], -1, -1, -1), texts)


def export_onnx(net: TextSegmenterNet, path, opset: int = 17) -> None:
    """``net`` as ONNX (inputs ``image`` (1, 4, S, S) and ``texts`` (K, D), output ``logits``
    (K, S, S), K dynamic)."""
    cfg = net.cfg
    s = cfg.image_size
    was = net.training
    net.eval()
    try:
        with torch.no_grad():
            torch.onnx.export(OneImageSegmenter(net), (torch.zeros(1, 4, s, s), torch.zeros(2, cfg.text_dim)), str(path),
                              input_names=["image", "texts"], output_names=["logits"],
                              dynamic_axes={"texts": {0: "k"}, "logits": {0: "k"}}, opset_version=opset,
                              dynamo=False)
    finally:
        net.train(was)
