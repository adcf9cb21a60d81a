"""Scene graphs as padded arrays for the network (numpy only).

For a graph with up to ``max_nodes`` nodes of ``P`` points:

* ``points``  (N, P, 3) float32, zero for padding
* ``node_mask`` (N,) bool
* ``roles``   (N,) int64, index into :data:`cbfocus.graph.scene_graph.ROLES`
* ``edges``   (N, N, R) float32 multi-hot, ``edges[s, d, r] = 1`` iff ``src s <r> dst d``
"""

from __future__ import annotations

import numpy as np

from cbfocus.graph.scene_graph import ROLES, SceneGraph
from cbfocus.perception.fps import farthest_point_sample
from cbfocus.relations.vocab import RELATIONS

NUM_RELATIONS = len(RELATIONS)
_ROLE_INDEX = {r: i for i, r in enumerate(ROLES)}
_REL_INDEX = {r: i for i, r in enumerate(RELATIONS)}


def graph_arrays(graph: SceneGraph, max_nodes: int, points_per_node: int) -> dict[str, np.ndarray]:
    n = len(graph.nodes)
    if n == 0:
        raise ValueError("a scene graph needs at least one node")
    if n > max_nodes:
        raise ValueError(f"scene graph has {n} nodes, the model takes at most {max_nodes}")
    pts = np.zeros((max_nodes, points_per_node, 3), np.float32)
    mask = np.zeros(max_nodes, bool)
    roles = np.zeros(max_nodes, np.int64)
    edges = np.zeros((max_nodes, max_nodes, NUM_RELATIONS), np.float32)
    index = {}
    for i, node in enumerate(graph.nodes):
        p = node.points
        if len(p) != points_per_node:
            p = farthest_point_sample(p, points_per_node)
        pts[i] = p
        mask[i] = True
        roles[i] = _ROLE_INDEX[node.role]
        index[node.name] = i
    for e in graph.edges:
        edges[index[e.src], index[e.dst], _REL_INDEX[e.relation]] = 1.0
    return {"points": pts, "node_mask": mask, "roles": roles, "edges": edges}


def edge_bits(edges: np.ndarray) -> np.ndarray:
    """Multi-hot (..., N, N, R) -> bitmask (..., N, N) uint32 (compact storage)."""
    w = (1 << np.arange(edges.shape[-1], dtype=np.uint32))
    return (edges.astype(np.uint32) * w).sum(-1).astype(np.uint32)


def edges_from_bits(bits: np.ndarray, num_relations: int = NUM_RELATIONS) -> np.ndarray:
    return ((bits[..., None] >> np.arange(num_relations, dtype=np.uint32)) & 1).astype(np.float32)
