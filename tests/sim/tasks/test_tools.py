"""Families 4 ("tools usage") and 5 ("obstacle avoidance"): displacement predicates on
constructed states; the composition's seed picks which cube is pulled and which pushed (and, in
family 5, the side of the pull), and its bindings and instruction follow; the obstacles really
block the straight strokes; the held-out scene has another obstacle shape; family 5's checks
need the side and a still obstacle, and the planner's completion predicates, on the focused
scene graphs of real expert episodes, agree with the env's."""

import gymnasium as gym
import pytest
import torch

import cbfocus.sim.tasks  # noqa: F401
from cbfocus.graph.scene_graph import SceneGraph
from cbfocus.planner.predicates import DisplacedPredicate, StillPredicate
from cbfocus.planner.skills import LATERAL, LEFT, RIGHT, SKILLS, STILL
from cbfocus.relations.vocab import Relation
from cbfocus.sim.convert import skill_graph
from cbfocus.sim.env import gripper_state
from cbfocus.sim.tasks.shapes import CUBE_HALF
from cbfocus.sim.tasks.tools import DISPLACEMENT, OBSTACLE_SKILLS, SIDEWAYS
from tests.helpers import shift

OBSTACLE_SCENES = [("CBF-PullAroundObstacleLeft-v1", "pull_around_obstacle_left"),
                   ("CBF-PullAroundObstacleRight-v1", "pull_around_obstacle_right"),
                   ("CBF-PushPastObstacle-v1", "push_past_obstacle")]


@pytest.fixture(scope="module")
def env():
    e = gym.make("CBF-ToolsUsage-v1", obs_mode="rgb+depth+segmentation", variation={})
    yield e
    e.close()


def test_displacement_predicates_on_constructed_states(env):
    env.reset(seed=0)
    u = env.unwrapped
    b = u.episode_bindings()
    pulled, pushed = u.objects[b["pull_cube_with_tool"]["obj"]], u.objects[b["push_cube_with_stick"]["obj"]]
    s = u.sub_skill_success()
    assert not bool(s["pull_cube_with_tool"][0]) and not bool(s["push_cube_with_stick"][0])
    shift(pulled, -(DISPLACEMENT - 0.02))                           # not far enough
    shift(pushed, -DISPLACEMENT)                                    # the wrong way
    s = u.sub_skill_success()
    assert not bool(s["pull_cube_with_tool"][0]) and not bool(s["push_cube_with_stick"][0])
    shift(pulled, -0.03)
    shift(pushed, 2 * DISPLACEMENT + 0.01)
    s = u.sub_skill_success()
    assert bool(s["pull_cube_with_tool"][0]) and bool(s["push_cube_with_stick"][0])
    shift(pulled, 0.0, dz=0.1)                                      # lifted off the table: not a pull
    assert not bool(u.sub_skill_success()["pull_cube_with_tool"][0])
    assert float(pulled.pose.p[0, 2]) > CUBE_HALF


def test_reverse_case_swaps_the_cubes(env):
    seen = {}
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        u = env.unwrapped
        b = u.episode_bindings()
        pulled = b["pull_cube_with_tool"]["obj"]
        assert {pulled, b["push_cube_with_stick"]["obj"]} == {"blue cube", "green cube"}
        assert u.instruction.startswith(f"pull back the {pulled}")
        # the pulled cube starts far from the robot, the pushed one near it
        assert float(u.objects[pulled].pose.p[0, 0]) > float(u.objects[b["push_cube_with_stick"]["obj"]].pose.p[0, 0])
        seen[pulled] = seed
    assert set(seen) == {"blue cube", "green cube"}
    env.reset(seed=seen["green cube"])
    obs, _ = env.reset(seed=seen["green cube"])
    g = skill_graph(env, obs, "pull_cube_with_tool", env.unwrapped.episode_bindings()["pull_cube_with_tool"])
    assert g.names == ["gripper", "green cube", "red tool"]            # the other cube and tool out of focus


