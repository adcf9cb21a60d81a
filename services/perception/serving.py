"""Serving logic of the perception service: segmentation, lifting, sampling."""

from __future__ import annotations

import logging

from cbfocus.graph.builder import FocusError, GraphBuilder, Perception, ScenePointsBuilder, perceive_scene
from cbfocus.perception.segment import SegmentationError
from services.common.protocol import ServiceError
from services.common.backends import make_builder
from services.common.settings import StackSettings
from services.common.observation import tcp_of, to_camera_frames
from services.perception.protocol import (
    NodeOut, ScenePointsRequest, ScenePointsResponse, SegmentRequest, SegmentResponse, to_focus_objects,
)


log = logging.getLogger("cbfocus.services")


def perceive(builder: GraphBuilder, req: SegmentRequest) -> Perception:
    frames = to_camera_frames(req.frames)
    pose, _ = tcp_of(req.gripper)
    width = req.gripper.width if req.gripper is not None else 0.08
    if req.points_per_node is not None and req.points_per_node != builder.points_per_node:
        builder = GraphBuilder(builder.segmenter, builder.relations, points_per_node=req.points_per_node)
    try:
        if req.objects is None:
            return perceive_scene(builder, frames, tcp_pose=pose, gripper_width=width)
        return builder.perceive(frames, to_focus_objects(req.objects), tcp_pose=pose, gripper_width=width,
                                missing="empty" if req.keep_hidden else "raise", scene=req.scene)
    except (SegmentationError, FocusError) as exc:
        raise ServiceError(422, str(exc), getattr(exc, "field", None) or "objects") from None


class PerceptionServing:
    def __init__(self, settings: StackSettings) -> None:
        self.settings = settings
        self.builder = make_builder(settings)

    def scene_points(self, req: ScenePointsRequest) -> ScenePointsResponse:
        try:
            node = ScenePointsBuilder(req.lo, req.hi, req.points).node(to_camera_frames(req.frames))
        except FocusError as exc:
            raise ServiceError(422, str(exc), exc.field or "frames") from None
        return ScenePointsResponse(points=node.points, mask_area=node.mask_area)

    def segment(self, req: SegmentRequest) -> SegmentResponse:
        p = perceive(self.builder, req)
        seg = any("gripper" in m for m in p.masks)
        return SegmentResponse(
            nodes=[NodeOut(name=n.name, role=n.role, mask_area=n.mask_area, points=n.points, color=n.color)
                   for n in p.nodes],
            gripper_source="segmentation" if seg else "model")
