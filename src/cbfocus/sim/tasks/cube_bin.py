"""Family 1, "cube out and in": a bin, a red cube and a blue cube.

Atomic skills and their training scenes (plain table, only that skill's objects):

* ``CBF-TakeOutOfBin-v1`` — skill ``take_out_of_bin``: the red cube starts inside the bin;
  success: it is out of the bin, released, at rest.
* ``CBF-PutIntoBin-v1`` — skill ``put_into_bin``: the blue cube starts outside; success: it is
  inside, released, at rest.

Composition scene ``CBF-CubeOutAndIn-v1``: both cubes (red inside, blue outside), instruction
"put the blue cube into the bin so that only the blue cube remains inside"; the score is the
fraction of the two sub-skills completed. Composition scenes vary by default
(:meth:`SceneVariation.composition`); pass ``variation={}`` to ``gym.make`` for a plain one.

Observations follow ManiSkill (``obs_mode="rgb+depth+segmentation"`` gives a 128x128 camera);
control is ``pd_joint_pos`` as in the paper's code.
"""

from __future__ import annotations

import sapien
import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose

from cbfocus.sim.tasks.base import FocusTableEnv, SceneVariation, episode_limit, set_xy
from cbfocus.sim.tasks.shapes import BLUE, BROWN, CUBE_HALF, RED, build_boxes, cube

BIN_INNER_HALF = 0.08   # inner half side of the square bin (room for the open fingers)
BIN_WALL = 0.005        # wall half thickness
BIN_HEIGHT = 0.05       # wall height
__all__ = ["BIN_HEIGHT", "BIN_INNER_HALF", "BIN_WALL", "CUBE_HALF", "CubeBinEnv"]


class CubeBinEnv(FocusTableEnv):
    family = "cube_out_in"
    skills = ("take_out_of_bin", "put_into_bin")
    bindings = {"take_out_of_bin": {"obj": "red cube", "bin": "bin"},
                "put_into_bin": {"obj": "blue cube", "bin": "bin"}}
    instruction = "put the blue cube into the bin so that only the blue cube remains inside"

    def _build_bin(self):
        h, w, z = BIN_INNER_HALF + BIN_WALL, BIN_WALL, BIN_HEIGHT / 2
        parts = [(sapien.Pose([0, 0, BIN_WALL / 2]), [h, h, BIN_WALL / 2]),
                 (sapien.Pose([h, 0, z]), [w, h, z]), (sapien.Pose([-h, 0, z]), [w, h, z]),
                 (sapien.Pose([0, h, z]), [h, w, z]), (sapien.Pose([0, -h, z]), [h, w, z])]
        return build_boxes(self.scene, "bin", parts, BROWN, initial_z=0.0, kinematic=True)

    def _load_objects(self) -> dict:
        self.bin = self._build_bin()
        objects = {"bin": self.bin}
        if "take_out_of_bin" in self.skills:
            self.red = objects["red cube"] = cube(self.scene, "red_cube", RED)
        if "put_into_bin" in self.skills:
            self.blue = objects["blue cube"] = cube(self.scene, "blue_cube", BLUE)
        return objects

    def _place_objects(self, n: int) -> None:
        bin_xy = torch.stack([torch.rand(n) * 0.06 + 0.02, torch.rand(n) * 0.1 - 0.05], 1)
        self.bin.set_pose(Pose.create_from_pq(p=torch.cat([bin_xy, torch.zeros((n, 1))], 1), q=[1, 0, 0, 0]))
        if hasattr(self, "red"):
            set_xy(self.red, bin_xy + (torch.rand((n, 2)) * 2 - 1) * 0.02, BIN_WALL + CUBE_HALF)
        if hasattr(self, "blue"):
            side = torch.where(torch.rand(n) < 0.5, -1.0, 1.0)
            set_xy(self.blue, torch.stack([torch.rand(n) * 0.08 - 0.12, side * (torch.rand(n) * 0.06 + 0.16)], 1), CUBE_HALF)

    def keepout(self, name: str) -> float:
        return 0.16 if name == "bin" else 0.08

    # ---- predicates -----------------------------------------------------------------------
    def inside_bin(self, actor) -> torch.Tensor:
        off = actor.pose.p - self.bin.pose.p
        xy = torch.all(torch.abs(off[:, :2]) <= BIN_INNER_HALF, dim=1)
        return xy & (off[:, 2] < BIN_HEIGHT)

    def sub_skill_success(self) -> dict[str, torch.Tensor]:
        out = {}
        if hasattr(self, "red"):
            out["take_out_of_bin"] = ~self.inside_bin(self.red) & self.released(self.red) & \
                (self.red.pose.p[:, 2] < CUBE_HALF + 0.01)
        if hasattr(self, "blue"):
            out["put_into_bin"] = self.inside_bin(self.blue) & self.released(self.blue)
        return out


@register_env("CBF-TakeOutOfBin-v1", max_episode_steps=episode_limit(["take_out_of_bin"]))
class TakeOutOfBinEnv(CubeBinEnv):
    skills = ("take_out_of_bin",)
    instruction = "remove the red cube from the bin"


@register_env("CBF-PutIntoBin-v1", max_episode_steps=episode_limit(["put_into_bin"]))
class PutIntoBinEnv(CubeBinEnv):
    skills = ("put_into_bin",)
    instruction = "put the blue cube into the bin"


@register_env("CBF-CubeOutAndIn-v1", max_episode_steps=episode_limit(CubeBinEnv.skills))
class CubeOutAndInEnv(CubeBinEnv):
    default_variation = SceneVariation.composition()
