"""Family 1, "cube out and in": a bin, a red cube and a blue cube.

Atomic skills and their training scenes (plain table, only that skill's objects):

* ``CBF-TakeOutOfBin-v1`` — skill ``take_out_of_bin``: the red cube starts inside the bin;
  success: it is out of the bin, released, at rest.
* ``CBF-PutIntoBin-v1`` — skill ``put_into_bin``: the blue cube starts outside; success: it is
  inside, released, at rest.

Composition scene ``CBF-CubeOutAndIn-v1``: both cubes (red inside, blue outside), instruction
"put the blue cube into the bin so that only the blue cube remains inside"; the score is the
fraction of the two sub-skills completed.

Observations follow ManiSkill (``obs_mode="rgb+depth+segmentation"`` gives a 128x128 camera);
control is ``pd_joint_pos`` as in the paper's code.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs import Pose

CUBE_HALF = 0.02
BIN_INNER_HALF = 0.08   # inner half side of the square bin (room for the open fingers)
BIN_WALL = 0.005        # wall half thickness
BIN_HEIGHT = 0.05       # wall height
RED, BLUE, BROWN = [220, 30, 30, 255], [30, 60, 220, 255], [140, 90, 40, 255]


class CubeBinEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["panda"]
    variant = "composition"
    instruction = "put the blue cube into the bin so that only the blue cube remains inside"

    def __init__(self, *args, robot_uids="panda", robot_init_qpos_noise=0.02, **kwargs):
        self.robot_init_qpos_noise = robot_init_qpos_noise
        kwargs.setdefault("control_mode", "pd_joint_pos")
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ---- scene ----------------------------------------------------------------------------
    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=[0.35, 0.0, 0.45], target=[-0.05, 0.0, 0.0])
        return [CameraConfig("base_camera", pose=pose, width=128, height=128, fov=np.pi / 2.5, near=0.01, far=10)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.6, -0.4, 0.5], [0.0, 0.0, 0.05])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1, near=0.01, far=100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _build_bin(self):
        b = self.scene.create_actor_builder()
        h, w, z = BIN_INNER_HALF + BIN_WALL, BIN_WALL, BIN_HEIGHT / 2
        parts = [(sapien.Pose([0, 0, BIN_WALL / 2]), [h, h, BIN_WALL / 2]),
                 (sapien.Pose([h, 0, z]), [w, h, z]), (sapien.Pose([-h, 0, z]), [w, h, z]),
                 (sapien.Pose([0, h, z]), [h, w, z]), (sapien.Pose([0, -h, z]), [h, w, z])]
        mat = sapien.render.RenderMaterial(base_color=np.array(BROWN) / 255)
        for pose, half in parts:
            b.add_box_collision(pose, half)
            b.add_box_visual(pose, half, material=mat)
        b.initial_pose = sapien.Pose(p=[0.05, 0, 0])
        return b.build_kinematic(name="bin")

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.bin = self._build_bin()
        self.objects = {"bin": self.bin}
        if self.variant in ("take_out", "composition"):
            self.red = actors.build_cube(self.scene, CUBE_HALF, color=np.array(RED) / 255, name="red_cube",
                                         initial_pose=sapien.Pose(p=[0.05, 0, 0.03]))
            self.objects["red cube"] = self.red
        if self.variant in ("put_in", "composition"):
            self.blue = actors.build_cube(self.scene, CUBE_HALF, color=np.array(BLUE) / 255, name="blue_cube",
                                          initial_pose=sapien.Pose(p=[-0.1, 0.15, 0.02]))
            self.objects["blue cube"] = self.blue

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            n = len(env_idx)
            self.table_scene.initialize(env_idx)
            bin_xy = torch.zeros((n, 3))
            bin_xy[:, 0] = torch.rand(n) * 0.06 + 0.02
            bin_xy[:, 1] = torch.rand(n) * 0.1 - 0.05
            self.bin.set_pose(Pose.create_from_pq(p=bin_xy, q=[1, 0, 0, 0]))
            if hasattr(self, "red"):
                p = bin_xy.clone()
                p[:, :2] += (torch.rand((n, 2)) * 2 - 1) * 0.02
                p[:, 2] = BIN_WALL + CUBE_HALF
                self.red.set_pose(Pose.create_from_pq(p=p, q=[1, 0, 0, 0]))
            if hasattr(self, "blue"):
                p = torch.zeros((n, 3))
                p[:, 0] = torch.rand(n) * 0.08 - 0.12
                side = torch.where(torch.rand(n) < 0.5, -1.0, 1.0)
                p[:, 1] = side * (torch.rand(n) * 0.06 + 0.16)
                p[:, 2] = CUBE_HALF
                self.blue.set_pose(Pose.create_from_pq(p=p, q=[1, 0, 0, 0]))

    # ---- predicates -----------------------------------------------------------------------
    def inside_bin(self, actor) -> torch.Tensor:
        off = actor.pose.p - self.bin.pose.p
        xy = torch.all(torch.abs(off[:, :2]) <= BIN_INNER_HALF, dim=1)
        return xy & (off[:, 2] < BIN_HEIGHT)

    def released(self, actor) -> torch.Tensor:
        return ~self.agent.is_grasping(actor) & actor.is_static(lin_thresh=1e-2, ang_thresh=0.5)

    def sub_skill_success(self) -> dict[str, torch.Tensor]:
        out = {}
        if hasattr(self, "red"):
            out["take_out_of_bin"] = ~self.inside_bin(self.red) & self.released(self.red) & \
                (self.red.pose.p[:, 2] < CUBE_HALF + 0.01)
        if hasattr(self, "blue"):
            out["put_into_bin"] = self.inside_bin(self.blue) & self.released(self.blue)
        return out

    def evaluate(self):
        subs = self.sub_skill_success()
        done = torch.stack(list(subs.values()), dim=1).float()
        return {**subs, "score": done.mean(dim=1), "success": done.all(dim=1).bool()}

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.agent.tcp.pose.raw_pose)

    def compute_dense_reward(self, obs, action, info):
        return info["score"].float()

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info)


@register_env("CBF-TakeOutOfBin-v1", max_episode_steps=200)
class TakeOutOfBinEnv(CubeBinEnv):
    variant = "take_out"
    instruction = "remove the red cube from the bin"


@register_env("CBF-PutIntoBin-v1", max_episode_steps=200)
class PutIntoBinEnv(CubeBinEnv):
    variant = "put_in"
    instruction = "put the blue cube into the bin"


@register_env("CBF-CubeOutAndIn-v1", max_episode_steps=400)
class CubeOutAndInEnv(CubeBinEnv):
    variant = "composition"
