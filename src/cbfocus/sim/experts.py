"""Scripted experts (mplib motion planning, ManiSkill's Panda solver), one per atomic skill.

``solve(env, skills=None, seed=s)`` resets the env with ``s`` (unless ``reset=False``), runs
the experts of ``skills`` in order (default: the episode's sub-skills, with the episode's
object bindings) and returns each sub-skill's success predicate at the end.

Motions are straight (screw) where possible; when no straight motion to a pose exists, a
sampled motion goes to a point above it, where nothing on the table is in the way (the
planner does not know the objects), then straight down. Pushes and tool strokes stay on the
table: a stroke with no single straight plan is split into shorter straight pieces.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import sapien

from mani_skill.examples.motionplanning.base_motionplanner.utils import compute_grasp_info_by_obb, get_actor_obb
from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver

from cbfocus.sim.tasks.cube_bin import BIN_WALL, CUBE_HALF
from cbfocus.sim.tasks.sort_color import REST_Z, SORT
from cbfocus.sim.tasks.stacking import CENTER
from cbfocus.sim.tasks.shapes import HOOK_LEN, TOOL_HALF_H, TOOL_HALF_W, TOOL_LEN
from cbfocus.sim.tasks.tools import GRIP_AT

FINGER_DEPTH = 0.025
LIFT = 0.12


def planner_for(env) -> PandaArmMotionPlanningSolver:
    u = env.unwrapped
    return PandaArmMotionPlanningSolver(env, debug=False, vis=False, base_pose=u.agent.robot.pose,
                                        visualize_target_grasp_pose=False, print_env_info=False)


def grasp_pose(env, actor) -> sapien.Pose:
    """A top-down grasp at the actor's centre, closing across its oriented bounding box."""
    u = env.unwrapped
    approaching = np.array([0, 0, -1])
    closing = u.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    info = compute_grasp_info_by_obb(get_actor_obb(actor), approaching=approaching, target_closing=closing,
                                     depth=FINGER_DEPTH)
    return u.agent.build_grasp_pose(approaching, info["closing"], actor.pose.sp.p)


def banana_grasp_pose(env, actor) -> sapien.Pose:
    """Across the middle of the banana's arc (its frame's origin), fingers along its local y."""
    u = env.unwrapped
    m = actor.pose.sp.to_transformation_matrix()
    return u.agent.build_grasp_pose(np.array([0, 0, -1.0]), near_tcp_closing(env, m[:3, 1]), m[:3, 3])


def near_tcp_closing(env, closing) -> np.ndarray:
    """``closing`` or its opposite, whichever needs the smaller wrist turn from the current hand."""
    tcp_y = env.unwrapped.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    closing = np.asarray(closing, float)
    return closing if np.dot(closing, tcp_y) >= 0 else -closing


def _ok(res) -> bool:
    return res != -1


def move(planner, pose: sapien.Pose, hover: float = 0.1) -> bool:
    """A straight (screw) motion; when none exists (a large wrist turn, say), a sampled motion
    to ``hover`` above the pose, where nothing on the table is in the way (the planner does not
    know the objects), then straight down."""
    if _ok(planner.move_to_pose_with_screw(pose)):
        return True
    high = sapien.Pose(np.asarray(pose.p) + [0, 0, hover], pose.q)
    return _ok(planner.move_to_pose_with_RRTConnect(high)) and _ok(planner.move_to_pose_with_screw(pose))


def pick_and_place(env, planner, actor, place_xy, place_z: float, grasp: sapien.Pose | None = None) -> bool:
    g = grasp if grasp is not None else grasp_pose(env, actor)
    up = lambda p, dz: sapien.Pose(np.asarray(p) + [0, 0, dz], g.q)  # noqa: E731
    steps = [up(g.p, 0.05), g]
    for pose in steps:
        if not move(planner, pose):
            return False
    planner.close_gripper()
    carry_z = g.p[2] + LIFT
    for pose in (up(g.p, LIFT), sapien.Pose([place_xy[0], place_xy[1], carry_z], g.q),
                 sapien.Pose([place_xy[0], place_xy[1], place_z], g.q)):
        if not move(planner, pose):
            return False
    planner.open_gripper()
    planner.move_to_pose_with_screw(sapien.Pose([place_xy[0], place_xy[1], carry_z], g.q))
    return True


def _take_out_of_bin_spec(env, with_grasp: bool = True):
    u = env.unwrapped
    b = u.bin.pose.sp.p
    return u.red, (b[0] - 0.16, b[1]), CUBE_HALF + 0.005, None


