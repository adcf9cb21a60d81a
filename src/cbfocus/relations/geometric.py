"""Geometric relation inference from object clouds and the gripper state.

All tests use axis-aligned bounding boxes (AABBs) of the object clouds, world frame with
z up. Thresholds (metres) are fields of :class:`GeometricThresholds`:

* ``grasping(gripper, o)``: the gripper is closing, its opening is at most
  ``grasp_max_width`` and at least ``grasp_min_width`` (fingers stopped by an object) and the
  TCP lies inside o's AABB grown by ``grasp_margin``.
* ``inside(a, b)``: a's centroid is inside b's footprint shrunk by ``inside_margin``, a's
  bottom is no lower than ``contact_tol`` below b's bottom, a's centroid is below b's top,
  and b's footprint is larger than a's.
* ``on(a, b)``: a's centroid is over b's footprint grown by ``on_margin`` (or b's over a's:
  a lower object mostly hidden by the one on it shows only a sliver) and a's bottom
  is within ``contact_tol`` plus ``contact_rel_tol`` of a's visible height of b's top (not
  inside). The relative part is for round objects seen from above: a camera does not see the
  lower part of a resting sphere, so its lowest visible point lies above the surface.
* ``above(a, b)``: the same footprint test as ``on`` and a's bottom
  is more than ``contact_tol`` above b's top.
* ``next_to(a, b)`` (both directions): the horizontal gap between the AABBs is below
  ``next_to_gap`` and their vertical extents overlap, none of the above holding.
* ``blocking(o, b)``: o (not b, not the gripper) intersects the straight corridor of b
  towards its goal (``RelationQuery.goals``), of half-width half b's horizontal size plus
  ``block_clearance``; without a goal, the corridor from the gripper TCP to b when
  ``reach_blocking`` is on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbfocus.graph.scene_graph import Edge
from cbfocus.relations.base import GripperState, ObjectCloud, RelationQuery, RelationResult
from cbfocus.relations.vocab import Relation


@dataclass(frozen=True)
class GeometricThresholds:
    grasp_margin: float = 0.015
    grasp_min_width: float = 0.004
    grasp_max_width: float = 0.075
    inside_margin: float = 0.005
    on_margin: float = 0.005
    contact_tol: float = 0.012
    contact_rel_tol: float = 0.25
    next_to_gap: float = 0.05
    block_clearance: float = 0.01
    reach_blocking: bool = False

    def fingers_stopped(self, g: GripperState) -> bool:
        """The gripper is closing and its opening lies in the grasp range: fingers stopped by an
        object (``grasping``'s first test, and the planner's ``hand_empty`` check)."""
        return g.closing and self.grasp_min_width <= g.width <= self.grasp_max_width


class _Box:
    __slots__ = ("lo", "hi", "c")

    def __init__(self, pts: np.ndarray) -> None:
        if len(pts) == 0:
            raise ValueError("an object cloud is empty")
        self.lo = pts.min(axis=0)
        self.hi = pts.max(axis=0)
        self.c = pts.mean(axis=0)

    def over(self, xy: np.ndarray, margin: float) -> bool:
        return bool(np.all(xy >= self.lo[:2] - margin) and np.all(xy <= self.hi[:2] + margin))

    @property
    def area(self) -> float:
        s = self.hi[:2] - self.lo[:2]
        return float(s[0] * s[1])


def _seg_dist_xy(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance in the table plane of each point to segment a-b."""
    p, a, b = points[:, :2], a[:2], b[:2]
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(len(p)) if denom < 1e-12 else np.clip((p - a) @ ab / denom, 0.0, 1.0)
    proj = a + t[:, None] * ab
    return np.linalg.norm(p - proj, axis=1), t


class GeometricRelations:
    name = "geometric"

    def __init__(self, thresholds: GeometricThresholds | None = None) -> None:
        self.th = thresholds or GeometricThresholds()

    def pair(self, a: _Box, b: _Box) -> Relation | None:
        """The strongest vertical relation of a with respect to b (inside > on > above)."""
        th = self.th
        if (b.over(a.c[:2], -th.inside_margin) and a.lo[2] >= b.lo[2] - th.contact_tol
                and a.c[2] < b.hi[2] and b.area > a.area):
            return Relation.INSIDE
        # over each other: a's centroid over b's footprint, or b's over a's (b seen as a sliver
        # under a, its top hidden by a, has a footprint a's centroid may miss by a hair)
        if b.over(a.c[:2], th.on_margin) or a.over(b.c[:2], th.on_margin):
            tol = th.contact_tol + th.contact_rel_tol * float(a.hi[2] - a.lo[2])
            if abs(a.lo[2] - b.hi[2]) <= tol:
                return Relation.ON
            if a.lo[2] > b.hi[2] + tol:
                return Relation.ABOVE
        return None

    def infer(self, query: RelationQuery) -> RelationResult:
        th = self.th
        objs: list[ObjectCloud] = query.objects
        boxes = {o.name: _Box(o.points) for o in objs}
        edges: set[Edge] = set()
        names = [o.name for o in objs]
        for i, a in enumerate(names):
            for j, b in enumerate(names):
                if i == j:
                    continue
                rel = self.pair(boxes[a], boxes[b])
                if rel is not None:
                    edges.add(Edge(a, b, rel))
        vertical = {(e.src, e.dst) for e in edges} | {(e.dst, e.src) for e in edges}
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                if (a, b) in vertical:
                    continue
                A, B = boxes[a], boxes[b]
                gap = np.maximum(0.0, np.maximum(A.lo[:2] - B.hi[:2], B.lo[:2] - A.hi[:2]))
                z_overlap = min(A.hi[2], B.hi[2]) - max(A.lo[2], B.lo[2]) > 0
                if float(np.linalg.norm(gap)) < th.next_to_gap and z_overlap:
                    edges.add(Edge(a, b, Relation.NEXT_TO))
                    edges.add(Edge(b, a, Relation.NEXT_TO))
        g = query.gripper
        if g is not None:
            if th.fingers_stopped(g):
                for n in names:
                    B = boxes[n]
                    if np.all(g.position >= B.lo - th.grasp_margin) and np.all(g.position <= B.hi + th.grasp_margin):
                        edges.add(Edge(g.name, n, Relation.GRASPING))
        for b in names:
            start = boxes[b].c
            if b in query.goals:
                end = np.asarray(query.goals[b], dtype=np.float32).reshape(3)
            elif g is not None and th.reach_blocking:
                start, end = g.position, boxes[b].c
            else:
                continue
            half = 0.5 * float(np.max(boxes[b].hi[:2] - boxes[b].lo[:2])) + th.block_clearance
            for o in objs:
                if o.name == b or any(e.src == o.name and e.dst == b and e.relation in (Relation.ON, Relation.INSIDE)
                                      for e in edges):
                    continue
                d, t = _seg_dist_xy(o.points, start, end)
                # the part of o inside the corridor, excluding b's own start footprint
                hit = (d < half) & (t > 0.0)
                if hit.any() and not (boxes[b].over(o.points[hit][:, :2].mean(0), 0.0)):
                    edges.add(Edge(o.name, b, Relation.BLOCKING))
        edges_sorted = sorted(edges, key=lambda e: (e.src, e.dst, e.relation.value))
        return RelationResult(edges=edges_sorted, backend=self.name)
