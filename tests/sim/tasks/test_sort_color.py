"""Family 2 ("sort by color"): the ellipse predicate on constructed states (inside, outside,
lifted, any yaw), and the sorting scene's graph of one skill holds that object and its ellipse."""

import gymnasium as gym
import numpy as np
import pytest

import cbfocus.sim.tasks  # noqa: F401
from cbfocus.sim.convert import skill_graph
from cbfocus.sim.registry import bindings
from cbfocus.sim.tasks.shapes import ELLIPSE_A, ELLIPSE_B
from cbfocus.sim.tasks.sort_color import REST_Z, SORT
from tests.helpers import put


@pytest.fixture(scope="module")
def env():
    e = gym.make("CBF-SortByColor-v1", obs_mode="rgb+depth+segmentation", variation={})
    yield e
    e.close()


def test_ellipse_predicates_on_constructed_states(env):
    env.reset(seed=0)
    u = env.unwrapped
    for skill, (obj, ell) in SORT.items():
        e = u.objects[ell]
        put(e, [0.0, 0.0, 0.0], yaw=np.pi / 2)                   # long axis along world y
        z = REST_Z[obj]
        put(u.objects[obj], [0.0, ELLIPSE_A * 0.8, z])           # inside along the long axis
        assert bool(u.sub_skill_success()[skill][0]), skill
        put(u.objects[obj], [ELLIPSE_A * 0.8, 0.0, z])           # same distance along the short axis: outside
        assert not bool(u.sub_skill_success()[skill][0]), skill
        put(u.objects[obj], [0.0, 0.0, z + 0.05])                # above the ellipse, not on it
        assert not bool(u.sub_skill_success()[skill][0]), skill
        put(u.objects[obj], [ELLIPSE_B * 0.5, 0.0, z])
        assert bool(u.sub_skill_success()[skill][0]), skill
        put(e, [0.3, 0.3, 0.0])                                   # out of the way of the next one


def test_graph_of_one_sorting_skill(env):
    obs, _ = env.reset(seed=1)
    names = bindings("place_banana_on_ellipse")
    g = skill_graph(env, obs, "place_banana_on_ellipse", names)
    assert g.names == ["gripper", "banana", "yellow ellipse"]     # the apple, cube and other ellipses out of focus
    banana = env.unwrapped.objects["banana"].pose.p[0].numpy()
    assert np.linalg.norm(g.node("banana").centroid[:2] - banana[:2]) < 0.04


def test_planner_and_env_agree_on_the_ellipse_not_its_box(env):
    """A turned ellipse's box reaches well past it: an object resting in a corner of that box
    is on the box, not on the ellipse. The env says not placed, and so must the planner's
    completion; at the ellipse's centre both say placed."""
    from cbfocus.planner.predicates import AllOf, rel
    from cbfocus.planner.skills import SKILLS

    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    skill, (obj, ell) = "place_apple_on_ellipse", SORT["place_apple_on_ellipse"]
    b = bindings(skill)
    for other in ("banana", "green cube"):
        put(u.objects[other], [-0.2, 0.25 if other == "banana" else -0.25, REST_Z[other]])
    put(u.objects[ell], [0.05, 0.0, 0.0], yaw=np.pi / 4)
    put(u.objects[obj], [-0.1, 0.0, REST_Z[obj]])                # away from it as the sub-goal starts
    start = skill_graph(env, u.get_obs(), skill, b)
    pred = SKILLS[skill].predicate(**b)
    box_only = AllOf(of=[rel(obj, "on", ell), rel("gripper", "grasping", obj, negate=True)])
    # (0.04, -0.04) from the centre: inside the box (half sides 0.051), outside the ellipse (1.41 b across it)
    for offset, placed in (((0.04, -0.04), False), ((0.0, 0.0), True), ((0.03, 0.03), True)):
        put(u.objects[obj], [0.05 + offset[0], offset[1], REST_Z[obj]])
        g = skill_graph(env, u.get_obs(), skill, b)
        assert bool(u.sub_skill_success()[skill][0]) == placed, offset
        assert pred.holds(g, start) == placed, offset
        assert box_only.holds(g, start), offset                  # the box alone takes all three
