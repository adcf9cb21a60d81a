"""Serving logic of the relation service: the geometric backend, or a VLM with fallback."""

from __future__ import annotations

import numpy as np

from cbfocus.graph.builder import infer_edges
from cbfocus.graph.scene_graph import Node, Role
from cbfocus.relations.base import GripperState
from services.common.backends import make_backend
from services.common.protocol import ServiceError, check_array, check_goals
from services.common.settings import StackSettings
from services.relations.protocol import EdgeOut, RelationsRequest, RelationsResponse


class RelationsServing:
    def __init__(self, settings: StackSettings) -> None:
        self.backend = make_backend(settings)

    def relations(self, req: RelationsRequest) -> RelationsResponse:
        names = [o.name for o in req.objects]
        if len(set(names)) != len(names) or "gripper" in names:
            raise ServiceError(422, "object names must be unique and not 'gripper'", "objects")
        nodes = []
        for i, o in enumerate(req.objects):
            pts = check_array(o.points, f"objects.{i}.points", dtypes=("float",), shape=(None, 3), finite=True)
            if len(pts) == 0:
                raise ServiceError(422, "an object cloud needs at least one point", f"objects.{i}.points")
            nodes.append(Node(o.name, Role.OBJECT, pts))
        gripper = None
        if req.gripper is not None:
            if not np.isfinite(req.gripper.position).all():
                raise ServiceError(422, "contains NaN or inf", "gripper.position")
            gripper = GripperState(np.asarray(req.gripper.position), req.gripper.width, req.gripper.closing)
            nodes.insert(0, Node("gripper", Role.GRIPPER, np.asarray([req.gripper.position], np.float32)))
        goals = check_goals(req.goals, names)
        rgb = None
        if req.rgb is not None:
            rgb = check_array(req.rgb, "rgb", dtypes=("uint8",), shape=(None, None, 3))
        res = infer_edges(self.backend, nodes, gripper, goals, rgb)
        return RelationsResponse(edges=[EdgeOut(src=e.src, dst=e.dst, relation=e.relation) for e in res.edges],
                                 backend=res.backend, fallback_reason=res.fallback_reason)