@pytest.mark.parametrize("env_id,skill", OBSTACLE_SCENES)
def test_a_straight_stroke_hits_the_obstacle(env_id, skill):
    """The obstacle matters: the family-4 stroke (straight, same length) moves the cube far
    enough but knocks the obstacle, so the skill fails; the diagonal expert succeeds."""
    from cbfocus.sim import experts as E

    env = gym.make(env_id, obs_mode="state")
    try:
        env.reset(seed=0)
        straight = (E._pull if "pull" in skill else E._push)(skill, 0.0, 0.17)
        pl = E.planner_for(env)
        straight(env, pl)
        E.settle(env, pl)
        pl.close()
        u = env.unwrapped
        b = u.episode_bindings()[skill]
        assert bool(u.displaced(b["obj"], -1.0 if "pull" in skill else 1.0)[0])
        assert not bool(u.still(b["obstacle"])[0]) and not bool(u.sub_skill_success()[skill][0])
        assert E.solve(env, seed=0) == {skill: True}
    finally:
        env.close()


def test_obstacle_composition_side_and_held_out_shape():
    sides = set()
    for env_id in ("CBF-ObstacleAvoidance-v1", "CBF-ObstacleAvoidanceBricks-v1"):
        env = gym.make(env_id, obs_mode="state", variation={})
        try:
            for seed in range(6):
                env.reset(seed=seed)
                u = env.unwrapped
                skills = u.episode_skills()
                assert skills[1] == "push_past_obstacle" and skills[0].startswith("pull_around_obstacle_")
                assert set(u.episode_bindings()) == set(skills) and set(u.sub_skill_success()) == set(skills)
                sides.add(skills[0])
            parts = [len(c.collision_shapes) for c in u.objects["pull obstacle"]._objs[0].components
                     if hasattr(c, "collision_shapes")]
            assert parts == ([3] if u.bricks else [1]), (env_id, parts)   # bricks: a shape no training scene has
        finally:
            env.close()
    assert sides == {"pull_around_obstacle_left", "pull_around_obstacle_right"}


@pytest.mark.parametrize("env_id,composition_id", [("CBF-PushPastObstacle-v1", "CBF-ObstacleAvoidance-v1"),
                                                   ("CBF-PullCubeWithTool-v1", "CBF-ToolsUsage-v1")])
def test_composition_layout_draws_the_cube_where_the_composition_does(env_id, composition_id):
    """``layout="composition"``: an atomic scene, its own objects only, its cube drawn within the
    sideways range its family's composition scene draws that cube from (the training layout's
    range lies across the middle)."""
    def cube_y(eid, **kw):
        env = gym.make(eid, obs_mode="state", variation={}, **kw)
        try:
            ys, names = [], None
            for seed in range(12):
                env.reset(seed=seed)
                u = env.unwrapped
                skill = u.episode_skills()[-1 if "Push" in env_id else 0]
                ys.append(float(u.objects[u.episode_bindings()[skill]["obj"]].pose.p[0, 1]))
                names = set(u.objects)
            return ys, names
        finally:
            env.close()
    wide, names = cube_y(env_id, layout="composition")
    plain, plain_names = cube_y(env_id)
    composed, _ = cube_y(composition_id)
    assert names == plain_names                                     # no other object joins the scene
    lo, hi = min(composed) - 0.01, max(composed) + 0.01
    assert all(lo <= y <= hi for y in wide), (wide, composed)
    assert sum(lo <= y <= hi for y in plain) < len(plain) / 2, (plain, composed)
    with pytest.raises(ValueError, match="layout"):
        gym.make(env_id, obs_mode="state", layout="cluttered")


def test_the_two_obstacles_look_different():
    """The composition holds both blocks: rendered, the pull obstacle is darker than the push
    obstacle by far, so a segmenter told one name can tell the other apart (it could not when
    both had one colour)."""

    env = gym.make("CBF-ObstacleAvoidance-v1", obs_mode="rgb+depth+segmentation", variation={})
    try:
        obs, _ = env.reset(seed=0)
        cam = obs["sensor_data"]["base_camera"]
        rgb, seg = cam["rgb"][0].numpy().astype(float), cam["segmentation"][0, ..., 0].numpy()
        mean = {}
        for k, a in env.unwrapped.segmentation_id_map.items():
            if a.name in ("pull_obstacle", "push_obstacle") and (seg == k).sum() > 0:
                mean[a.name] = rgb[seg == k].mean()
        assert set(mean) == {"pull_obstacle", "push_obstacle"}
        assert mean["push_obstacle"] - mean["pull_obstacle"] > 80, mean
    finally:
        env.close()


