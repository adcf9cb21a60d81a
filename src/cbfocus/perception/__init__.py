"""Perception: lifting RGB-D to world-frame clouds, segmenters, point sampling."""

from cbfocus.perception.camera import Camera, depth_to_points, fuse_points
from cbfocus.perception.fps import farthest_point_sample
from cbfocus.perception.segment import (
    ColorSegmenter, OnnxSamSegmenter, OracleSegmenter, SegmentationError, Segmenter,
)
from cbfocus.perception.factory import make_segmenter
from cbfocus.perception.gripper import gripper_model_points

__all__ = [
    "Camera", "depth_to_points", "fuse_points", "farthest_point_sample",
    "ColorSegmenter", "OnnxSamSegmenter", "OracleSegmenter", "SegmentationError", "Segmenter",
    "make_segmenter", "gripper_model_points",
]
