"""Family 4, "tools usage": a red L-shaped tool, a yellow stick, a blue and a green cube.

Tool frames: both tools lie along their local +x with their origin at the back end (the end
the robot holds); the L tool's hook sticks out to its local +y at the front end.

Atomic skills and their training scenes:

* ``CBF-PullCubeWithTool-v1`` — ``pull_cube_with_tool``: hook the far blue cube with the red
  L tool and pull it back (towards the robot, -x).
* ``CBF-PushCubeWithStick-v1`` — ``push_cube_with_stick``: push the near green cube away (+x)
  with the yellow stick.

Success: the cube moved at least ``DISPLACEMENT`` along its direction (-x for pulls, +x for
pushes) from where it started, and rests on the table.

Composition scene ``CBF-ToolsUsage-v1``: both tools and both cubes; "pull back the blue cube
with red tool and push away the green cube with yellow tool", or, drawn from the seed, the
reverse (the green cube pulled, the blue one pushed). Varied by default.
"""

from __future__ import annotations

import sapien
import torch

from mani_skill.utils.registration import register_env

from cbfocus.sim.tasks.base import (BLUE, CUBE_HALF, GREEN, RED, YELLOW, FocusTableEnv, SceneVariation, cube,
                                    episode_limit, set_xy)

TOOL_LEN, TOOL_HALF_W, TOOL_HALF_H = 0.2, 0.0125, 0.0125     # handle (and stick) length, half width, half height
HOOK_LEN = 0.07                                              # how far the hook sticks out sideways
GRIP_AT = 0.08                                               # where the hand holds a tool, from its back end
DISPLACEMENT = 0.1
PULL_SKILLS = ("pull_cube_with_tool",)
PUSH_SKILLS = ("push_cube_with_stick",)


def tool_bindings(skills, reverse: bool = False) -> dict[str, dict[str, str]]:
    """Slot bindings of the tool skills; ``reverse`` swaps which cube is pulled and which pushed."""
    pull_cube, push_cube = ("green cube", "blue cube") if reverse else ("blue cube", "green cube")
    return {s: {"obj": pull_cube, "tool": "red tool"} if s in PULL_SKILLS else {"obj": push_cube, "tool": "yellow tool"}
            for s in skills}


def build_l_tool(scene, name: str, color):
    b = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=list(color))
    handle = (sapien.Pose([TOOL_LEN / 2, 0, 0]), [TOOL_LEN / 2, TOOL_HALF_W, TOOL_HALF_H])
    hook = (sapien.Pose([TOOL_LEN - TOOL_HALF_W, TOOL_HALF_W + HOOK_LEN / 2, 0]), [TOOL_HALF_W, HOOK_LEN / 2, TOOL_HALF_H])
    for pose, half in (handle, hook):
        b.add_box_collision(pose, half)
        b.add_box_visual(pose, half, material=mat)
    b.initial_pose = sapien.Pose([0, 0, TOOL_HALF_H + 1.0])
    return b.build(name=name)


def build_stick(scene, name: str, color):
    b = scene.create_actor_builder()
    pose, half = sapien.Pose([TOOL_LEN / 2, 0, 0]), [TOOL_LEN / 2, TOOL_HALF_W, TOOL_HALF_H]
    b.add_box_collision(pose, half)
    b.add_box_visual(pose, half, material=sapien.render.RenderMaterial(base_color=list(color)))
    b.initial_pose = sapien.Pose([0, 0, TOOL_HALF_H + 1.0])
    return b.build(name=name)


def _u(n: int, lo: float, hi: float) -> torch.Tensor:
    return lo + torch.rand(n) * (hi - lo)