def test_obstacle_predicate_on_constructed_states():
    env = gym.make("CBF-PushPastObstacle-v1", obs_mode="state")
    try:
        env.reset(seed=0)
        u = env.unwrapped
        cube, block = u.objects["green cube"], u.objects["push obstacle"]
        shift(cube, DISPLACEMENT + 0.01, LATERAL - 0.01)        # forward, but not far enough to the left
        assert not bool(u.sub_skill_success()["push_past_obstacle"][0])
        shift(cube, 0.0, 0.08 - (LATERAL - 0.01))               # and beside the block, well past it
        assert bool(u.sub_skill_success()["push_past_obstacle"][0])
        shift(block, 0.03)                                      # the block knocked 3 cm
        assert not bool(u.sub_skill_success()["push_past_obstacle"][0])
    finally:
        env.close()


def test_pull_sides_on_constructed_states():
    """A pull around the left must end left (+y) of where the cube started, one around the
    right right of it; the same objects, checked as the other side's skill, fail."""
    env = gym.make("CBF-PullAroundObstacleLeft-v1", obs_mode="state")
    try:
        env.reset(seed=0)
        u = env.unwrapped
        b = u.episode_bindings()["pull_around_obstacle_left"]
        side = lambda s: bool(u.skill_success(s, b)[0])  # noqa: E731
        shift(u.objects[b["obj"]], -(DISPLACEMENT + 0.01))                    # straight back
        assert not side("pull_around_obstacle_left") and not side("pull_around_obstacle_right")
        assert not bool(u.sub_skill_success()["pull_around_obstacle_left"][0])
        shift(u.objects[b["obj"]], 0.0, LATERAL + 0.01)                       # and to the left
        assert side("pull_around_obstacle_left") and not side("pull_around_obstacle_right")
        assert bool(u.sub_skill_success()["pull_around_obstacle_left"][0])
        shift(u.objects[b["obj"]], 0.0, -2 * (LATERAL + 0.01))                # to the right instead
        assert not side("pull_around_obstacle_left") and side("pull_around_obstacle_right")
        assert not side("push_past_obstacle")                                 # the wrong way for a push
    finally:
        env.close()


def _episode_graphs(cam, run, skill, seed, stroke=None):
    """One real episode of ``skill``: the expert (or ``stroke(env, planner)``) runs in the
    state-only ``run`` env; the camera env ``cam``, reset with the same seed, gives the focused
    graph at the start and, set to the final state, at the end (the same pictures as a camera
    episode, without rendering every step)."""
    from cbfocus.sim import experts as E

    obs, _ = cam.reset(seed=seed)
    b = cam.unwrapped.episode_bindings()[skill]
    start = skill_graph(cam, obs, skill, b)
    if stroke is None:
        assert E.solve(run, seed=seed) == {skill: True}
    else:
        run.reset(seed=seed)
        pl = E.planner_for(run)
        try:
            stroke(run, pl)
            E.settle(run, pl)
        finally:
            pl.close()
    for name, p in run.unwrapped._start.items():
        assert torch.equal(p, cam.unwrapped._start[name]), name                # the same episode
    cam.unwrapped.set_state_dict(run.unwrapped.get_state_dict())
    end = skill_graph(cam, cam.unwrapped.get_obs(), skill, b)
    return b, start, end


