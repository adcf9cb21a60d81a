import numpy as np
import pytest
from pydantic import TypeAdapter

from cbfocus.graph.scene_graph import Edge, Node, Role, SceneGraph
from cbfocus.planner.completion import CompletionContext, default_detector
from cbfocus.planner.decompose import make_sub_goal
from cbfocus.planner.plan import Plan
from cbfocus.planner.predicates import Predicate, RegionPredicate, StillPredicate
from cbfocus.planner.skills import DISPLACEMENT, LATERAL, STILL
from cbfocus.relations.base import GripperState


def g(pos, edges=()):
    nodes = [Node(n, Role.OBJECT if n != "gripper" else Role.GRIPPER, np.asarray(p) + np.zeros((4, 3)))
             for n, p in pos.items()]
    return SceneGraph(nodes, [Edge(a, b, r) for a, r, b in edges])


def test_relation_predicate_and_release():
    sg = make_sub_goal("put_into_bin", obj="blue cube", bin="bin")
    det = default_detector()
    pos = {"gripper": [0, 0, 0.1], "blue cube": [0, 0, 0.02], "bin": [0, 0, 0.02]}
    held = g(pos, [("blue cube", "inside", "bin"), ("gripper", "grasping", "blue cube")])
    assert not det.check(CompletionContext(sg, held, None, 5)).done
    released = g(pos, [("blue cube", "inside", "bin")])
    r = det.check(CompletionContext(sg, released, None, 5))
    assert r.done and r.success and r.detector == "geometric"


def test_displacement_and_budget():
    sg = make_sub_goal("pull_cube_with_tool", obj="blue cube", tool="red tool")
    det = default_detector()
    start = g({"blue cube": [0.2, 0, 0.02], "red tool": [0.1, 0, 0.01]})
    now = g({"blue cube": [0.05, 0, 0.02], "red tool": [0.0, 0, 0.01]})
    assert det.check(CompletionContext(sg, now, start, 10)).success
    little = g({"blue cube": [0.15, 0, 0.02], "red tool": [0.0, 0, 0.01]})
    assert not det.check(CompletionContext(sg, little, start, 10)).done
    r = det.check(CompletionContext(sg, little, start, sg.step_budget))
    assert r.done and not r.success and r.detector == "step_budget"
    # a graph that lacks the sub-goal's nodes is not done (until the budget ends it)
    assert not det.check(CompletionContext(sg, g({"other": [0, 0, 0]}), start, 1)).done


def test_a_tool_held_out_of_sight_is_not_let_go():
    """The hand hides most of the tool it holds, and the ``grasping`` edge may drop out: the
    fingers' own state still tells the tool is held. Open fingers, or fingers closed on nothing,
    let the skill end."""
    sg = make_sub_goal("push_cube_with_stick", obj="green cube", tool="yellow tool")
    det = default_detector()
    start = g({"green cube": [0.0, 0, 0.02], "yellow tool": [-0.1, 0, 0.01]})
    now = g({"green cube": [0.12, 0, 0.02], "yellow tool": [-0.1, 0, 0.01]})     # no grasping edge
    tcp = np.zeros(3)
    on_the_stick = GripperState(tcp, width=0.025, closing=True)
    assert det.check(CompletionContext(sg, now, start, 10)).done                    # no hand state: the edge only
    assert not det.check(CompletionContext(sg, now, start, 10, gripper=on_the_stick)).done
    for free in (GripperState(tcp, width=0.08, closing=False), GripperState(tcp, width=0.001, closing=True)):
        assert det.check(CompletionContext(sg, now, start, 10, gripper=free)).success
    # a cube skill's release stays the graph's edge
    cube = make_sub_goal("put_into_bin", obj="blue cube", bin="bin")
    pos = {"gripper": [0, 0, 0.1], "blue cube": [0, 0, 0.02], "bin": [0, 0, 0.02]}
    assert det.check(CompletionContext(cube, g(pos, [("blue cube", "inside", "bin")]), None, 5,
                                       gripper=GripperState(tcp, width=0.04, closing=True))).done


