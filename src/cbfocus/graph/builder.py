"""Focus: build the scene graph of a sub-goal's relevant objects from RGB-D frames.

segment (per camera) -> lift masked depth to world points (fused over cameras) ->
farthest point sampling -> nodes; relation backend -> edges. This is the one path from
observations to graphs: the services and the dataset conversion both call it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbfocus.graph.scene_graph import FrameMeta, Node, Role, SceneGraph
from cbfocus.perception.camera import Camera, depth_to_points
from cbfocus.perception.fps import farthest_point_sample
from cbfocus.perception.gripper import gripper_model_points
from cbfocus.perception.segment import Segmenter, SegmentationError, id_mask
from cbfocus.relations.base import GripperState, ObjectCloud, RelationBackend, RelationQuery, RelationResult

GRIPPER = "gripper"


class FocusError(ValueError):
    """The focused graph cannot be built (e.g. an object is not visible in any camera)."""


@dataclass
class CameraFrame:
    depth: np.ndarray
    camera: Camera
    rgb: np.ndarray | None = None
    extras: dict[str, Any] = field(default_factory=dict)  # segmentation, id_to_name, boxes


@dataclass
class FocusObject:
    name: str
    role: Role = Role.OBJECT

    def __post_init__(self) -> None:
        self.role = Role(self.role)


@dataclass
class Perception:
    nodes: list[Node]                    # gripper first (when included), then the objects in order
    masks: list[dict[str, np.ndarray]]   # per camera, per object name (gripper when segmented)


@dataclass
class BuildResult:
    graph: SceneGraph
    masks: list[dict[str, np.ndarray]]   # per camera, per object name (gripper included when segmented)
    relation_backend: str
    relation_fallback: str | None = None


class NodeMemory:
    """Object permanence over the frames of one episode.

    An object that no camera sees in a frame (under the hand, behind a wall) keeps the points
    it had when last seen; while the gripper grasped it in that last graph, the points follow
    the hand's motion rigidly (TCP pose then -> now). Such a node has ``mask_area == 0``.
    After ``max_age`` frames unseen the memory gives up and the builder raises
    :class:`FocusError` as it does without memory. One memory per episode (or session).
    """

    def __init__(self, max_age: int = 60) -> None:
        self.max_age = max_age
        self._last: dict[str, tuple[np.ndarray, np.ndarray | None, bool, int]] = {}

    def remember(self, graph: SceneGraph, tcp_pose: np.ndarray | None) -> None:
        for n in graph.nodes:
            if n.role == Role.GRIPPER:
                continue
            age = 0 if n.mask_area > 0 else self._last.get(n.name, (None, None, False, 0))[3] + 1
            self._last[n.name] = (n.points, None if tcp_pose is None else np.asarray(tcp_pose, np.float64),
                                  graph.has(GRIPPER, "grasping", n.name), age)

    def recall(self, name: str, tcp_pose: np.ndarray | None) -> np.ndarray | None:
        if name not in self._last:
            return None
        pts, tcp0, grasped, age = self._last[name]
        if age >= self.max_age:
            return None
        if grasped and tcp0 is not None and tcp_pose is not None:
            T = np.asarray(tcp_pose, np.float64) @ np.linalg.inv(tcp0)
            pts = (pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        return pts

    def clear(self) -> None:
        self._last.clear()


class GraphBuilder:
    def __init__(self, segmenter: Segmenter, relations: RelationBackend, points_per_node: int = 100,
                 seed: int = 0, gripper_links: tuple[str, ...] = ("panda_hand", "panda_leftfinger", "panda_rightfinger"),
                 include_gripper: bool = True) -> None:
        self.segmenter = segmenter
        self.relations = relations
        self.points_per_node = points_per_node
        self.seed = seed
        self.gripper_links = gripper_links
        self.include_gripper = include_gripper

    def _gripper_points(self, frames: list[CameraFrame], masks_out: list[dict[str, np.ndarray]],
                        tcp_pose: np.ndarray | None, width: float) -> np.ndarray:
        pts = []
        for f, masks in zip(frames, masks_out):
            id_map = f.extras.get("id_to_name") or {}
            known = {str(v).lower() for v in id_map.values()}
            links = [link for link in self.gripper_links if link.lower() in known]
            if links and f.extras.get("segmentation") is not None:
                lm = self.segmenter_links(f, links)
                masks[GRIPPER] = lm
                pts.append(depth_to_points(f.depth, f.camera, lm))
        cloud = np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)
        if len(cloud) >= 8:
            return cloud
        if tcp_pose is None:
            raise FocusError("gripper points need hand-link segmentation or the TCP pose")
        return gripper_model_points(tcp_pose, width, n=self.points_per_node, seed=self.seed)

    @staticmethod
    def segmenter_links(frame: CameraFrame, links: list[str]) -> np.ndarray:
        seg = np.asarray(frame.extras["segmentation"])
        if seg.ndim == 3:
            seg = seg[..., 0]
        wanted = {link.lower() for link in links}
        ids = [int(k) for k, v in frame.extras["id_to_name"].items() if str(v).lower() in wanted]
        return id_mask(seg, ids)

    def perceive(self, frames: list[CameraFrame], objects: list[FocusObject], *,
                 tcp_pose: np.ndarray | None = None, gripper_width: float = 0.08,
                 memory: NodeMemory | None = None) -> Perception:
        """Segment, lift, fuse and sample: the nodes (gripper first) and the masks."""
        if not frames:
            raise FocusError("at least one camera frame is needed")
        names = [o.name for o in objects]
        if len(set(names)) != len(names):
            raise FocusError(f"object names repeat: {names}")
        if GRIPPER in names:
            raise FocusError(f"{GRIPPER!r} is reserved for the gripper node")
        masks_out: list[dict[str, np.ndarray]] = []
        clouds: dict[str, list[np.ndarray]] = {n: [] for n in names}
        areas = dict.fromkeys(names, 0)
        for f in frames:
            masks = self.segmenter.segment(f.rgb, f.depth, names, f.extras)
            masks_out.append(dict(masks))
            for n in names:
                m = np.asarray(masks[n], bool)
                areas[n] += int(m.sum())
                clouds[n].append(depth_to_points(f.depth, f.camera, m))
        nodes: list[Node] = []
        if self.include_gripper:
            gp = self._gripper_points(frames, masks_out, tcp_pose, gripper_width)
            nodes.append(Node(GRIPPER, Role.GRIPPER, farthest_point_sample(gp, self.points_per_node, self.seed)))
        for o in objects:
            cloud = np.concatenate(clouds[o.name])
            if len(cloud) == 0 and memory is not None:
                recalled = memory.recall(o.name, tcp_pose)
                if recalled is not None:
                    nodes.append(Node(o.name, o.role, recalled, mask_area=0))
                    continue
            if len(cloud) == 0:
                raise FocusError(f"object {o.name!r} is not visible in any camera (no valid depth in its mask)")
            sampled = farthest_point_sample(cloud, self.points_per_node, self.seed)
            nodes.append(Node(o.name, o.role, sampled, mask_area=areas[o.name]))
        return Perception(nodes, masks_out)

    def build(self, frames: list[CameraFrame], objects: list[FocusObject], *,
              gripper: GripperState | None = None, tcp_pose: np.ndarray | None = None,
              robot_state: np.ndarray | None = None, meta: FrameMeta | None = None,
              goals: dict[str, np.ndarray] | None = None, memory: NodeMemory | None = None) -> BuildResult:
        width = gripper.width if gripper is not None else 0.08
        p = self.perceive(frames, objects, tcp_pose=tcp_pose, gripper_width=width, memory=memory)
        res = infer_edges(self.relations, p.nodes, gripper if self.include_gripper else None, goals, frames[0].rgb)
        graph = SceneGraph(nodes=p.nodes, edges=res.edges, meta=meta or FrameMeta(), robot_state=robot_state)
        if memory is not None:
            memory.remember(graph, tcp_pose)
        return BuildResult(graph, p.masks, res.backend, res.fallback_reason)


def infer_edges(backend: RelationBackend, nodes: list[Node], gripper: GripperState | None = None,
                goals: dict[str, np.ndarray] | None = None, rgb: np.ndarray | None = None) -> RelationResult:
    """Relations among the object nodes (and the gripper), keeping only edges between ``nodes``."""
    objs = [ObjectCloud(n.name, n.points) for n in nodes if n.role != Role.GRIPPER]
    if gripper is not None:
        gripper = GripperState(gripper.position, gripper.width, gripper.closing, GRIPPER)
    res = backend.infer(RelationQuery(objects=objs, gripper=gripper, goals=dict(goals or {}), rgb=rgb))
    keep = {n.name for n in nodes}
    res.edges = [e for e in res.edges if e.src in keep and e.dst in keep]
    return res


__all__ = ["BuildResult", "CameraFrame", "FocusError", "FocusObject", "GraphBuilder", "GRIPPER", "NodeMemory", "Perception",
           "SegmentationError", "infer_edges"]
