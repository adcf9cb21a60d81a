import numpy as np
import pytest

from cbfocus.graph.scene_graph import Edge, Node, Role, SceneGraph
from cbfocus.planner.decompose import DecompositionError, RuleBasedDecomposer
from cbfocus.benchmark import FAMILIES
from cbfocus.planner.skills import SKILLS


def scene(names, edges=(), centroids=None):
    nodes = []
    for i, n in enumerate(["gripper", *names]):
        c = np.asarray((centroids or {}).get(n, [i * 0.1, 0, 0.02]))
        nodes.append(Node(n, Role.GRIPPER if n == "gripper" else Role.OBJECT, c + np.zeros((4, 3))))
    return SceneGraph(nodes, [Edge(a, b, r) for a, r, b in edges])


D = RuleBasedDecomposer()


def skills(plan):
    return [(g.skill, [o.name for o in g.objects]) for g in plan.sub_goals]


def test_thirteen_atomic_skills_in_five_families():
    assert len(SKILLS) == 13
    assert {s.family for s in SKILLS.values()} == set(FAMILIES)


def test_cube_out_and_in():
    p = D.decompose("Put the blue cube into the bin so that only the blue cube remains inside.")
    assert skills(p) == [("take_out_of_bin", ["red cube", "bin"]), ("put_into_bin", ["blue cube", "bin"])]
    assert p.sub_goals[0].text == "remove the red cube from the bin"
    s = scene(["red cube", "green cube", "blue cube", "bin"], [("green cube", "inside", "bin")])
    p2 = D.decompose("put the blue cube into the bin so that only the blue cube remains inside", s)
    assert skills(p2)[0] == ("take_out_of_bin", ["green cube", "bin"]) and len(p2.sub_goals) == 2


def test_sort_by_colour():
    p = D.decompose("put the three objects onto the ellipses of same color.")
    assert [g.skill for g in p.sub_goals] == ["place_apple_on_ellipse", "place_banana_on_ellipse", "place_cube_on_ellipse"]
    assert p.sub_goals[1].objects[1].name == "yellow ellipse"
    p2 = D.decompose("put the three objects onto the ellipses of same colour",
                     scene(["purple cube", "red apple", "red ellipse", "purple ellipse"]))
    # in the order of the skills (apple, banana, cube), as the benchmark scene tracks them
    assert skills(p2) == [("place_apple_on_ellipse", ["red apple", "red ellipse"]),
                          ("place_cube_on_ellipse", ["purple cube", "purple ellipse"])]


def test_sort_by_the_colours_seen():
    """Names without colour words (the benchmark's "apple", "banana"): the colour the scene
    description saw decides; a distractor has no sorting skill and is left alone."""
    g = scene(["banana", "distractor 0", "apple", "green cube", "red ellipse", "green ellipse", "yellow ellipse"])
    colours = {"banana": "yellow", "apple": "red", "distractor 0": "red", "red ellipse": "red",
               "green ellipse": "green", "yellow ellipse": "yellow", "green cube": "green"}
    for n in g.nodes:
        n.color = colours.get(n.name)
    p = D.decompose("put the three objects onto the ellipses of same color", g)
    assert skills(p) == [("place_apple_on_ellipse", ["apple", "red ellipse"]),
                         ("place_banana_on_ellipse", ["banana", "yellow ellipse"]),
                         ("place_cube_on_ellipse", ["green cube", "green ellipse"])]
    g.node("banana").color = None   # not seen in any colour: not sorted
    assert [s for s, _ in skills(D.decompose("put the three objects onto the ellipses of same color", g))] == \
        ["place_apple_on_ellipse", "place_cube_on_ellipse"]


def test_stacking_game_branches_on_the_scene():
    text = ("move the red cube to the center while avoiding the green cube, and then stack the purple cube "
            "on top of the red cube if there is no other cube on it.")
    p = D.decompose(text)
    assert skills(p) == [("lift_cube_to_center", ["red cube", "green cube"]), ("stack_cube", ["purple cube", "red cube"])]
    pre = p.sub_goals[1].precondition
    assert pre is not None and pre.holds(scene(["red cube", "green cube", "purple cube"]), None)
    stacked = scene(["red cube", "green cube", "purple cube"], [("green cube", "on", "red cube")])
    assert not pre.holds(stacked, None)
    p2 = D.decompose(text, stacked)
    assert skills(p2)[0] == ("push_stack_to_center", ["red cube", "green cube"])