def _put_into_bin_spec(env, with_grasp: bool = True):
    u = env.unwrapped
    b = u.bin.pose.sp.p
    return u.blue, (b[0], b[1]), b[2] + 2 * BIN_WALL + CUBE_HALF + 0.005, None


def _sort_spec(skill: str):
    obj, ell = SORT[skill]

    def spec(env, with_grasp: bool = True):
        u = env.unwrapped
        actor, target = u.objects[obj], u.objects[ell].pose.sp.p
        g = banana_grasp_pose(env, actor) if obj == "banana" and with_grasp else None
        return actor, target[:2], REST_Z[obj] + 0.008, g

    return spec


def _pick_and_place_expert(spec):
    """The expert of a pick-and-place skill whose ``spec(env)`` gives (actor, place xy, place z of
    its centre, grasp pose or None for the top-down one; ``with_grasp=False``: None, for an object
    already in the hand)."""
    def run(env, planner) -> bool:
        return pick_and_place(env, planner, *spec(env))

    return run


def slide(planner, start: sapien.Pose, end: sapien.Pose, pieces: int = 4) -> bool:
    """A straight motion along the table (a push or a pull must not leave it): one screw motion,
    or, where none is found for the whole way, the same line in ``pieces`` shorter ones."""
    if _ok(planner.move_to_pose_with_screw(end)):
        return True
    a, b = np.asarray(start.p), np.asarray(end.p)
    return all(_ok(planner.move_to_pose_with_screw(sapien.Pose(a + (b - a) * (k / pieces), end.q)))
               for k in range(1, pieces + 1))


@contextmanager
def slowly(planner, factor: float):
    """Scale the planner's joint velocity and acceleration limits (for pushes that must not
    jolt what they push)."""
    p = planner.planner
    vel, acc = p.joint_vel_limits, p.joint_acc_limits
    p.joint_vel_limits, p.joint_acc_limits = vel * factor, acc * factor
    try:
        yield
    finally:
        p.joint_vel_limits, p.joint_acc_limits = vel, acc


PUSH_Z = 0.035   # tcp height of a stack push: the fingers cover both cubes
PUSH_SLOW = 0.3  # joint speed factor of the push


def push_stack_to_center(env, planner) -> bool:
    """Closed fingers behind the stack (as seen from the centre), low enough to touch both
    cubes, then one straight push that leaves the bottom cube on the centre."""
    u = env.unwrapped
    red = u.objects["red cube"].pose.sp.p
    d = np.asarray(CENTER) - red[:2]
    d = d / (np.linalg.norm(d) + 1e-9)
    closing = near_tcp_closing(env, [-d[1], d[0], 0.0])   # fingers side by side across the push
    q = u.agent.build_grasp_pose(np.array([0, 0, -1.0]), closing, red).q
    at = lambda xy, z: sapien.Pose([xy[0], xy[1], z], q)  # noqa: E731
    start = red[:2] - d * (CUBE_HALF + 0.03)
    end = np.asarray(CENTER) - d * CUBE_HALF
    planner.close_gripper()
    for pose in (at(start, 0.12), at(start, PUSH_Z)):
        if not move(planner, pose):
            return False
    with slowly(planner, PUSH_SLOW):
        if not slide(planner, at(start, PUSH_Z), at(end, PUSH_Z)):
            return False
        back = end - d * 0.05
        return move(planner, at(back, PUSH_Z)) and move(planner, at(back, 0.12))


def _lift_cube_to_center_spec(env, with_grasp: bool = True):
    return env.unwrapped.objects["red cube"], CENTER, CUBE_HALF + 0.005, None


def _stack_cube_spec(env, with_grasp: bool = True):
    u = env.unwrapped
    red = u.objects["red cube"].pose.sp.p
    return u.objects["purple cube"], red[:2], red[2] + 2 * CUBE_HALF + 0.005, None


# pick-and-place skill -> its spec: what is carried where (the experts' plain runs and take-overs)
PICK_AND_PLACE = {"take_out_of_bin": _take_out_of_bin_spec, "put_into_bin": _put_into_bin_spec,
                  **{s: _sort_spec(s) for s in SORT}, "lift_cube_to_center": _lift_cube_to_center_spec,
                  "stack_cube": _stack_cube_spec}


TOOL_CARRY_Z = 0.09    # tcp height while a tool is carried over the cubes
TOOL_STROKE = 0.15     # how far a tool pulls or pushes


