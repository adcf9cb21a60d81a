import numpy as np
import pytest

from cbfocus.graph.scene_graph import Edge, FrameMeta, Node, Role, SceneGraph
from cbfocus.graph.tensors import edge_bits, edges_from_bits, graph_arrays


def make_graph(rng, meta=None):
    nodes = [Node("gripper", Role.GRIPPER, rng.normal(size=(10, 3))),
             Node("red cube", Role.OBJECT, rng.normal(size=(10, 3))),
             Node("bin", Role.TARGET, rng.normal(size=(10, 3)))]
    edges = [Edge("red cube", "bin", "inside"), Edge("gripper", "red cube", "grasping")]
    return SceneGraph(nodes, edges, meta or FrameMeta("ep1", 3, "put the red cube into the bin"), np.arange(9.0))


def test_msgpack_roundtrip_and_digest(rng):
    g = make_graph(rng)
    back = SceneGraph.from_msgpack(g.to_msgpack())
    assert back.names == g.names and back.edges == g.edges and back.meta == g.meta
    np.testing.assert_array_equal(back.node("bin").points, g.node("bin").points)
    assert back.digest() == g.digest()
    # metadata does not change the content digest; points, edges and state do
    other_meta = SceneGraph(g.nodes, g.edges, FrameMeta("ep2", 9), g.robot_state)
    assert other_meta.digest() == g.digest()
    moved = make_graph(np.random.default_rng(1))
    assert moved.digest() != g.digest()
    fewer = SceneGraph(g.nodes, g.edges[:1], g.meta, g.robot_state)
    assert fewer.digest() != g.digest()
    st = SceneGraph(g.nodes, g.edges, g.meta, g.robot_state + 1)
    assert st.digest() != g.digest()


def test_validation():
    p = np.zeros((4, 3))
    with pytest.raises(ValueError, match="unique"):
        SceneGraph([Node("a", "object", p), Node("a", "object", p)])
    with pytest.raises(ValueError, match="unknown node"):
        SceneGraph([Node("a", "object", p)], [Edge("a", "b", "on")])
    with pytest.raises(ValueError, match="NaN"):
        Node("a", "object", np.full((2, 3), np.nan))
    with pytest.raises(ValueError):
        Node("a", "wizard", p)
    with pytest.raises(ValueError, match="missing field"):
        SceneGraph.from_dict({"nodes": [{"name": "a"}]})
    with pytest.raises(ValueError, match="format"):
        SceneGraph.from_dict({"format": 99, "nodes": []})


def test_subgraph_and_arrays(rng):
    g = make_graph(rng)
    sub = g.subgraph(["gripper", "red cube"])
    assert sub.names == ["gripper", "red cube"]
    assert [(e.src, e.dst) for e in sub.edges] == [("gripper", "red cube")]
    arr = graph_arrays(g, max_nodes=5, points_per_node=10)
    assert arr["points"].shape == (5, 10, 3) and arr["node_mask"].tolist() == [1, 1, 1, 0, 0]
    assert arr["roles"][:3].tolist() == [0, 1, 2]
    assert arr["edges"][1, 2, 1] == 1 and arr["edges"][0, 1, 0] == 1 and arr["edges"].sum() == 2
    np.testing.assert_array_equal(edges_from_bits(edge_bits(arr["edges"])), arr["edges"])
    with pytest.raises(ValueError, match="at most"):
        graph_arrays(g, max_nodes=2, points_per_node=10)
