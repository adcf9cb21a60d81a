"""Schemas of the perception service; its camera frames and gripper are the robot's observation
(:mod:`services.common.observation`), the same inside the planner's ``/act``."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, StringConstraints, field_validator

from cbfocus.graph.builder import FocusObject
from cbfocus.graph.scene_graph import Role
from services.common.observation import CameraFrameIn, GripperIn
from services.common.protocol import NDArray, StrictModel


class ObjectIn(StrictModel):
    name: str = Field(min_length=1, max_length=128)
    role: Role = Role.OBJECT


class SegmentRequest(StrictModel):
    frames: list[CameraFrameIn] = Field(min_length=1, max_length=8)
    objects: list[ObjectIn] | None = Field(None, min_length=1, max_length=16, description=(
        "the focused objects; unset: every object the segmenter finds (a scene description, with colours)"))
    gripper: GripperIn | None = None
    scene: list[Annotated[str, StringConstraints(min_length=1, max_length=128)]] | None = Field(
        None, max_length=32, description=(
            "the other objects the episode names: a prompted segmenter (learned) lets only these and the "
            "focused objects compete for a pixel (unset: its whole vocabulary)"))
    keep_hidden: bool = Field(False, description="an object no camera sees comes back with no points (else 422)")
    points_per_node: int | None = Field(None, ge=1, le=4096, description="samples per node (default: the setting)")


class ScenePointsRequest(StrictModel):
    """The whole scene's points, with no segmentation (a ``points`` policy's observation, DP3's)."""

    frames: list[CameraFrameIn] = Field(min_length=1, max_length=8)
    points: int = Field(ge=1, le=8192, description="how many points to sample (the policy's points_per_node)")
    lo: tuple[float, float, float] = Field(description="the workspace box's lower corner, world metres")
    hi: tuple[float, float, float] = Field(description="its upper corner")

    @field_validator("hi")
    @classmethod
    def _box(cls, hi, info):
        lo = info.data.get("lo")
        if lo is not None and not all(a < b for a, b in zip(lo, hi)):
            raise ValueError(f"hi {hi} must lie above lo {lo} on every axis")
        return hi


class ScenePointsResponse(StrictModel):
    points: NDArray
    mask_area: int = Field(description="the pixels inside the box, every camera's")
    timing_ms: dict[str, float] = {}


class NodeOut(StrictModel):
    name: str
    role: Role
    mask_area: int
    points: NDArray
    color: str | None = None


class SegmentResponse(StrictModel):
    nodes: list[NodeOut]
    gripper_source: str
    timing_ms: dict[str, float] = {}


def to_focus_objects(objects: list[ObjectIn]) -> list[FocusObject]:
    return [FocusObject(o.name, o.role) for o in objects]
