"""The focused scene graph: typed nodes and relation edges for one frame."""

from cbfocus.graph.scene_graph import Edge, FrameMeta, Node, Role, SceneGraph, ROLES

__all__ = ["Edge", "FrameMeta", "Node", "Role", "SceneGraph", "ROLES"]
