"""Typed scene graph with a stable content digest and msgpack serialization."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Iterable

import msgpack
import numpy as np

from cbfocus import wire
from cbfocus.relations.vocab import Relation


class Role(str, Enum):
    GRIPPER = "gripper"
    OBJECT = "object"
    TARGET = "target"
    TOOL = "tool"
    OBSTACLE = "obstacle"


ROLES: tuple[Role, ...] = tuple(Role)

GRAPH_FORMAT = 1


@dataclass
class Node:
    """One focused object: its name, its role in the sub-goal and its world-frame points."""

    name: str
    role: Role
    points: np.ndarray  # (P, 3) float32, world frame, metres
    mask_area: int = 0  # pixels in the segmentation mask(s), 0 when unknown
    color: str | None = None  # colour word seen in the image (scene descriptions for planning)

    def __post_init__(self) -> None:
        self.role = Role(self.role)
        pts = np.asarray(self.points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"node {self.name!r}: points must have shape (P, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError(f"node {self.name!r}: points contain NaN or inf")
        self.points = pts

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0) if len(self.points) else np.zeros(3, np.float32)


@dataclass(frozen=True)
class Edge:
    """A typed, directed relation: ``src <relation> dst``."""

    src: str
    dst: str
    relation: Relation

    def __post_init__(self) -> None:
        object.__setattr__(self, "relation", Relation.parse(self.relation))


@dataclass
class FrameMeta:
    episode_id: str = ""
    frame: int = 0
    sub_goal: str = ""
    timestamp: float = 0.0


@dataclass
class SceneGraph:
    nodes: list[Node]
    edges: list[Edge] = field(default_factory=list)
    meta: FrameMeta = field(default_factory=FrameMeta)
    robot_state: np.ndarray | None = None  # (S,) joint state; node features depend on it

    def __post_init__(self) -> None:
        names = [n.name for n in self.nodes]
        if len(set(names)) != len(names):
            raise ValueError(f"node names must be unique, got {names}")
        known = set(names)
        for e in self.edges:
            if e.src not in known or e.dst not in known:
                raise ValueError(f"edge {e.src}->{e.dst} ({e.relation.value}) names an unknown node")
            if e.src == e.dst:
                raise ValueError(f"edge {e.src}->{e.dst}: self relations are not allowed")
        # one copy of each (src, dst, relation)
        self.edges = sorted(set(self.edges), key=lambda e: (e.src, e.dst, e.relation.value))
        if self.robot_state is not None:
            self.robot_state = np.asarray(self.robot_state, dtype=np.float32).reshape(-1)

    # ---- access -------------------------------------------------------------------------
    def node(self, name: str) -> Node:
        for n in self.nodes:
            if n.name == name:
                return n
        raise KeyError(f"no node named {name!r}; nodes are {[n.name for n in self.nodes]}")

    @property
    def names(self) -> list[str]:
        return [n.name for n in self.nodes]

    def has(self, src: str, relation: "Relation | str", dst: str) -> bool:
        rel = Relation.parse(relation)
        return any(e.src == src and e.dst == dst and e.relation == rel for e in self.edges)

    def subgraph(self, names: Iterable[str]) -> "SceneGraph":
        """The focused sub-graph on ``names`` (in that order) with the edges among them."""
        keep = list(names)
        nodes = [self.node(n) for n in keep]
        ks = set(keep)
        edges = [e for e in self.edges if e.src in ks and e.dst in ks]
        return SceneGraph(nodes=nodes, edges=edges, meta=self.meta, robot_state=self.robot_state)

    # ---- serialization ------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": GRAPH_FORMAT,
            "nodes": [
                {"name": n.name, "role": n.role.value, "points": n.points, "mask_area": int(n.mask_area),
                 **({"color": n.color} if n.color else {})}
                for n in self.nodes
            ],
            "edges": [{"src": e.src, "dst": e.dst, "relation": e.relation.value} for e in self.edges],
            "meta": {"episode_id": self.meta.episode_id, "frame": int(self.meta.frame),
                     "sub_goal": self.meta.sub_goal, "timestamp": float(self.meta.timestamp)},
            "robot_state": self.robot_state,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SceneGraph":
        if not isinstance(d, dict):
            raise ValueError("a scene graph must be a mapping")
        fmt = d.get("format", GRAPH_FORMAT)
        if fmt != GRAPH_FORMAT:
            raise ValueError(f"scene graph format {fmt} is not supported (this library reads {GRAPH_FORMAT})")
        try:
            nodes = [Node(name=str(n["name"]), role=Role(n["role"]), points=n["points"],
                          mask_area=int(n.get("mask_area", 0)), color=n.get("color")) for n in d["nodes"]]
            edges = [Edge(str(e["src"]), str(e["dst"]), Relation.parse(e["relation"])) for e in d.get("edges", [])]
            meta = FrameMeta(**(d.get("meta") or {}))
        except KeyError as exc:
            raise ValueError(f"scene graph is missing field {exc.args[0]!r}") from None
        except TypeError as exc:
            raise ValueError(f"scene graph has a malformed field: {exc}") from None
        rs = d.get("robot_state")
        return cls(nodes=nodes, edges=edges, meta=meta, robot_state=None if rs is None else np.asarray(rs))

    def summary(self) -> dict[str, list[dict]]:
        """What to draw of the graph: each node's name, role, centroid (None without points),
        point count, mask area and whether node memory carried it (an object no camera showed in
        this frame: its points are from the frame it was last seen in), and the edges as (src,
        relation, dst)."""
        return {"nodes": [{"name": n.name, "role": n.role.value, "points": len(n.points), "mask_area": int(n.mask_area),
                           "from_memory": n.role != Role.GRIPPER and int(n.mask_area) == 0,
                           "centroid": [round(float(x), 4) for x in n.points.mean(0)] if len(n.points) else None}
                          for n in self.nodes],
                "edges": [{"src": e.src, "relation": e.relation.value, "dst": e.dst} for e in self.edges]}

    def to_msgpack(self) -> bytes:
        return wire.packb(self.to_dict())

    @classmethod
    def from_msgpack(cls, data: bytes) -> "SceneGraph":
        return cls.from_dict(wire.unpackb(data))

    # ---- content digest -----------------------------------------------------------------
    def digest(self) -> str:
        """SHA-256 over the content (nodes in order, points, edges, robot state), not the
        frame metadata: two frames with the same content share cache entries."""
        h = hashlib.sha256()
        h.update(b"cbfocus-graph-v1")
        for n in self.nodes:
            h.update(msgpack.packb([n.name, n.role.value, list(n.points.shape)] + ([n.color] if n.color else [])))
            h.update(np.ascontiguousarray(n.points, dtype="<f4").tobytes())
        for e in self.edges:
            h.update(msgpack.packb([e.src, e.dst, e.relation.value]))
        if self.robot_state is not None:
            h.update(b"state")
            h.update(np.ascontiguousarray(self.robot_state, dtype="<f4").tobytes())
        return h.hexdigest()
