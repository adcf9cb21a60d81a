"""ManiSkill observations -> the library's camera frames, gripper state and robot state, so
demonstrations become scene graphs through the one focus path (:class:`GraphBuilder`)."""

from __future__ import annotations

import numpy as np

from cbfocus.graph.builder import CameraFrame, FocusObject, GraphBuilder
from cbfocus.graph.scene_graph import FrameMeta, SceneGraph
from cbfocus.perception.camera import Camera
from cbfocus.perception.segment import OracleSegmenter
from cbfocus.planner.skills import SKILLS
from cbfocus.relations.base import GripperState
from cbfocus.relations.geometric import GeometricRelations


def _np(x) -> np.ndarray:
    return x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)


def id_to_name(env) -> dict[int, str]:
    return {int(k): v.name for k, v in env.unwrapped.segmentation_id_map.items()}


def camera_frames(env, obs: dict) -> list[CameraFrame]:
    """One frame per camera of an ``rgb+depth+segmentation`` observation (first env)."""
    ids = id_to_name(env)
    out = []
    for name, data in obs["sensor_data"].items():
        p = obs["sensor_param"][name]
        w2c = np.eye(4)
        w2c[:3, :4] = _np(p["extrinsic_cv"])[0]
        cam = Camera(_np(p["intrinsic_cv"])[0], np.linalg.inv(w2c), name=name)
        depth = _np(data["depth"])[0, ..., 0]                  # millimetres, int16
        out.append(CameraFrame(depth.astype(np.int32), cam, _np(data["rgb"])[0].astype(np.uint8),
                               {"segmentation": _np(data["segmentation"])[0, ..., 0].astype(np.int32),
                                "id_to_name": ids}))
    return out


def gripper_state(env) -> tuple[GripperState, np.ndarray]:
    u = env.unwrapped
    tcp = _np(u.agent.tcp.pose.to_transformation_matrix())[0]
    qpos = _np(u.agent.robot.get_qpos())[0]
    width = float(qpos[-2:].sum())  # the two finger joints
    # fingers short of fully open (0.08) are taken as closing: the state has no command
    return GripperState(tcp[:3, 3], width, width < 0.075), tcp


def robot_state(env) -> np.ndarray:
    return _np(env.unwrapped.agent.robot.get_qpos())[0].astype(np.float32)


def default_builder(points_per_node: int = 100) -> GraphBuilder:
    return GraphBuilder(OracleSegmenter(), GeometricRelations(), points_per_node=points_per_node)


def skill_graph(env, obs: dict, skill: str, names: dict[str, str], builder: GraphBuilder | None = None,
                frame: int = 0) -> SceneGraph:
    """The focused graph of ``skill`` (its slots bound by ``names``) for one observation."""
    s = SKILLS[skill]
    objects = [FocusObject(names[slot], role) for slot, role in s.roles]
    gripper, tcp = gripper_state(env)
    b = builder or default_builder()
    return b.build(camera_frames(env, obs), objects, gripper=gripper, tcp_pose=tcp, robot_state=robot_state(env),
                   meta=FrameMeta("", frame, s.text(**names))).graph
