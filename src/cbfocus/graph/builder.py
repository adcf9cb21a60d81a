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
from cbfocus.perception.scene_points import EmptyWorkspace, sample_cloud, workspace_cloud
from cbfocus.perception.segment import Segmenter, SegmentationError, color_name, id_mask
from cbfocus.relations.base import GripperState, ObjectCloud, RelationBackend, RelationQuery, RelationResult

GRIPPER = "gripper"
SCENE = "scene"   # the one node of a "points" observation: the whole scene's cropped points


class FocusError(ValueError):
    """The focused graph cannot be built (e.g. an object is not visible in any camera);
    ``field``: the part of the observation at fault, where one is (``"gripper"``)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class FocusLost(FocusError):
    """An object seen earlier in the episode has been out of every camera's view for longer than
    the node memory carries it: the sub-goal that needs it cannot go on (its episode can)."""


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


def not_visible(name: str) -> str:
    return f"object {name!r} is not visible in any camera (no valid depth in its mask)"


class NodeMemory:
    """Object permanence over the frames of one episode.

    An object that no camera sees in a frame (under the hand, behind a wall) keeps the points
    it had when last seen; while the gripper held it in that last graph (grasping, with the TCP
    over its footprint), the points follow the hand's motion rigidly (TCP pose then -> now). Such a node has ``mask_area == 0``.
    After ``max_age`` frames unseen the memory gives up and raises :class:`FocusLost`; an object
    it never saw raises :class:`FocusError` as the builder does without memory. One memory per
    episode (or session).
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
                                  self._held(graph, n, tcp_pose), age)

    @staticmethod
    def _held(graph: SceneGraph, node: Node, tcp_pose: np.ndarray | None) -> bool:
        """Grasped and between the fingers: the TCP over the object's footprint (a closed hand
        pushing next to an object also reads as ``grasping``, but the object does not follow it)."""
        if tcp_pose is None or not graph.has(GRIPPER, "grasping", node.name) or len(node.points) == 0:
            return False
        xy = np.asarray(tcp_pose, np.float64)[:2, 3]
        lo, hi = node.points[:, :2].min(axis=0) - 0.005, node.points[:, :2].max(axis=0) + 0.005
        return bool(np.all(xy >= lo) and np.all(xy <= hi))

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

    def fill(self, nodes: list[Node], tcp_pose: np.ndarray | None) -> list[Node]:
        """``nodes`` with every empty node (no points: no camera saw it) recalled; raises
        :class:`FocusLost` for one seen before but unseen for ``max_age`` frames, and
        :class:`FocusError` for one never seen."""
        out = []
        for n in nodes:
            if len(n.points) == 0 and n.role != Role.GRIPPER:
                pts = self.recall(n.name, tcp_pose)
                if pts is None:
                    if n.name in self._last:
                        raise FocusLost(not_visible(n.name) + " and not seen in the last "
                                        f"{self.max_age} frames of the episode")
                    raise FocusError(not_visible(n.name) + " and not seen before in the episode")
                n = Node(n.name, n.role, pts, mask_area=0)
            out.append(n)
        return out

    def clear(self) -> None:
        self._last.clear()

    # ---- episode state (the planner keeps it in Redis between requests) ----------------------
    def to_dict(self) -> dict[str, Any]:
        return {"max_age": self.max_age, "objects": {
            k: {"points": p, "tcp": t, "grasped": g, "age": a} for k, (p, t, g, a) in self._last.items()}}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "NodeMemory":
        m = cls(**({"max_age": int(d["max_age"])} if d else {}))
        for k, v in ((d or {}).get("objects") or {}).items():
            m._last[str(k)] = (np.asarray(v["points"], np.float32), None if v["tcp"] is None else np.asarray(v["tcp"]),
                               bool(v["grasped"]), int(v["age"]))
        return m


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
            raise FocusError("the gripper node needs the TCP pose (gripper.tcp_pose) or the hand links in a frame's "
                             "segmentation: a position alone does not say how the hand is turned", "gripper")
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
                 memory: NodeMemory | None = None, missing: str = "raise",
                 scene: list[str] | None = None) -> Perception:
        """Segment, lift, fuse and sample: the nodes (gripper first) and the masks.

        ``scene``: the other objects the episode names, which a prompted segmenter lets compete
        with ``objects`` for pixels (:mod:`cbfocus.perception.segment`).

        An object no camera sees is recalled from ``memory`` when it can be; otherwise
        ``missing`` decides: ``"raise"`` (:class:`FocusError`), ``"empty"`` (a node with no
        points and ``mask_area == 0``, for a caller that keeps the memory itself) or ``"omit"``."""
        if missing not in ("raise", "empty", "omit"):
            raise ValueError(f"missing must be raise, empty or omit, got {missing!r}")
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
            masks = self.segmenter.segment(f.rgb, f.depth, names, f.extras, scene=scene)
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
            if len(cloud) == 0:
                if missing == "omit":
                    continue
                if missing == "raise" and memory is None:
                    raise FocusError(not_visible(o.name))
                nodes.append(Node(o.name, o.role, np.zeros((0, 3), np.float32), mask_area=0))
                continue
            sampled = farthest_point_sample(cloud, self.points_per_node, self.seed)
            nodes.append(Node(o.name, o.role, sampled, mask_area=areas[o.name]))
        if memory is not None:
            nodes = memory.fill(nodes, tcp_pose)
        return Perception(nodes, masks_out)

    def build(self, frames: list[CameraFrame], objects: list[FocusObject], *,
              gripper: GripperState | None = None, tcp_pose: np.ndarray | None = None,
              robot_state: np.ndarray | None = None, meta: FrameMeta | None = None,
              goals: dict[str, np.ndarray] | None = None, memory: NodeMemory | None = None,
              scene: list[str] | None = None) -> BuildResult:
        """The focused scene graph of ``objects``; ``scene``: the segmenter's prompt, as in :meth:`perceive`."""
        width = gripper.width if gripper is not None else 0.08
        p = self.perceive(frames, objects, tcp_pose=tcp_pose, gripper_width=width, memory=memory, scene=scene)
        res = infer_edges(self.relations, p.nodes, gripper if self.include_gripper else None, goals, frames[0].rgb)
        graph = SceneGraph(nodes=p.nodes, edges=res.edges, meta=meta or FrameMeta(), robot_state=robot_state)
        if memory is not None:
            memory.remember(graph, tcp_pose)
        return BuildResult(graph, p.masks, res.backend, res.fallback_reason)


