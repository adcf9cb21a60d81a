from __future__ import annotations

from pydantic import Field

from cbfocus.relations.vocab import Relation
from services.common.protocol import NDArray, StrictModel


class ObjectCloudIn(StrictModel):
    name: str = Field(min_length=1, max_length=128)
    points: NDArray = Field(description="(P, 3) float world points")


class GripperStateIn(StrictModel):
    position: list[float] = Field(min_length=3, max_length=3)
    width: float = Field(0.08, ge=0, le=0.2)
    closing: bool = False


class RelationsRequest(StrictModel):
    objects: list[ObjectCloudIn] = Field(min_length=1, max_length=16)
    gripper: GripperStateIn | None = None
    goals: dict[str, list[float]] = Field(default_factory=dict, description="object -> straight-line goal point")
    rgb: NDArray | None = Field(None, description="(H, W, 3) uint8, for the vlm backend")


class EdgeOut(StrictModel):
    src: str
    dst: str
    relation: Relation


class RelationsResponse(StrictModel):
    edges: list[EdgeOut]
    backend: str
    fallback_reason: str | None = None
    timing_ms: dict[str, float] = {}
