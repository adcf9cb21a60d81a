"""Family 3, "blocks stacking game": a red, a green and a purple cube and the grey centre area
(a flat disc of radius 5 cm at the table's centre, world (0, 0)).

Atomic skills and their training scenes:

* ``CBF-PushStackToCenter-v1`` — ``push_stack_to_center``: the green cube sits on the red one;
  push the two together into the centre area. Success: the red cube's centre is within
  ``CENTER_RADIUS`` of the centre, on the table, with the green cube still on it, neither held.
* ``CBF-LiftCubeToCenter-v1`` — ``lift_cube_to_center``: the red cube is behind the green one
  (farther from the robot, the green cube on the straight path to the centre); lift the red
  cube over it to the centre. Success: the red cube in the centre area, on the table, released,
  and the green cube not pushed more than 2 cm.
* ``CBF-StackCube-v1`` — ``stack_cube``: the red cube is in the centre area; stack the purple
  cube on it. Success: the purple cube rests on the red one (centres within 2.5 cm in xy, one
  cube height apart), released.

Composition scene ``CBF-StackingGame-v1``: all three cubes, instruction "move the red cube to
the center while avoiding the green cube, and then stack the purple cube on top of the red cube
if there is no other cube on it". Each episode draws one of two cases from its seed:

* *blocked*: the green cube stands between the red cube and the centre; sub-skills
  ``lift_cube_to_center`` then ``stack_cube``;
* *stacked*: the green cube lies on the red one; sub-skill ``push_stack_to_center`` (the red
  cube then has a cube on it, so the purple one is not stacked).
"""

from __future__ import annotations

import torch

from mani_skill.utils.registration import register_env

from cbfocus.sim.tasks.base import FocusTableEnv, SceneVariation, episode_limit, set_xy
from cbfocus.sim.tasks.shapes import CUBE_HALF, GREEN, PURPLE, RED, build_flat_ellipse, cube, rgba

CENTER_RADIUS = 0.05
CENTER = (0.0, 0.0)
GREY = rgba(170, 170, 170)
NAMES = {"red cube": ("red_cube", RED), "green cube": ("green_cube", GREEN), "purple cube": ("purple_cube", PURPLE)}


def _polar(n: int, r0: float, r1: float, spread: float) -> torch.Tensor:
    """Spots at a distance in [r0, r1] from the centre, away from the robot (+x) within ``spread`` rad."""
    r = r0 + torch.rand(n) * (r1 - r0)
    a = (torch.rand(n) * 2 - 1) * spread
    return torch.stack([CENTER[0] + r * torch.cos(a), CENTER[1] + r * torch.sin(a)], 1)