class ToolsEnv(FocusTableEnv):
    family = "tools"
    skills = ("pull_cube_with_tool", "push_cube_with_stick")
    case = "fixed"          # "fixed" or "random" (the composition may swap the cubes' roles per episode)
    bindings = tool_bindings(skills)
    instruction = "pull back the blue cube with red tool and push away the green cube with yellow tool"

    def _load_objects(self) -> dict:
        o = {}
        pulls = [s for s in self.skills if s in PULL_SKILLS]
        pushes = [s for s in self.skills if s in PUSH_SKILLS]
        if pulls or self.case == "random":
            o["blue cube"] = cube(self.scene, "blue_cube", BLUE)
            o["red tool"] = build_l_tool(self.scene, "red_tool", RED)
        if pushes or self.case == "random":
            o["green cube"] = cube(self.scene, "green_cube", GREEN)
            o["yellow tool"] = build_stick(self.scene, "yellow_tool", YELLOW)
        return o

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        cls.bindings = tool_bindings(cls.skills)

    def episode_bindings(self) -> dict[str, dict[str, str]]:
        return tool_bindings(self.skills, getattr(self, "_reverse", False))

    def keepout(self, name: str) -> float:
        return 0.22 if "tool" in name else 0.1

    def _place_objects(self, n: int) -> None:
        o = self.objects
        self._reverse = self.case == "random" and bool(torch.rand(1) < 0.5)
        pull_cube, push_cube = ("green cube", "blue cube") if self._reverse else ("blue cube", "green cube")
        if "red tool" in o:   # the tools lie on the robot's side of the table, the L tool on the right
            set_xy(o["red tool"], torch.stack([_u(n, -0.3, -0.24), _u(n, -0.28, -0.22)], 1), TOOL_HALF_H)
        if "yellow tool" in o:
            set_xy(o["yellow tool"], torch.stack([_u(n, -0.3, -0.24), _u(n, 0.24, 0.3)], 1), TOOL_HALF_H)
        both = "red tool" in o and "yellow tool" in o
        if pull_cube in o:
            y = _u(n, -0.12, -0.04) if both else _u(n, -0.08, 0.08)
            set_xy(o[pull_cube], torch.stack([_u(n, 0.14, 0.2), y], 1), CUBE_HALF, _u(n, -0.3, 0.3))
        if push_cube in o:
            y = _u(n, 0.06, 0.14) if both else _u(n, -0.08, 0.08)
            set_xy(o[push_cube], torch.stack([_u(n, -0.06, 0.02), y], 1), CUBE_HALF, _u(n, -0.3, 0.3))
        self._start = {k: a.pose.p.clone() for k, a in o.items()}

    def displaced(self, name: str, direction: float) -> torch.Tensor:
        p = self.objects[name].pose.p
        return (direction * (p[:, 0] - self._start[name][:, 0]) >= DISPLACEMENT) & (p[:, 2] < CUBE_HALF + 0.01)

    def sub_skill_success(self) -> dict[str, torch.Tensor]:
        return {s: self.displaced(b["obj"], -1.0 if s in PULL_SKILLS else 1.0) for s, b in self.episode_bindings().items()}


@register_env("CBF-PullCubeWithTool-v1", max_episode_steps=episode_limit(["pull_cube_with_tool"]))
class PullCubeEnv(ToolsEnv):
    skills = ("pull_cube_with_tool",)
    instruction = "pull back the blue cube with the red tool"


@register_env("CBF-PushCubeWithStick-v1", max_episode_steps=episode_limit(["push_cube_with_stick"]))
class PushCubeEnv(ToolsEnv):
    skills = ("push_cube_with_stick",)
    instruction = "push away the green cube with the yellow tool"


@register_env("CBF-ToolsUsage-v1", max_episode_steps=episode_limit(["pull_cube_with_tool", "push_cube_with_stick"]))
class ToolsUsageEnv(ToolsEnv):
    case = "random"
    default_variation = SceneVariation.composition()

    @property
    def instruction(self) -> str:  # the reverse case names the cubes the other way round
        a, b = ("green", "blue") if getattr(self, "_reverse", False) else ("blue", "green")
        return f"pull back the {a} cube with red tool and push away the {b} cube with yellow tool"
