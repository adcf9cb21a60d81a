import numpy as np

from cbfocus.relations.base import GripperState, ObjectCloud, RelationQuery
from cbfocus.relations.geometric import GeometricRelations
from cbfocus.relations.vocab import Relation


def box(name, lo, hi, n=400, seed=0):
    rng = np.random.default_rng(seed)
    return ObjectCloud(name, rng.uniform(lo, hi, size=(n, 3)))


def rels(res):
    return {(e.src, e.relation.value, e.dst) for e in res.edges}


def test_inside_on_above_next_to():
    g = GeometricRelations()
    bin_ = box("bin", [-0.1, -0.1, 0.0], [0.1, 0.1, 0.08])
    cube_in = box("red cube", [-0.02, -0.02, 0.0], [0.02, 0.02, 0.04])
    base = box("base", [0.3, 0.0, 0.0], [0.34, 0.04, 0.04])
    top = box("top", [0.3, 0.0, 0.045], [0.34, 0.04, 0.085])
    hover = box("hover", [0.3, 0.0, 0.2], [0.34, 0.04, 0.24])
    near = box("near", [0.36, 0.0, 0.0], [0.40, 0.04, 0.04])
    far = box("far", [0.6, 0.5, 0.0], [0.64, 0.54, 0.04])
    r = rels(g.infer(RelationQuery([bin_, cube_in, base, top, hover, near, far])))
    assert ("red cube", "inside", "bin") in r
    assert ("bin", "inside", "red cube") not in r
    assert ("top", "on", "base") in r and ("top", "inside", "base") not in r
    assert ("hover", "above", "base") in r and ("hover", "above", "top") in r
    assert ("base", "next_to", "near") in r and ("near", "next_to", "base") in r
    assert not any("far" in (a, b) for a, _, b in r)
    assert ("red cube", "next_to", "bin") not in r  # inside wins over next_to



def test_on_a_cube_seen_as_a_sliver_under_another():
    """A cube under another, its top hidden, shows the camera only a strip of its side: the upper
    cube's centroid lies just outside that strip, the strip's centroid under the upper cube (the
    StackingGame layout of seed 10044). Side by side on the table, no such edge."""
    g = GeometricRelations()
    sliver = box("red cube", [-0.101, 0.097, 0.0], [-0.090, 0.137, 0.038])
    upper = box("green cube", [-0.100, 0.096, 0.041], [-0.060, 0.136, 0.081])
    assert not upper.points[:, 0].mean() <= -0.090 + 0.005   # outside the strip's footprint + margin
    r = rels(g.infer(RelationQuery([sliver, upper])))
    assert ("green cube", "on", "red cube") in r and ("red cube", "on", "green cube") not in r
    beside = box("blue cube", [-0.100, 0.096, 0.0], [-0.060, 0.136, 0.04])
    r = rels(g.infer(RelationQuery([sliver, beside])))
    assert not {rel for _, rel, _ in r} & {"on", "above", "inside"}

def test_grasping_needs_closing_fingers_on_the_object():
    g = GeometricRelations()
    cube = box("cube", [-0.02, -0.02, 0.0], [0.02, 0.02, 0.04])
    at = [0.0, 0.0, 0.02]
    held = rels(g.infer(RelationQuery([cube], GripperState(at, width=0.039, closing=True))))
    assert ("gripper", "grasping", "cube") in held
    open_ = rels(g.infer(RelationQuery([cube], GripperState(at, width=0.08, closing=False))))
    assert not any(rel == "grasping" for _, rel, _ in open_)
    closed_empty = rels(g.infer(RelationQuery([cube], GripperState(at, width=0.0, closing=True))))
    assert not any(rel == "grasping" for _, rel, _ in closed_empty)
    away = rels(g.infer(RelationQuery([cube], GripperState([0.2, 0, 0.02], width=0.039, closing=True))))
    assert not any(rel == "grasping" for _, rel, _ in away)


def test_blocking_on_the_straight_path():
    g = GeometricRelations()
    cube = box("blue cube", [0.18, -0.02, 0.0], [0.22, 0.02, 0.04])
    stick = box("stick", [0.08, -0.15, 0.0], [0.10, 0.15, 0.03])
    aside = box("aside", [0.08, 0.3, 0.0], [0.10, 0.4, 0.03])
    goal = {"blue cube": np.array([-0.1, 0.0, 0.02])}
    r = rels(g.infer(RelationQuery([cube, stick, aside], goals=goal)))
    assert ("stick", "blocking", "blue cube") in r
    assert ("aside", "blocking", "blue cube") not in r
    assert not any(rel == "blocking" for _, rel, _ in rels(g.infer(RelationQuery([cube, stick, aside]))))
    assert Relation.BLOCKING.value == "blocking"