def _take_tool(env, planner, tool, turn: float = 0.0) -> tuple[sapien.Pose, sapien.Pose, np.ndarray]:
    """Grasp ``tool`` across its handle, ``GRIP_AT`` from its back end, lift it and turn it by
    ``turn`` rad about the vertical; returns the grasp pose, the hand's pose after the turn and
    the tool's x axis after the turn."""
    u = env.unwrapped
    m = tool.pose.sp.to_transformation_matrix()
    grip = m[:3, 3] + m[:3, 0] * GRIP_AT
    grip[2] = TOOL_HALF_H
    g = u.agent.build_grasp_pose(np.array([0, 0, -1.0]), near_tcp_closing(env, m[:3, 1]), grip)
    for pose in (sapien.Pose(grip + [0, 0, 0.06], g.q), g):
        if not move(planner, pose):
            return None, None, None
    planner.close_gripper()
    if not move(planner, sapien.Pose([grip[0], grip[1], TOOL_CARRY_Z], g.q)):
        return None, None, None
    if not turn:
        return g, g, m[:3, 0]
    rz = sapien.Pose(q=[np.cos(turn / 2), 0, 0, np.sin(turn / 2)])
    held = sapien.Pose(g.p, (rz * sapien.Pose(q=g.q)).q)
    c, s_ = np.cos(turn), np.sin(turn)
    ax = np.array([c * m[0, 0] - s_ * m[1, 0], s_ * m[0, 0] + c * m[1, 0], 0.0])
    if not move(planner, sapien.Pose([grip[0], grip[1], TOOL_CARRY_Z], held.q)):
        return None, None, None
    return g, held, ax


def _stroke(env, planner, grasp: sapien.Pose, q, start_xy, direction, length: float = TOOL_STROKE) -> bool:
    """Lower the held tool to the table at ``start_xy`` (tcp), slide it ``length`` along
    ``direction``, lift it and put it back where it was taken (out of the next skill's way)."""
    z = TOOL_HALF_H + 0.003
    end = np.asarray(start_xy) + np.asarray(direction) * length
    for pose in (sapien.Pose([*start_xy, TOOL_CARRY_Z], q), sapien.Pose([*start_xy, z], q)):
        if not move(planner, pose):
            return False
    with slowly(planner, PUSH_SLOW):
        if not slide(planner, sapien.Pose([*start_xy, z], q), sapien.Pose([*end, z], q)):
            return False
    home = grasp.p
    for pose in (sapien.Pose([*end, TOOL_CARRY_Z], q), sapien.Pose([home[0], home[1], TOOL_CARRY_Z], grasp.q),
                 sapien.Pose([home[0], home[1], home[2] + 0.005], grasp.q)):
        if not move(planner, pose):
            return False
    planner.open_gripper()
    return move(planner, sapien.Pose([home[0], home[1], TOOL_CARRY_Z], grasp.q))


DIAGONAL = np.radians(30)   # how far family 5's strokes turn off the straight line


def _tool_skill(skill: str, turn: float, length: float, lower_at):
    """The expert of a tool skill: take the skill's tool (turned by ``turn``), then
    ``lower_at(cube_xy, tool_x_axis) -> (tool origin xy, stroke direction)`` says where the tool
    goes down and which way it slides."""
    def run(env, planner) -> bool:
        u = env.unwrapped
        b = u.episode_bindings()[skill]
        g, held, ax = _take_tool(env, planner, u.objects[b["tool"]], turn)
        if g is None:
            return False
        origin, direction = lower_at(u.objects[b["obj"]].pose.sp.p[:2], ax[:2])
        return _stroke(env, planner, g, held.q, origin + ax[:2] * GRIP_AT, direction, length)

    return run


def _hook_beyond(c, ax):
    """The L tool's hook just beyond the cube, the cube centred on it (the hook's inner face,
    tool x = TOOL_LEN - 2 half widths, 1.5 cm past the cube's far face); pull along the tool's
    axis: straight back, or diagonally when the tool is turned."""
    ay = np.array([-ax[1], ax[0]])
    return c + ax * (CUBE_HALF + 0.015 - (TOOL_LEN - 2 * TOOL_HALF_W)) - ay * (TOOL_HALF_W + HOOK_LEN / 2), -ax


def _stick_behind(c, ax):
    """The stick's front end 2 cm short of the cube, in line with it; push along the stick's axis."""
    return c - ax * (CUBE_HALF + 0.02 + TOOL_LEN), ax


def _pull(skill: str, turn: float, length: float = TOOL_STROKE):
    return _tool_skill(skill, turn, length, _hook_beyond)


def _push(skill: str, turn: float, length: float = TOOL_STROKE):
    return _tool_skill(skill, turn, length, _stick_behind)