class NoSegmenter:
    """What segments a ``points`` observation's frames: nothing (the store records its name)."""

    name = "none"


class ScenePointsBuilder:
    """The ``points`` observation (DP3's) in :class:`GraphBuilder`'s place: the whole scene's
    points inside the workspace box as one node (:data:`SCENE`), no segmentation and no edges.
    :meth:`build` takes the focus path's arguments and ignores the objects, so the data set's
    conversion and the episode runner call it as they call the focus path."""

    segmenter = NoSegmenter()
    include_gripper = False

    def __init__(self, lo, hi, points_per_node: int = 512, seed: int = 0) -> None:
        self.lo, self.hi = tuple(map(float, lo)), tuple(map(float, hi))
        self.points_per_node, self.seed = points_per_node, seed

    def node(self, frames: list[CameraFrame]) -> Node:
        """The one node of ``frames``' cropped points; :class:`FocusError` (field ``frames``) when the box is empty."""
        if not frames:
            raise FocusError("at least one camera frame is needed", "frames")
        try:
            cloud = workspace_cloud([f.depth for f in frames], [f.camera for f in frames], self.lo, self.hi)
        except EmptyWorkspace as exc:
            raise FocusError(str(exc), "frames") from None
        # mask_area: the pixels inside the box (every camera's), as a focused node counts its mask's
        return Node(SCENE, Role.OBJECT, sample_cloud(cloud, self.points_per_node, self.seed), mask_area=len(cloud))

    def build(self, frames: list[CameraFrame], objects: list[FocusObject] | None = None, *,
              robot_state: np.ndarray | None = None, meta: FrameMeta | None = None, **_focus) -> BuildResult:
        graph = SceneGraph(nodes=[self.node(frames)], edges=[], meta=meta or FrameMeta(), robot_state=robot_state)
        return BuildResult(graph, [], "none")


def perceive_scene(builder: GraphBuilder, frames: list[CameraFrame], names: list[str] | None = None, *,
                   tcp_pose: np.ndarray | None = None, gripper_width: float = 0.08) -> Perception:
    """The nodes (and masks) of every object of the observation (``names``, or those the segmenter finds in
    the frames: the segmenter's ``discover``), each with the colour it is seen in; the
    gripper first. Objects no camera sees are left out."""
    if names is None:
        discover = getattr(builder.segmenter, "discover", None)
        if discover is None:
            raise FocusError(f"the {builder.segmenter.name!r} segmenter cannot list a scene's objects: "
                             "pass the object names")
        names = []
        for f in frames:
            names += [n for n in discover(f.rgb, f.depth, f.extras) if n not in names and n != GRIPPER]
    p = builder.perceive(frames, [FocusObject(n) for n in names], tcp_pose=tcp_pose, gripper_width=gripper_width,
                         missing="omit")
    for node in p.nodes:
        px = [f.rgb[m[node.name]] for f, m in zip(frames, p.masks) if f.rgb is not None and node.name in m]
        if px and node.role != Role.GRIPPER:
            node.color = color_name(np.concatenate(px)[:, :3])
    return p


def describe(builder: GraphBuilder, frames: list[CameraFrame], names: list[str] | None = None, *,
             gripper: GripperState | None = None, tcp_pose: np.ndarray | None = None,
             robot_state: np.ndarray | None = None) -> SceneGraph:
    """An unfocused scene graph of the whole observation, for planning: :func:`perceive_scene`'s
    nodes and the relations among them (the gripper included)."""
    nodes = perceive_scene(builder, frames, names, tcp_pose=tcp_pose,
                           gripper_width=gripper.width if gripper is not None else 0.08).nodes
    res = infer_edges(builder.relations, nodes, gripper if builder.include_gripper else None, None, frames[0].rgb)
    return SceneGraph(nodes=nodes, edges=res.edges, robot_state=robot_state)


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
           "SCENE", "ScenePointsBuilder", "SegmentationError", "describe", "infer_edges", "perceive_scene"]
