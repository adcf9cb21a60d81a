"""The learned text-prompted segmenter as a perception backend (``CBF_SEGMENTER=learned``).

A checkpoint folder from ``python -m cbfocus.training.segmenter --release``: ``config.json`` (the
architecture and the closed vocabulary), ``model.safetensors`` (weights, and the vocabulary's text
embeddings) and ``segmenter.onnx``. Served with ONNX Runtime (``backend="onnx"``, the default) or
with torch from the same weights (``"torch"``, what the parity test compares it with).

Each camera frame is encoded once; every name of the vocabulary costs one pass of the small mask
head, and each pixel goes to the most probable name (above the threshold). A name outside the
vocabulary raises :class:`~cbfocus.perception.segment.SegmentationError` (the
services answer 422), never an empty mask; a known object the frame does not show gets an empty
mask, so that node memory carries it. The simulator's ids, when the frame has them, are not read for
any object. The gripper node is not the segmenter's: :class:`~cbfocus.graph.builder.GraphBuilder`
takes the hand links' pixels (the robot's own links, which a real robot gets by rendering its model
at its joint state; in simulation their ids), else points on a model of the hand at the TCP pose.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cbfocus.config import DiscoveryRule, SegmenterConfig
from cbfocus.perception.segment import SegmentationError, normalize_name

CHECKPOINT_TYPE = "text_segmenter"


def _logistic(x: np.ndarray) -> np.ndarray:
    """The logistic function, without overflow."""
    return 0.5 * (1.0 + np.tanh(0.5 * x))


class LearnedSegmenter:
    name = "learned"

    def __init__(self, checkpoint: str | Path, backend: str = "onnx", min_pixels: int = 4,
                 intra_op_threads: int = 1, discovery: DiscoveryRule | None = None) -> None:
        path = Path(checkpoint)
        try:
            meta = json.loads((path / "config.json").read_text())
        except (OSError, ValueError) as exc:
            raise SegmentationError(f"no learned segmenter checkpoint at {str(path)!r}: {exc}") from None
        if meta.get("type") != CHECKPOINT_TYPE:
            raise SegmentationError(f"{str(path)!r} is not a {CHECKPOINT_TYPE} checkpoint")
        self.path, self.meta = path, meta
        self.cfg = SegmenterConfig.model_validate(meta["config"])
        self.vocabulary = [normalize_name(n) for n in meta["vocabulary"]]
        self.index = {n: i for i, n in enumerate(self.vocabulary)}
        self.min_pixels = min_pixels
        # how the scene's objects are found for planning: the argument, else the rule the checkpoint
        # was given (bench/discovery.py chooses it on validation frames), else any mask of min_pixels
        self.discovery = discovery or DiscoveryRule.model_validate(meta.get("discovery") or {"min_pixels": min_pixels})
        from safetensors.numpy import load_file

        try:
            weights = load_file(str(path / "model.safetensors"))
        except Exception as exc:   # missing or damaged: the checkpoint's fault, a clear error
            raise SegmentationError(f"{str(path)!r}: cannot read model.safetensors: {exc}") from None
        self.embeddings = np.asarray(weights.pop("vocabulary"), np.float32)
        if self.embeddings.shape != (len(self.vocabulary), self.cfg.text_dim):
            raise SegmentationError(f"{str(path)!r}: the vocabulary's embeddings do not match its config")
        if backend == "onnx":
            import onnxruntime as ort

            so = ort.SessionOptions()
            so.intra_op_num_threads, so.inter_op_num_threads = intra_op_threads, 1
            try:
                self.session = ort.InferenceSession(str(path / "segmenter.onnx"), so, providers=["CPUExecutionProvider"])
            except Exception as exc:
                raise SegmentationError(f"{str(path)!r}: cannot load segmenter.onnx: {exc}") from None
            self._run = lambda img, txt: self.session.run(None, {"image": img, "texts": txt})[0]
        elif backend == "torch":
            import torch

            from cbfocus.models.segmenter import OneImageSegmenter, TextSegmenterNet

            net = TextSegmenterNet(self.cfg)
            net.load_state_dict({k[4:]: torch.from_numpy(v) for k, v in weights.items() if k.startswith("net.")})
            mod = OneImageSegmenter(net.eval())

            def run(img, txt):
                with torch.no_grad():
                    return mod(torch.from_numpy(img), torch.from_numpy(txt)).numpy()
            self._run = run
        else:
            raise SegmentationError(f"unknown learned segmenter backend {backend!r}; choose onnx or torch")
        self.backend = backend

    def record(self) -> dict[str, str]:
        """What makes this segmenter's masks, for the records of the frames it segments (an
        episode store's): its name, the checkpoint folder and a digest of what decides a mask
        there (the weights, the ONNX graph and the config with its threshold and discovery rule)."""
        import hashlib

        from cbfocus.policy.checkpoint import sha256_file

        files = ("model.safetensors", "segmenter.onnx", "config.json")
        doc = "\n".join(sha256_file(self.path / f) for f in files if (self.path / f).is_file())
        return {"name": self.name, "checkpoint": str(self.path), "weights": hashlib.sha256(doc.encode()).hexdigest()[:16]}

    def _indices(self, names: list[str], field: str | None = None) -> list[int]:
        out = []
        for name in names:
            i = self.index.get(normalize_name(name))
            if i is None:
                raise SegmentationError(f"unknown object name {name!r}: the learned segmenter knows only "
                                        f"{self.vocabulary}", field)
            out.append(i)
        return out

    def logits(self, rgb: np.ndarray, depth: np.ndarray | None, names: list[str]) -> np.ndarray:
        """(K, S, S) mask logits of ``names`` at the network's resolution."""
        from cbfocus.models.segmenter import image_tensor

        idx = self._indices(names)
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] < 3:
            raise SegmentationError(f"rgb must be (H, W, 3), got {rgb.shape}")
        if not idx:
            return np.zeros((0, self.cfg.image_size, self.cfg.image_size), np.float32)
        img = image_tensor(rgb, depth, self.cfg)[None]
        return np.asarray(self._run(img, self.embeddings[idx]), np.float32)

    def probabilities(self, rgb: np.ndarray, depth: np.ndarray | None, names: list[str]) -> np.ndarray:
        """(K, S, S) mask probabilities of ``names`` at the network's resolution."""
        return _logistic(self.logits(rgb, depth, names))

    def _competition(self, rgb, depth, pool: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The logits of the vocabulary's ``pool``, each pixel's most probable of them, and whether
        that one is above the threshold (all at the network's resolution)."""
        logits = self.logits(rgb, depth, [self.vocabulary[i] for i in pool])
        best = logits.argmax(axis=0)
        t = self.cfg.threshold
        on = np.take_along_axis(logits, best[None], axis=0)[0] > np.log(t / (1.0 - t))
        return logits, best, on

    def segment(self, rgb, depth, names, extras=None, *, scene=None) -> dict[str, np.ndarray]:
        """The masks of ``names``. The names that compete are scored (one image pass, a mask head
        each) and each pixel goes to the one most probable there, when above the threshold: a
        closed vocabulary's semantic segmentation, so that the red tool's pixels are not also the
        yellow tool's, asked for or not. Those that compete are ``names`` and ``scene`` (the
        other objects of the episode's plan), as a detector is prompted with the scene's
        categories; without ``scene``, the whole vocabulary."""
        if rgb is None:
            raise SegmentationError("the learned segmenter needs an RGB image")
        names = list(names)
        wanted = self._indices(names)
        if not wanted:
            return {}
        # the vocabulary indices that compete; an unknown scene name is refused as an asked one is
        pool = list(range(len(self.vocabulary))) if scene is None else \
            list(dict.fromkeys(wanted + self._indices(list(scene), "scene")))
        # the most probable name and the threshold, on the logits (the logistic function keeps the order)
        _, best, on = self._competition(rgb, depth, pool)
        H, W = np.asarray(rgb).shape[:2]
        out = {}
        for name, i in zip(names, wanted):
            m = on & (best == pool.index(i))
            if m.shape != (H, W):
                m = cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
            out[name] = m if int(m.sum()) >= self.min_pixels else np.zeros((H, W), bool)
        return out

    def presence(self, rgb, depth) -> dict[str, tuple[int, float]]:
        """Each vocabulary name's evidence in this camera, the whole vocabulary competing (one
        pixel, one name): its pixels at the camera's resolution and their mean probability."""
        if rgb is None:
            raise SegmentationError("the learned segmenter needs an RGB image")
        pool = list(range(len(self.vocabulary)))
        logits, best, on = self._competition(rgb, depth, pool)
        H, W = np.asarray(rgb).shape[:2]
        scale = H * W / float(on.size)
        out = {}
        for i, name in enumerate(self.vocabulary):
            m = on & (best == i)
            k = int(m.sum())
            p = float(np.mean(_logistic(logits[i][m]))) if k else 0.0
            out[name] = (int(round(k * scale)), p)
        return out

    def discover(self, rgb, depth, extras: dict[str, Any] | None = None,
                 rule: DiscoveryRule | None = None) -> list[str]:
        """The vocabulary's objects this camera shows, by the discovery ``rule`` (default: the
        segmenter's), in vocabulary order. The vocabulary holds no background names."""
        rule = rule or self.discovery
        return [n for n, (k, p) in self.presence(rgb, depth).items() if rule.keeps(k, p)]
