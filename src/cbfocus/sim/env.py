"""A benchmark scene and what the robot reads from it: :func:`make_env`, and a ManiSkill
``rgb+depth+segmentation`` observation as the library's camera frames, gripper state, robot
state and runner observation. The demonstrations' conversion (:mod:`cbfocus.sim.convert`) and
the closed-loop episodes (:mod:`cbfocus.sim.episodes`) both read the env through this module,
so a policy is trained on the observation it is served."""

from __future__ import annotations

import numpy as np

from cbfocus.graph.builder import CameraFrame
from cbfocus.perception.camera import Camera
from cbfocus.relations.base import GripperState
from cbfocus.runner.stages import Observation

# SAPIEN frees its render engine, and with it the lookup tables it builds for the first picture
# (15-30 s of lavapipe work on this machine), once the last env holding it is collected. An
# episode per env would pay that every time: the last env made is kept (closed or not), so the
# next one in this process starts in about half a second.
_LAST_ENV: list = []


def make_env(env_id: str, env_kwargs: dict | None = None, render: bool = False):
    """A benchmark scene with the cameras on (``obs_mode`` rgb+depth+segmentation unless given)."""
    import gymnasium as gym

    import cbfocus.sim.tasks  # noqa: F401  (registers the scenes)

    kw = dict(env_kwargs or {})
    kw.setdefault("obs_mode", "rgb+depth+segmentation")
    if render:
        kw["render_mode"] = "rgb_array"
    env = gym.make(env_id, **kw)
    _LAST_ENV[:] = [env]   # the previous one goes only now, after the new one holds the engine
    return env


def to_numpy(x) -> np.ndarray:
    """A ManiSkill tensor (torch, batched) or anything array-like as a numpy array."""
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
        w2c[:3, :4] = to_numpy(p["extrinsic_cv"])[0]
        cam = Camera(to_numpy(p["intrinsic_cv"])[0], np.linalg.inv(w2c), name=name)
        depth = to_numpy(data["depth"])[0, ..., 0]                  # millimetres, int16
        out.append(CameraFrame(depth.astype(np.int32), cam, to_numpy(data["rgb"])[0].astype(np.uint8),
                               {"segmentation": to_numpy(data["segmentation"])[0, ..., 0].astype(np.int32),
                                "id_to_name": ids}))
    return out


def gripper_state(env) -> tuple[GripperState, np.ndarray]:
    u = env.unwrapped
    tcp = to_numpy(u.agent.tcp.pose.to_transformation_matrix())[0]
    qpos = to_numpy(u.agent.robot.get_qpos())[0]
    width = float(qpos[-2:].sum())  # the two finger joints
    # fingers short of fully open (0.08) are taken as closing: the state has no command
    return GripperState(tcp[:3, 3], width, width < 0.075), tcp


def robot_state(env) -> np.ndarray:
    return to_numpy(env.unwrapped.agent.robot.get_qpos())[0].astype(np.float32)


def observation(env, obs: dict) -> Observation:
    """A ManiSkill ``rgb+depth+segmentation`` observation as the runner's observation."""
    gripper, tcp = gripper_state(env)
    return Observation(camera_frames(env, obs), robot_state(env), gripper, tcp)