pull_cube_with_tool = _pull("pull_cube_with_tool", 0.0)
push_cube_with_stick = _push("push_cube_with_stick", 0.0)
# diagonal strokes are longer: 0.17 m at 30 degrees moves the cube 0.13 m along x
pull_around_obstacle_left = _pull("pull_around_obstacle_left", -DIAGONAL, 0.17)
pull_around_obstacle_right = _pull("pull_around_obstacle_right", DIAGONAL, 0.17)
push_past_obstacle = _push("push_past_obstacle", DIAGONAL, 0.17)


SKILL_EXPERTS = {**{s: _pick_and_place_expert(spec) for s, spec in PICK_AND_PLACE.items()},
                 "push_stack_to_center": push_stack_to_center,
                 "pull_cube_with_tool": pull_cube_with_tool, "push_cube_with_stick": push_cube_with_stick,
                 "pull_around_obstacle_left": pull_around_obstacle_left,
                 "pull_around_obstacle_right": pull_around_obstacle_right, "push_past_obstacle": push_past_obstacle}


def place_held(env, planner, actor, place_xy, place_z: float) -> bool:
    """Carry ``actor``, already in the hand, and set it down with its centre at ``place_xy`` and
    ``place_z``: the grasp as the hand holds it (its offset from the actor's centre and the wrist's
    turn kept), up to a carry height clear of where it starts and where it goes, over, down, open."""
    u = env.unwrapped
    tcp = u.agent.tcp.pose.sp
    off = np.asarray(tcp.p) - np.asarray(actor.pose.sp.p)
    carry = max(float(actor.pose.sp.p[2]), float(place_z)) + LIFT + off[2]
    over = [place_xy[0] + off[0], place_xy[1] + off[1]]
    planner.close_gripper()   # a new planner commands an open hand until told otherwise
    for pose in (sapien.Pose([tcp.p[0], tcp.p[1], max(carry, tcp.p[2])], tcp.q), sapien.Pose([*over, carry], tcp.q),
                 sapien.Pose([*over, place_z + off[2]], tcp.q)):
        if not move(planner, pose):
            return False
    planner.open_gripper()
    planner.move_to_pose_with_screw(sapien.Pose([*over, carry], tcp.q))
    return True


def takeover(env, skill: str):
    """The expert that finishes ``skill`` from the state the env is in, for an expert correction:
    the plain expert when the hand is open, or when closed fingers are how it begins anyway (the
    stack push); for a pick-and-place skill whose object is in the hand, :func:`place_held` from
    that grasp; with the hand closed on nothing, open it, rise 5 cm and run the plain expert.
    None where no expert starts from here (a tool skill with the hand closed: the tool may be held
    anywhere along its handle)."""
    from cbfocus.sim.env import gripper_state   # the data set's reading of the fingers

    plain = SKILL_EXPERTS[skill]
    if not gripper_state(env)[0].closing or skill == "push_stack_to_center":
        return plain
    if skill not in PICK_AND_PLACE:
        return None
    actor, place_xy, place_z, _ = PICK_AND_PLACE[skill](env, with_grasp=False)
    if bool(np.asarray(env.unwrapped.agent.is_grasping(actor).cpu())[0]):
        return lambda env_, planner: place_held(env_, planner, actor, place_xy, place_z)

    def reopen(env_, planner) -> bool:
        planner.open_gripper()
        tcp = env_.unwrapped.agent.tcp.pose.sp
        return move(planner, sapien.Pose(np.asarray(tcp.p) + [0, 0, 0.05], tcp.q)) and plain(env_, planner)

    return reopen


def finish(env, skill: str, expert) -> bool:
    """Run ``expert`` (from :func:`takeover`) from the env's state, let the scene settle, and say
    whether ``skill``'s predicate holds."""
    planner = planner_for(env)
    try:
        expert(env, planner)
        settle(env, planner)
    finally:
        planner.close()
    return bool(env.unwrapped.sub_skill_success()[skill][0])


def settle(env, planner, steps: int = 10) -> None:
    planner.open_gripper(t=steps)


def solve(env, skills: list[str] | None = None, seed: int | None = None, reset: bool = True) -> dict[str, bool]:
    """Run the experts of ``skills`` in order (default: the episode's sub-skills); returns each
    sub-skill's predicate at the end."""
    if reset:
        env.reset(seed=seed)
    order = skills or env.unwrapped.episode_skills()
    planner = planner_for(env)
    try:
        for skill in order:
            if not SKILL_EXPERTS[skill](env, planner):
                break
        settle(env, planner)
    finally:
        planner.close()
    subs = env.unwrapped.sub_skill_success()
    return {k: bool(subs[k][0]) for k in order}