def test_region_and_plan_json_roundtrip():
    assert RegionPredicate(node="red cube", radius=0.05).holds(g({"red cube": [0.03, 0.03, 0.02]}), None)
    plan = Plan(instruction="x", sub_goals=[make_sub_goal("lift_cube_to_center", obj="red cube", obstacle="green cube")])
    back = Plan.model_validate_json(plan.model_dump_json())
    assert back == plan
    start = g({"red cube": [0.15, 0.01, 0.02], "green cube": [0.08, 0.0, 0.02], "gripper": [0, 0, 0.3]})
    pred = back.sub_goals[0].predicate
    assert pred.holds(g({"red cube": [0.0, 0.01, 0.02], "green cube": [0.08, 0.0, 0.02], "gripper": [0, 0, 0.3]}), start)
    # the cube to avoid was pushed aside: the env's "while avoiding" fails, and so does the predicate
    assert not pred.holds(g({"red cube": [0.0, 0.01, 0.02], "green cube": [0.08, 0.05, 0.02], "gripper": [0, 0, 0.3]}),
                          start)


def test_still_predicate_and_json():
    p = StillPredicate(node="block", tolerance=0.02)
    start = g({"block": [0.1, 0.0, 0.02]})
    assert not p.holds(start, None)                                     # no start: nothing to compare with
    assert p.holds(g({"block": [0.11, 0.01, 0.05]}), start)             # 1.4 cm in the plane (height ignored)
    assert not p.holds(g({"block": [0.1, -0.025, 0.02]}), start)
    assert p.nodes() == {"block"}
    assert p.model_dump() == {"kind": "still", "node": "block", "tolerance": 0.02}
    assert TypeAdapter(Predicate).validate_json(p.model_dump_json()) == p


@pytest.mark.parametrize("skill,dx,dy", [("pull_around_obstacle_left", -1, 1), ("pull_around_obstacle_right", -1, -1),
                                         ("push_past_obstacle", 1, 1)])
def test_obstacle_skills_need_the_side_and_a_still_obstacle(skill, dx, dy):
    """Family 5: the cube moved 0.1 along the stroke and LATERAL to the skill's side, the
    obstacle (a focused node) left in place; the other pull side fails on the same graphs."""
    names = dict(obj="blue cube", tool="red tool", obstacle="pull obstacle")
    sg = make_sub_goal(skill, **names)
    assert "pull obstacle" in sg.predicate.nodes()
    det = default_detector()
    start = g({"blue cube": [0.15, 0.0, 0.02], "red tool": [-0.25, -0.25, 0.01], "pull obstacle": [-0.07, -0.05, 0.02]})

    def now(lateral, block_dx=0.0):
        return g({"blue cube": [0.15 + dx * (DISPLACEMENT + 0.01), dy * lateral, 0.02],
                  "red tool": [-0.25, -0.25, 0.01], "pull obstacle": [-0.07 + block_dx, -0.05, 0.02]})

    done = lambda graph, s=sg: det.check(CompletionContext(s, graph, start, 10)).done  # noqa: E731
    assert done(now(LATERAL + 0.01))
    assert not done(now(LATERAL - 0.01))                                # not far enough sideways
    assert not done(now(0.0))                                           # straight
    assert not done(now(LATERAL + 0.01, block_dx=STILL + 0.005))        # the obstacle knocked
    other = {"pull_around_obstacle_left": "pull_around_obstacle_right",
             "pull_around_obstacle_right": "pull_around_obstacle_left"}.get(skill)
    if other:
        assert not done(now(LATERAL + 0.01), make_sub_goal(other, **names))
    plan = Plan(instruction="x", sub_goals=[sg])
    back = Plan.model_validate_json(plan.model_dump_json())                 # the still predicate survives JSON
    assert back == plan and back.sub_goals[0].predicate.holds(now(LATERAL + 0.01), start)
