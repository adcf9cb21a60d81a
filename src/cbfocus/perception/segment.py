"""Segmenters: ``segment(rgb, depth, names, extras, scene=None) -> {name: mask}`` for one camera.

``scene``: the other objects the episode's plan names, the ones that may compete with ``names``
for a pixel; the prompt an open-vocabulary detector is given (Grounding DINO's list of
categories). A segmenter that judges each name on its own (the oracle, colours, box prompts)
ignores it.

* :class:`OracleSegmenter` reads the simulator's per-pixel segmentation ids with an
  id->name map (``extras["segmentation"]``, ``extras["id_to_name"]``).
* :class:`ColorSegmenter` finds "red cube"-style names by HSV thresholds and connected
  components, on real RGB with no model.
* :class:`OnnxSamSegmenter` runs a SAM-style image encoder + prompt decoder exported to
  ONNX, prompted with one box per object.
* :class:`~cbfocus.perception.learned.LearnedSegmenter` runs the project's own text-prompted
  segmenter, trained on rendered frames (ONNX), for a closed vocabulary of object names.

An object that is known but not visible gets an all-false mask. A name a segmenter cannot
resolve at all raises :class:`SegmentationError`.
"""

from __future__ import annotations

import fnmatch
import re
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np


class SegmentationError(ValueError):
    """A request the segmenter cannot serve (e.g. an unknown object name); ``field``: the part of
    the request at fault, where it is not the focused objects (``"scene"``)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def id_mask(seg: np.ndarray, ids: list[int]) -> np.ndarray:
    """Pixels whose segmentation id is one of ``ids`` (a few ids: one comparison each, faster
    than ``np.isin``'s sort-based path)."""
    mask = np.zeros(seg.shape, bool)
    for i in ids:
        mask |= seg == i
    return mask


def normalize_name(name: str) -> str:
    return re.sub(r"[\s_\-]+", " ", str(name).strip().lower())


@runtime_checkable
class Segmenter(Protocol):
    name: str

    def segment(self, rgb: np.ndarray | None, depth: np.ndarray | None, names: list[str],
                extras: dict[str, Any] | None = None, *, scene: list[str] | None = None) -> dict[str, np.ndarray]: ...


def _image_shape(rgb: np.ndarray | None, depth: np.ndarray | None, extras: dict | None) -> tuple[int, int]:
    for a in (rgb, depth, (extras or {}).get("segmentation")):
        if a is not None:
            return tuple(np.asarray(a).shape[:2])  # type: ignore[return-value]
    raise SegmentationError("no image given")


BACKGROUND = ("ground", "table*", "panda *")   # what a scene description leaves out (normalized names)


class OracleSegmenter:
    """Simulator segmentation. ``aliases`` maps a requested name to other names it may have
    in the id->name map (compared after lower-casing and folding ``_``/``-`` to spaces)."""

    name = "oracle"

    def __init__(self, aliases: dict[str, list[str]] | None = None) -> None:
        self.aliases = {normalize_name(k): [normalize_name(v) for v in vs] for k, vs in (aliases or {}).items()}

    def segment(self, rgb, depth, names, extras=None, *, scene=None):
        extras = extras or {}
        seg = extras.get("segmentation")
        id_to_name = extras.get("id_to_name")
        if seg is None or id_to_name is None:
            raise SegmentationError("oracle segmentation needs extras 'segmentation' and 'id_to_name'")
        seg = np.asarray(seg)
        if seg.ndim == 3 and seg.shape[-1] == 1:
            seg = seg[..., 0]
        if seg.ndim != 2 or not np.issubdtype(seg.dtype, np.integer):
            raise SegmentationError(f"segmentation must be an (H, W) integer image, got {seg.dtype} {seg.shape}")
        by_name: dict[str, list[int]] = {}
        for k, v in id_to_name.items():
            try:
                by_name.setdefault(normalize_name(v), []).append(int(k))
            except (TypeError, ValueError):
                raise SegmentationError(f"id_to_name key {k!r} is not an integer id") from None
        out = {}
        for name in names:
            key = normalize_name(name)
            cands = [key] + self.aliases.get(key, [])
            ids = [i for c in cands for i in by_name.get(c, [])]
            if not ids:
                raise SegmentationError(f"unknown object name {name!r}: not in the segmentation id map "
                                        f"(known: {sorted(by_name)})")
            out[name] = id_mask(seg, ids)
        return out


    def discover(self, rgb, depth, extras: dict[str, Any] | None, background: tuple[str, ...] = BACKGROUND,
                 min_pixels: int = 4) -> list[str]:
        """The names of the objects this camera sees (at least ``min_pixels`` pixels), in id
        order, without the background (``fnmatch`` patterns over normalized names: the table,
        the floor and the robot's links by default)."""
        extras = extras or {}
        seg, id_to_name = extras.get("segmentation"), extras.get("id_to_name")
        if seg is None or id_to_name is None:
            raise SegmentationError("oracle segmentation needs extras 'segmentation' and 'id_to_name'")
        ids, counts = np.unique(np.asarray(seg).reshape(-1), return_counts=True)
        seen = {int(i) for i, c in zip(ids, counts) if c >= min_pixels}
        out = []
        for k in sorted(id_to_name, key=int):
            name = normalize_name(id_to_name[k])
            if int(k) in seen and name not in out and not any(fnmatch.fnmatch(name, b) for b in background):
                out.append(name)
        return out


def color_name(rgb_pixels: np.ndarray, min_saturation: int = 60, min_value: int = 40) -> str | None:
    """The colour word (:data:`COLOR_RANGES`) of the median hue of saturated, lit pixels
    ((N, 3) uint8 RGB), or None when too few are saturated (grey, white, black, brown)."""
    px = np.asarray(rgb_pixels, np.uint8).reshape(-1, 1, 3)
    if len(px) == 0:
        return None
    hsv = cv2.cvtColor(px, cv2.COLOR_RGB2HSV).reshape(-1, 3).astype(np.int32)
    ok = (hsv[:, 1] >= min_saturation) & (hsv[:, 2] >= min_value)
    if ok.sum() < max(3, 0.3 * len(hsv)):
        return None
    h = hsv[ok, 0]
    # red wraps around 0: take the median on a circle by shifting hues above 90 down by 180
    shifted = np.where(h > 90, h - 180, h) if ((h < 10) | (h > 165)).mean() > 0.5 else h
    med = int(round(float(np.median(shifted)))) % 180
    return next((c for c, rs in COLOR_RANGES.items() for lo, hi in rs if lo <= med <= hi), None)


# Hue in OpenCV units (0..180). Red wraps around 0.
COLOR_RANGES: dict[str, list[tuple[int, int]]] = {
    "red": [(0, 8), (170, 180)],
    "orange": [(9, 20)],
    "yellow": [(21, 35)],
    "green": [(36, 85)],
    "cyan": [(86, 100)],
    "blue": [(101, 130)],
    "purple": [(131, 160)],
    "pink": [(161, 169)],
}


class ColorSegmenter:
    """HSV thresholds + connected components. The colour is the first colour word in the
    object name ("red cube", "blue_bin"); the mask is the largest connected component of at
    least ``min_area`` pixels with saturation >= ``min_saturation`` and value >= ``min_value``."""

    name = "color"

    def __init__(self, min_saturation: int = 90, min_value: int = 50, min_area: int = 4,
                 ranges: dict[str, list[tuple[int, int]]] | None = None) -> None:
        self.min_s, self.min_v, self.min_area = min_saturation, min_value, min_area
        self.ranges = ranges or COLOR_RANGES

    def color_of(self, name: str) -> str:
        for word in normalize_name(name).split():
            if word in self.ranges:
                return word
        raise SegmentationError(f"unknown object name {name!r} for colour segmentation: "
                                f"it names none of the colours {sorted(self.ranges)}")

    def color_mask(self, rgb: np.ndarray, color: str) -> np.ndarray:
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2HSV)
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        m = np.zeros(h.shape, bool)
        for lo, hi in self.ranges[color]:
            m |= (h >= lo) & (h <= hi)
        return m & (s >= self.min_s) & (v >= self.min_v)

    def segment(self, rgb, depth, names, extras=None, *, scene=None):
        if rgb is None:
            raise SegmentationError("colour segmentation needs an RGB image")
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] < 3:
            raise SegmentationError(f"rgb must be (H, W, 3), got {rgb.shape}")
        out = {}
        for name in names:
            m = self.color_mask(rgb[..., :3], self.color_of(name)).astype(np.uint8)
            n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
            best = np.zeros(m.shape, bool)
            if n > 1:
                areas = stats[1:, cv2.CC_STAT_AREA]
                k = int(np.argmax(areas))
                if areas[k] >= self.min_area:
                    best = labels == (k + 1)
            out[name] = best
        return out

    def box(self, rgb: np.ndarray, name: str) -> list[float] | None:
        m = self.segment(rgb, None, [name])[name]
        if not m.any():
            return None
        ys, xs = np.nonzero(m)
        return [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]