class StackingEnv(FocusTableEnv):
    family = "blocks_stacking"
    case = "blocked"        # "blocked", "stacked" or "random" (the composition: drawn per episode)
    skills = ("push_stack_to_center", "lift_cube_to_center", "stack_cube")
    bindings = {"push_stack_to_center": {"obj": "red cube", "top": "green cube"},
                "lift_cube_to_center": {"obj": "red cube", "obstacle": "green cube"},
                "stack_cube": {"obj": "purple cube", "target": "red cube"}}
    instruction = ("move the red cube to the center while avoiding the green cube, and then stack the purple cube "
                   "on top of the red cube if there is no other cube on it")
    cubes: tuple[str, ...] = ("red cube", "green cube", "purple cube")

    def _load_objects(self) -> dict:
        objects = {n: cube(self.scene, *NAMES[n]) for n in self.cubes}
        objects["center"] = build_flat_ellipse(self.scene, "center", GREY, CENTER_RADIUS, CENTER_RADIUS)
        return objects

    def episode_skills(self) -> list[str]:
        if self.case == "random":
            return ["push_stack_to_center"] if self._stacked else ["lift_cube_to_center", "stack_cube"]
        return list(self.skills)

    def keepout(self, name: str) -> float:
        return 0.1

    def _place_objects(self, n: int) -> None:
        o = self.objects
        set_xy(o["center"], torch.tensor([CENTER]).expand(n, 2), 0.0)
        self._stacked = self.case == "stacked" or (self.case == "random" and bool(torch.rand(1) < 0.5))
        if "stack_cube" in self.skills and self.case == "stack":   # red cube already in the centre area
            red = torch.tensor([CENTER]) + (torch.rand((n, 2)) * 2 - 1) * 0.02
        elif self._stacked:   # around the centre, within reach of a low push from behind
            red = _polar(n, 0.1, 0.15, 2.6)
            red[:, 0] = torch.clamp(red[:, 0], max=0.08)
        else:
            red = _polar(n, 0.12, 0.18, 0.6)
        set_xy(o["red cube"], red, CUBE_HALF, torch.rand(n) * 1.5)
        if "green cube" in o:
            if self._stacked:
                set_xy(o["green cube"], red + (torch.rand((n, 2)) * 2 - 1) * 0.005, 3 * CUBE_HALF + 0.001,
                       torch.rand(n) * 1.5)
            else:   # on the straight path from the red cube to the centre, about halfway
                t = 0.45 + torch.rand((n, 1)) * 0.15
                set_xy(o["green cube"], red * (1 - t) + torch.tensor([CENTER]) * t, CUBE_HALF, torch.rand(n) * 1.5)
        if "purple cube" in o:
            side = torch.where(red[:, 1:] > 0, -1.0, 1.0)
            p = torch.cat([torch.rand((n, 1)) * 0.16 - 0.1, side * (0.14 + torch.rand((n, 1)) * 0.08)], 1)
            set_xy(o["purple cube"], p, CUBE_HALF, torch.rand(n) * 1.5)
        self._green_start = o["green cube"].pose.p.clone() if "green cube" in o else None

    # ---- predicates -----------------------------------------------------------------------
    def in_center(self, name: str) -> torch.Tensor:
        a = self.objects[name]
        d = torch.linalg.norm(a.pose.p[:, :2] - torch.tensor([CENTER]), dim=1)
        return (d <= CENTER_RADIUS) & (a.pose.p[:, 2] < CUBE_HALF + 0.01)

    def stacked_on(self, top: str, bottom: str) -> torch.Tensor:
        t, b = self.objects[top].pose.p, self.objects[bottom].pose.p
        return (torch.linalg.norm(t[:, :2] - b[:, :2], dim=1) <= 0.025) & (torch.abs(t[:, 2] - b[:, 2] - 2 * CUBE_HALF) < 0.01)

    def sub_skill_success(self) -> dict[str, torch.Tensor]:
        o, out = self.objects, {}
        if "push_stack_to_center" in self.skills:
            out["push_stack_to_center"] = self.in_center("red cube") & self.stacked_on("green cube", "red cube") & \
                self.released(o["red cube"]) & self.released(o["green cube"])
        if "lift_cube_to_center" in self.skills:
            moved = torch.linalg.norm(o["green cube"].pose.p[:, :2] - self._green_start[:, :2], dim=1)
            out["lift_cube_to_center"] = self.in_center("red cube") & self.released(o["red cube"]) & (moved < 0.02)
        if "stack_cube" in self.skills:
            out["stack_cube"] = self.stacked_on("purple cube", "red cube") & self.released(o["purple cube"])
        return out


@register_env("CBF-PushStackToCenter-v1", max_episode_steps=episode_limit(["push_stack_to_center"]))
class PushStackEnv(StackingEnv):
    skills, case, cubes = ("push_stack_to_center",), "stacked", ("red cube", "green cube")
    instruction = "push the stacked red cube and green cube together to the center"


@register_env("CBF-LiftCubeToCenter-v1", max_episode_steps=episode_limit(["lift_cube_to_center"]))
class LiftCubeEnv(StackingEnv):
    skills, case, cubes = ("lift_cube_to_center",), "blocked", ("red cube", "green cube")
    instruction = "lift the red cube over the green cube and move it to the center"


@register_env("CBF-StackCube-v1", max_episode_steps=episode_limit(["stack_cube"]))
class StackCubeEnv(StackingEnv):
    skills, case, cubes = ("stack_cube",), "stack", ("red cube", "purple cube")
    instruction = "stack the purple cube on the red cube"


@register_env("CBF-StackingGame-v1", max_episode_steps=episode_limit(["lift_cube_to_center", "stack_cube"]))
class StackingGameEnv(StackingEnv):
    case = "random"
    default_variation = SceneVariation.composition()
