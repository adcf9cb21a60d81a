"""The relation-backend interface. The geometric backend implements it here; a VLM
backend (services) implements the same interface and may fall back to geometric."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from cbfocus.graph.scene_graph import Edge


@dataclass
class ObjectCloud:
    name: str
    points: np.ndarray  # (P, 3) world frame

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float32).reshape(-1, 3)


@dataclass
class GripperState:
    """Tool-centre-point position (world frame), finger opening in metres and the commanded
    gripper action (> 0 open, <= 0 close, as in ManiSkill's pd_joint_pos)."""

    position: np.ndarray
    width: float = 0.08
    closing: bool = False
    name: str = "gripper"

    def __post_init__(self) -> None:
        self.position = np.asarray(self.position, dtype=np.float32).reshape(3)


@dataclass
class RelationQuery:
    objects: list[ObjectCloud]
    gripper: GripperState | None = None
    # Optional straight-line goals: object name -> world point the object is meant to move to.
    # Used by ``blocking``.
    goals: dict[str, np.ndarray] = field(default_factory=dict)
    rgb: np.ndarray | None = None  # (H, W, 3) uint8, for image-based backends


@dataclass
class RelationResult:
    edges: list[Edge]
    backend: str
    fallback_reason: str | None = None  # set when a backend fell back to another


@runtime_checkable
class RelationBackend(Protocol):
    name: str

    def infer(self, query: RelationQuery) -> RelationResult: ...