class OnnxSamSegmenter:
    """SAM-style segmentation with ONNX Runtime: an image encoder and a box-prompted mask
    decoder, both given as file paths.

    Encoder: one input (1, 3, S, S) float32 (the RGB resized to ``input_size``, normalized
    by ``pixel_mean``/``pixel_std``), first output = image embeddings.
    Decoder: inputs looked up by name. ``image_embeddings`` and ``point_coords`` (1, 2, 2)
    are required; the box is given as its two corners with labels 2 and 3, in encoder-input
    pixel coordinates, as in SAM. ``point_labels``, ``mask_input``, ``has_mask_input`` and
    ``orig_im_size`` are fed when the graph declares them. First output: mask logits
    (1, K, h, w); the first mask, resized to the image, thresholded at ``mask_threshold``.

    Boxes come from ``extras["boxes"][name]`` (x0, y0, x1, y1 in image pixels), or when
    absent and ``box_fallback_color`` is on, from the colour segmenter.
    """

    name = "onnx"

    def __init__(self, encoder_path: str, decoder_path: str, input_size: int = 1024,
                 pixel_mean: tuple[float, float, float] = (123.675, 116.28, 103.53),
                 pixel_std: tuple[float, float, float] = (58.395, 57.12, 57.375),
                 mask_threshold: float = 0.0, box_fallback_color: bool = True,
                 providers: list[str] | None = None, intra_op_threads: int = 1) -> None:
        import onnxruntime as ort

        if not encoder_path or not decoder_path:
            raise SegmentationError("the onnx segmenter needs encoder and decoder model paths")
        so = ort.SessionOptions()
        so.intra_op_num_threads = intra_op_threads
        so.inter_op_num_threads = 1
        prov = providers or ["CPUExecutionProvider"]
        try:
            self.encoder = ort.InferenceSession(str(encoder_path), so, providers=prov)
            self.decoder = ort.InferenceSession(str(decoder_path), so, providers=prov)
        except Exception as exc:  # noqa: BLE001
            raise SegmentationError(f"cannot load ONNX segmentation models: {exc}") from None
        self.input_size = input_size
        self.mean = np.asarray(pixel_mean, np.float32).reshape(1, 3, 1, 1)
        self.std = np.asarray(pixel_std, np.float32).reshape(1, 3, 1, 1)
        self.mask_threshold = mask_threshold
        self.color = ColorSegmenter() if box_fallback_color else None
        self.dec_inputs = {i.name for i in self.decoder.get_inputs()}
        missing = {"image_embeddings", "point_coords"} - self.dec_inputs
        if missing:
            raise SegmentationError(f"decoder lacks inputs {sorted(missing)}")

    def embed(self, rgb: np.ndarray) -> np.ndarray:
        s = self.input_size
        img = cv2.resize(np.ascontiguousarray(rgb[..., :3], dtype=np.uint8), (s, s), interpolation=cv2.INTER_LINEAR)
        x = (img.astype(np.float32).transpose(2, 0, 1)[None] - self.mean) / self.std
        name = self.encoder.get_inputs()[0].name
        return self.encoder.run(None, {name: x.astype(np.float32)})[0]

    def segment(self, rgb, depth, names, extras=None, *, scene=None):
        if rgb is None:
            raise SegmentationError("onnx segmentation needs an RGB image")
        rgb = np.asarray(rgb)
        H, W = rgb.shape[:2]
        boxes = dict((extras or {}).get("boxes") or {})
        emb = self.embed(rgb)
        out = {}
        for name in names:
            box = boxes.get(name)
            if box is None and self.color is not None:
                box = self.color.box(rgb, name)
                if box is None:
                    out[name] = np.zeros((H, W), bool)
                    continue
            if box is None:
                raise SegmentationError(f"no box prompt for object {name!r}")
            b = np.asarray(box, np.float32).reshape(4)
            sx, sy = self.input_size / W, self.input_size / H
            coords = np.array([[[b[0] * sx, b[1] * sy], [b[2] * sx, b[3] * sy]]], np.float32)
            feed: dict[str, np.ndarray] = {"image_embeddings": emb, "point_coords": coords}
            if "point_labels" in self.dec_inputs:
                feed["point_labels"] = np.array([[2, 3]], np.float32)
            if "mask_input" in self.dec_inputs:
                feed["mask_input"] = np.zeros((1, 1, 256, 256), np.float32)
            if "has_mask_input" in self.dec_inputs:
                feed["has_mask_input"] = np.zeros((1,), np.float32)
            if "orig_im_size" in self.dec_inputs:
                feed["orig_im_size"] = np.array([self.input_size, self.input_size], np.float32)
            logits = self.decoder.run(None, feed)[0]
            m = np.asarray(logits, np.float32).reshape(-1, *logits.shape[-2:])[0]
            if m.shape != (H, W):
                m = cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR)
            out[name] = m > self.mask_threshold
        return out