def test_tools_and_obstacles():
    p = D.decompose("pull back the blue cube with red tool and push away the green cube with yellow tool")
    assert skills(p) == [("pull_cube_with_tool", ["blue cube", "red tool"]),
                         ("push_cube_with_stick", ["green cube", "yellow tool"])]
    text = "pull one cube back with red tool and push another cube away with yellow tool, while avoiding the obstacles."
    with pytest.raises(DecompositionError, match="scene's objects"):
        D.decompose(text)
    s = scene(["blue cube", "green cube", "red tool", "yellow tool", "obstacle"],
              centroids={"blue cube": [0.1, 0.0, 0.02], "green cube": [-0.05, 0.1, 0.02], "obstacle": [0.0, 0.05, 0.02]})
    p2 = D.decompose(text, s)
    assert skills(p2) == [("pull_around_obstacle_right", ["blue cube", "red tool", "obstacle"]),
                          ("push_past_obstacle", ["green cube", "yellow tool", "obstacle"])]


def test_obstacles_bound_by_geometry():
    """The far cube is pulled back, the near one pushed; each stroke gets the obstacle on its
    path; the side of the pull is away from its obstacle."""
    text = "pull one cube back with red tool and push another cube away with yellow tool, while avoiding the obstacles."
    names = ["blue cube", "green cube", "red tool", "yellow tool", "pull obstacle", "push obstacle"]
    for far, near, dy, side in (("green cube", "blue cube", -0.05, "left"), ("blue cube", "green cube", 0.004, "right")):
        c = {far: [0.17, -0.08, 0.02], near: [-0.02, 0.12, 0.02], "red tool": [-0.27, -0.25, 0.01],
             "yellow tool": [-0.27, 0.27, 0.01], "pull obstacle": [-0.05, -0.08 + dy, 0.02],
             "push obstacle": [0.07, 0.095, 0.02]}
        p = D.decompose(text, scene(names, centroids=c))
        assert skills(p) == [(f"pull_around_obstacle_{side}", [far, "red tool", "pull obstacle"]),
                             ("push_past_obstacle", [near, "yellow tool", "push obstacle"])]


def test_unparseable_is_explicit():
    with pytest.raises(DecompositionError, match="cannot parse"):
        D.decompose("make me a sandwich")
    with pytest.raises(DecompositionError, match="empty"):
        D.decompose("   ")


def test_scene_as_names_only():
    p = D.decompose("pull one cube back with red tool and push another cube away with yellow tool, while avoiding "
                    "the obstacles", ["blue cube", "green cube", "red tool", "yellow tool", "obstacle"])
    assert [g.skill for g in p.sub_goals] == ["pull_around_obstacle_right", "push_past_obstacle"]


def test_an_atomic_skill_in_its_own_words_is_a_one_step_plan():
    """Each training scene's instruction is its skill's text: the plan is that skill alone, on the
    objects it names (with the scene's object names, and without them)."""
    from cbfocus.planner.skills import SKILLS
    from cbfocus.sim.registry import TRAINING, bindings

    d = RuleBasedDecomposer()
    for skill in TRAINING:
        names = bindings(skill)
        text = SKILLS[skill].text(**names)
        for scene in (sorted(set(names.values())), None):
            plan = d.decompose(text, scene)
            assert [g.skill for g in plan.sub_goals] == [skill], (text, scene)
            assert [o.name for o in plan.sub_goals[0].objects] == [names[slot] for slot, _ in SKILLS[skill].roles]
    # a composition instruction that starts like an atomic one is still the composition
    plan = d.decompose("put the blue cube into the bin so that only the blue cube remains inside",
                       ["red cube", "blue cube", "bin"])
    assert [g.skill for g in plan.sub_goals] == ["take_out_of_bin", "put_into_bin"]
