"""A segmenter by its kind (``CBF_SEGMENTER``): ``oracle``, ``color``, ``onnx`` or ``learned``."""

from __future__ import annotations

from typing import Any

from cbfocus.perception.segment import ColorSegmenter, OnnxSamSegmenter, OracleSegmenter, SegmentationError, Segmenter


def _learned(**kwargs: Any) -> Segmenter:
    from cbfocus.perception.learned import LearnedSegmenter   # onnxruntime and its weights, only when asked for

    return LearnedSegmenter(**kwargs)


KINDS = {"oracle": OracleSegmenter, "color": ColorSegmenter, "onnx": OnnxSamSegmenter, "learned": _learned}


def make_segmenter(kind: str, **kwargs: Any) -> Segmenter:
    if kind not in KINDS:
        raise SegmentationError(f"unknown segmenter {kind!r}; choose one of {sorted(KINDS)}")
    return KINDS[kind](**kwargs)
