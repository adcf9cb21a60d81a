"""Completion predicates over scene graphs (JSON-friendly, typed).

A predicate is one of:

* ``{"kind": "relation", "src": a, "relation": r, "dst": b, "negate": false}``: the graph
  holds (or, negated, lacks) the edge ``a <r> b``;
* ``{"kind": "region", "node": a, "center": [x, y], "radius": m}``: a's centroid lies within
  ``radius`` of ``center`` in the table plane;
* ``{"kind": "displaced", "node": a, "direction": [dx, dy, dz], "distance": m}``: a's centroid
  has moved at least ``distance`` along ``direction`` since the sub-goal started;
* ``{"kind": "still", "node": a, "tolerance": m}``: a's centroid has moved less than
  ``tolerance`` in the table plane since the sub-goal started (an obstacle left in place);
* ``{"kind": "within", "node": a, "target": b}``: a's centroid lies, in the table plane,
  inside the convex hull of b's points, those of the sub-goal's start and the current ones
  together (the object hides part of its target once on it). Stricter than ``on``, whose
  footprint is b's box grown by a margin: the box of a turned ellipse reaches well past it;
* ``{"kind": "hand_empty"}``: the fingers hold nothing: the gripper is open, or closed on
  nothing (narrower than ``min_width``). It reads the gripper's own state, not the graph: a
  hand that holds a tool hides most of it, and the ``grasping`` edge, which needs the TCP inside
  the box of the visible points, may drop out while the tool is still held. Without a gripper
  state it holds (there is nothing to check);
* ``{"kind": "all", "of": [...]}`` / ``{"kind": "any", "of": [...]}``.
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cbfocus.graph.scene_graph import SceneGraph
from cbfocus.relations.base import GripperState
from cbfocus.relations.geometric import GeometricThresholds
from cbfocus.relations.vocab import Relation


class _P(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RelationPredicate(_P):
    kind: Literal["relation"] = "relation"
    src: str
    relation: Relation
    dst: str
    negate: bool = False

    def holds(self, g: SceneGraph, start: SceneGraph | None, gripper: GripperState | None = None) -> bool:
        return g.has(self.src, self.relation, self.dst) != self.negate

    def nodes(self) -> set[str]:
        return {self.src, self.dst}


class RegionPredicate(_P):
    kind: Literal["region"] = "region"
    node: str
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.05

    def holds(self, g: SceneGraph, start: SceneGraph | None, gripper: GripperState | None = None) -> bool:
        c = g.node(self.node).centroid
        return float(np.hypot(c[0] - self.center[0], c[1] - self.center[1])) <= self.radius

    def nodes(self) -> set[str]:
        return {self.node}


class DisplacedPredicate(_P):
    kind: Literal["displaced"] = "displaced"
    node: str
    direction: tuple[float, float, float]
    distance: float = 0.1

    def holds(self, g: SceneGraph, start: SceneGraph | None, gripper: GripperState | None = None) -> bool:
        if start is None:
            return False
        d = np.asarray(self.direction, np.float64)
        d /= max(np.linalg.norm(d), 1e-9)
        moved = g.node(self.node).centroid - start.node(self.node).centroid
        return float(moved @ d) >= self.distance

    def nodes(self) -> set[str]:
        return {self.node}


class StillPredicate(_P):
    kind: Literal["still"] = "still"
    node: str
    tolerance: float = 0.02

    def holds(self, g: SceneGraph, start: SceneGraph | None, gripper: GripperState | None = None) -> bool:
        if start is None:
            return False
        moved = g.node(self.node).centroid[:2] - start.node(self.node).centroid[:2]
        return float(np.hypot(moved[0], moved[1])) < self.tolerance

    def nodes(self) -> set[str]:
        return {self.node}


class WithinPredicate(_P):
    kind: Literal["within"] = "within"
    node: str
    target: str

    def holds(self, g: SceneGraph, start: SceneGraph | None, gripper: GripperState | None = None) -> bool:
        import cv2

        pts = [g.node(self.target).points]
        if start is not None and self.target in start.names:
            pts.append(start.node(self.target).points)
        xy = np.concatenate(pts)[:, :2].astype(np.float32)
        node = g.node(self.node)
        if len(xy) < 3 or len(node.points) == 0:
            return False
        hull = cv2.convexHull(xy.reshape(-1, 1, 2))
        c = node.centroid
        return cv2.pointPolygonTest(hull, (float(c[0]), float(c[1])), False) >= 0

    def nodes(self) -> set[str]:
        return {self.node, self.target}


class HandEmptyPredicate(_P):
    kind: Literal["hand_empty"] = "hand_empty"
    # the ``grasping`` relation's opening range: fingers stopped by an object
    min_width: float = GeometricThresholds.grasp_min_width
    max_width: float = GeometricThresholds.grasp_max_width

    def holds(self, g: SceneGraph, start: SceneGraph | None, gripper: GripperState | None = None) -> bool:
        if gripper is None:
            return True
        return not GeometricThresholds(grasp_min_width=self.min_width, grasp_max_width=self.max_width).fingers_stopped(gripper)

    def nodes(self) -> set[str]:
        return set()


class _Combination(_P):
    of: list["Predicate"]
    _combine = staticmethod(all)

    def holds(self, g: SceneGraph, start: SceneGraph | None, gripper: GripperState | None = None) -> bool:
        return self._combine(p.holds(g, start, gripper) for p in self.of)

    def nodes(self) -> set[str]:
        return set().union(*(p.nodes() for p in self.of))


class AllOf(_Combination):
    kind: Literal["all"] = "all"


class AnyOf(_Combination):
    kind: Literal["any"] = "any"
    _combine = staticmethod(any)


Predicate = Annotated[Union[RelationPredicate, RegionPredicate, DisplacedPredicate, StillPredicate, WithinPredicate,
                            HandEmptyPredicate, AllOf, AnyOf],
                      Field(discriminator="kind")]
AllOf.model_rebuild()
AnyOf.model_rebuild()


def rel(src: str, relation: str, dst: str, negate: bool = False) -> RelationPredicate:
    return RelationPredicate(src=src, relation=Relation.parse(relation), dst=dst, negate=negate)
