"""Scripted experts (mplib motion planning, ManiSkill's Panda solver) for the atomic skills.

``solve(env, skill, seed)`` resets the env with ``seed`` (unless ``reset=False``), runs the
skill and returns whether its success predicate holds at the end.
"""

from __future__ import annotations

import numpy as np
import sapien

from mani_skill.examples.motionplanning.base_motionplanner.utils import compute_grasp_info_by_obb, get_actor_obb
from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver

from cbfocus.sim.tasks.cube_bin import BIN_WALL, CUBE_HALF

FINGER_DEPTH = 0.025
LIFT = 0.12


def planner_for(env) -> PandaArmMotionPlanningSolver:
    u = env.unwrapped
    return PandaArmMotionPlanningSolver(env, debug=False, vis=False, base_pose=u.agent.robot.pose,
                                        visualize_target_grasp_pose=False, print_env_info=False)


def grasp_pose(env, actor) -> sapien.Pose:
    u = env.unwrapped
    approaching = np.array([0, 0, -1])
    closing = u.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    info = compute_grasp_info_by_obb(get_actor_obb(actor), approaching=approaching, target_closing=closing,
                                     depth=FINGER_DEPTH)
    return u.agent.build_grasp_pose(approaching, info["closing"], actor.pose.sp.p)


def _ok(res) -> bool:
    return res != -1


def pick_and_place(env, planner, actor, place_xy, place_z: float) -> bool:
    g = grasp_pose(env, actor)
    up = lambda p, dz: sapien.Pose(np.asarray(p) + [0, 0, dz], g.q)  # noqa: E731
    steps = [up(g.p, 0.05), g]
    for pose in steps:
        if not _ok(planner.move_to_pose_with_screw(pose)):
            return False
    planner.close_gripper()
    carry_z = g.p[2] + LIFT
    for pose in (up(g.p, LIFT), sapien.Pose([place_xy[0], place_xy[1], carry_z], g.q),
                 sapien.Pose([place_xy[0], place_xy[1], place_z], g.q)):
        if not _ok(planner.move_to_pose_with_screw(pose)):
            return False
    planner.open_gripper()
    planner.move_to_pose_with_screw(sapien.Pose([place_xy[0], place_xy[1], carry_z], g.q))
    return True


def take_out_of_bin(env, planner) -> bool:
    u = env.unwrapped
    b = u.bin.pose.sp.p
    return pick_and_place(env, planner, u.red, (b[0] - 0.16, b[1]), CUBE_HALF + 0.005)


def put_into_bin(env, planner) -> bool:
    u = env.unwrapped
    b = u.bin.pose.sp.p
    return pick_and_place(env, planner, u.blue, (b[0], b[1]), b[2] + 2 * BIN_WALL + CUBE_HALF + 0.005)


SKILL_EXPERTS = {"take_out_of_bin": take_out_of_bin, "put_into_bin": put_into_bin}
COMPOSITION_ORDER = {"CBF-CubeOutAndIn-v1": ["take_out_of_bin", "put_into_bin"]}


def settle(env, planner, steps: int = 10) -> None:
    planner.open_gripper(t=steps)


def solve(env, skills: list[str], seed: int | None = None, reset: bool = True) -> dict[str, bool]:
    """Run the experts of ``skills`` in order; returns each sub-skill's predicate at the end."""
    if reset:
        env.reset(seed=seed)
    planner = planner_for(env)
    try:
        for skill in skills:
            if not SKILL_EXPERTS[skill](env, planner):
                break
        settle(env, planner)
    finally:
        planner.close()
    subs = env.unwrapped.sub_skill_success()
    return {k: bool(v[0]) for k, v in subs.items()}