@pytest.mark.parametrize("env_id,skill", OBSTACLE_SCENES)
def test_env_and_planner_predicates_agree_on_expert_episodes(env_id, skill):
    """On real episodes, the env's success check of every family-5 skill (the episode's own and
    the others, with the episode's objects) equals the planner's completion predicate on the
    focused graph at the end, relative to the start: true for the expert's own skill, false for
    the other side's; a straight stroke (the block knocked) fails both."""
    from cbfocus.sim import experts as E

    cam = gym.make(env_id, obs_mode="rgb+depth+segmentation")
    run = gym.make(env_id, obs_mode="state")
    try:
        straight = (E._pull if "pull" in skill else E._push)(skill, 0.0, 0.17)
        for seed, stroke in ((0, None), (1, None), (2, None), (0, straight)):
            b, start, end = _episode_graphs(cam, run, skill, seed, stroke)
            u = cam.unwrapped
            assert SKILLS[skill].predicate(**b).nodes() <= set(end.names)      # the obstacle is in focus
            for other in OBSTACLE_SKILLS:
                env_ok = bool(u.skill_success(other, b)[0])
                graph_ok = SKILLS[other].predicate(**b).holds(end, start)
                assert env_ok == graph_ok, (seed, stroke is not None, other, env_ok, graph_ok)
                assert env_ok == (other == skill and stroke is None), (seed, other)
            # the parts agree too: the mirrored side fails, the block stays put unless knocked
            mirrored = RIGHT if SIDEWAYS[skill] > 0 else LEFT
            assert not bool(u.lateral(b["obj"], -SIDEWAYS[skill])[0])
            assert not DisplacedPredicate(node=b["obj"], direction=mirrored, distance=LATERAL).holds(end, start)
            still = bool(u.still(b["obstacle"])[0])
            assert still == StillPredicate(node=b["obstacle"], tolerance=STILL).holds(end, start)
            assert still == (stroke is None)
    finally:
        cam.close()
        run.close()


@pytest.mark.parametrize("env_id,skill", [("CBF-PullCubeWithTool-v1", "pull_cube_with_tool"),
                                          ("CBF-PushPastObstacle-v1", "push_past_obstacle")])
def test_a_tool_skill_ends_when_the_tool_is_put_down(env_id, skill):
    """The stroke alone does not finish a tool skill. In a real expert episode, at the last step
    where the hand still holds the tool closed (the stroke done, the cube moved far enough, the
    tool carried back), the env's check and the planner's predicate both say not done: a next
    sub-goal would start with this tool in the hand. Once the expert has let go, both say done."""
    from cbfocus.planner.predicates import AllOf
    from cbfocus.sim.episodes import expert_actions

    actions, ok = expert_actions(env_id, 0)
    assert ok == {skill: True}
    cam = gym.make(env_id, obs_mode="rgb+depth+segmentation")
    run = gym.make(env_id, obs_mode="state")
    try:
        obs, _ = cam.reset(seed=0)
        run.reset(seed=0)
        u, r = cam.unwrapped, run.unwrapped
        b = u.episode_bindings()[skill]
        start = skill_graph(cam, obs, skill, b)
        pred = SKILLS[skill].predicate(**b)
        assert isinstance(pred, AllOf)
        moved = AllOf(of=pred.of[:-1])            # everything but the tool's release
        held, opened = None, None
        for i, a in enumerate(actions):
            run.step(a)
            if a[-1] < 0 and bool(r.agent.is_grasping(r.objects[b["tool"]])[0]):
                held = r.get_state_dict()         # the hand closed on the tool
            elif held is not None and opened is None:
                opened = i
        assert held is not None and opened is not None and opened < len(actions) - 5
        u.set_state_dict(held)
        g = skill_graph(cam, u.get_obs(), skill, b)
        hand = gripper_state(cam)[0]
        assert moved.holds(g, start, hand), "the stroke is done"
        assert not pred.holds(g, start, hand) and not bool(u.sub_skill_success()[skill][0])
        # the hand hiding the tool: without the grasping edge, the fingers' state still tells it is held
        hidden = SceneGraph(g.nodes, [e for e in g.edges if e.relation != Relation.GRASPING], g.meta, g.robot_state)
        assert not pred.holds(hidden, start, hand)
        u.set_state_dict(r.get_state_dict())
        g = skill_graph(cam, u.get_obs(), skill, b)
        assert pred.holds(g, start, gripper_state(cam)[0]) and bool(u.sub_skill_success()[skill][0])
    finally:
        cam.close()
        run.close()
