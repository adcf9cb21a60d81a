"""Families 4 ("tools usage") and 5 ("obstacle avoidance"): a red L-shaped tool, a yellow
stick, a blue and a green cube and, in family 5, obstacles.

Tool frames: both tools lie along their local +x with their origin at the back end (the end
the robot holds); the L tool's hook sticks out to its local +y at the front end.

Atomic skills and their training scenes:

* ``CBF-PullCubeWithTool-v1`` — ``pull_cube_with_tool``: hook the far blue cube with the red
  L tool and pull it back (towards the robot, -x).
* ``CBF-PushCubeWithStick-v1`` — ``push_cube_with_stick``: push the near green cube away (+x)
  with the yellow stick.

Success: the cube moved at least ``DISPLACEMENT`` along its direction (-x for pulls, +x for
pushes) from where it started and rests on the table, and the hand has let go of the tool, which
lies still (the expert puts it back where it was taken). Without the release, a composition's
next sub-goal began with this tool in the hand, and the pulled cube was dragged on with it.

The env keyword ``layout="composition"`` draws an atomic scene's cube where its family's
composition scene puts it (the pulled cube right of the middle, the pushed one left of it), with
only the skill's own objects: demonstrations recorded so (``python -m cbfocus.sim demos --layout
composition``) cover the composition's positions in plain scenes.

Composition scene ``CBF-ToolsUsage-v1``: both tools and both cubes; "pull back the blue cube
with red tool and push away the green cube with yellow tool", or, drawn from the seed, the
reverse (the green cube pulled, the blue one pushed). Varied by default.

Family 5 puts a loose block (the "pull obstacle", "push obstacle") where a straight stroke
would hit it, so the cube has to go diagonally, about 30 degrees off the straight line:

* ``CBF-PullAroundObstacleLeft-v1`` — ``pull_around_obstacle_left``: the block lies about
  22 cm behind the blue cube, right of its line, where the L tool's handle and the hand pass in
  a straight pull; pull back and to the left (+y) past it.
* ``CBF-PullAroundObstacleRight-v1`` — ``pull_around_obstacle_right``: the block lies across
  that line; pull back and to the right (-y) past it. (The hook sticks out to the left of the
  handle, so the handle always trails on the cube's right: the block is placed where the
  handle, not only the cube, would hit it.)
* ``CBF-PushPastObstacle-v1`` — ``push_past_obstacle``: the block lies 9 cm in front of the
  green cube, slightly right of its line; push away and to the left past it.

Success: as in family 4 (at least ``DISPLACEMENT`` back, or away, and resting on the table), and
also at least ``LATERAL`` (4 cm) sideways to the skill's side — +y for the left pull and for the
push, -y for the right pull; the expert's 30-degree strokes move the cube 7.4-9 cm sideways, a
straight one under 1 cm — and the block moved less than ``STILL`` (2 cm) in the table plane.
The planner's completion predicates (``cbfocus.planner.skills``) check the same on the scene
graph's centroids, with the same thresholds. Composition scenes
``CBF-ObstacleAvoidance-v1`` (the pull side drawn from the seed; "pull one cube back with red
tool and push another cube away with yellow tool, while avoiding the obstacles") and the held-out
``CBF-ObstacleAvoidanceBricks-v1``, whose blocks are rows of three small bricks, a shape no
training scene shows.
"""

from __future__ import annotations

import torch

from mani_skill.utils.registration import register_env

from cbfocus.planner.skills import DISPLACEMENT, LATERAL, STILL
from cbfocus.benchmark import LAYOUTS   # "training" (y in [-0.08, 0.08] m) or "composition"
from cbfocus.sim.tasks.base import FocusTableEnv, SceneVariation, episode_limit, set_xy
from cbfocus.sim.tasks.shapes import (BLUE, CUBE_HALF, GREEN, RED, TOOL_HALF_H, YELLOW, build_l_tool, build_obstacle,
                                      build_stick, cube)

GRIP_AT = 0.08                                               # where the hand holds a tool, from its back end
PULL_SKILLS = ("pull_cube_with_tool", "pull_around_obstacle_left", "pull_around_obstacle_right")
PUSH_SKILLS = ("push_cube_with_stick", "push_past_obstacle")
OBSTACLE_SKILLS = ("pull_around_obstacle_left", "pull_around_obstacle_right", "push_past_obstacle")
# the side each family-5 stroke moves its cube to, along y (+1: left, as seen from the robot)
SIDEWAYS = {"pull_around_obstacle_left": 1.0, "pull_around_obstacle_right": -1.0, "push_past_obstacle": 1.0}
PULL_OBSTACLE_BEHIND = 0.22              # how far behind the pulled cube the block lies
PUSH_OBSTACLE_AHEAD = 0.09               # how far in front of the pushed cube


def tool_bindings(skills, reverse: bool = False) -> dict[str, dict[str, str]]:
    """Slot bindings of the tool skills; ``reverse`` swaps which cube is pulled and which pushed."""
    pull_cube, push_cube = ("green cube", "blue cube") if reverse else ("blue cube", "green cube")
    out = {}
    for s in skills:
        pull = s in PULL_SKILLS
        b = {"obj": pull_cube, "tool": "red tool"} if pull else {"obj": push_cube, "tool": "yellow tool"}
        if s in OBSTACLE_SKILLS:
            b["obstacle"] = "pull obstacle" if pull else "push obstacle"
        out[s] = b
    return out


def _u(n: int, lo: float, hi: float) -> torch.Tensor:
    return lo + torch.rand(n) * (hi - lo)


class ToolsEnv(FocusTableEnv):
    family = "tools_usage"
    skills = ("pull_cube_with_tool", "push_cube_with_stick")
    case = "fixed"          # "fixed" or "random" (the composition may swap the cubes' roles per episode)
    pull_side = "left"      # family 5: the side a pull passes its block on; "random" draws it per episode
    bricks = False          # family 5 held out: the blocks are rows of bricks
    bindings = tool_bindings(skills)
    instruction = "pull back the blue cube with red tool and push away the green cube with yellow tool"

    def __init__(self, *args, layout: str = "training", **kwargs):
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.layout = layout
        super().__init__(*args, **kwargs)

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
        if any(s in OBSTACLE_SKILLS and s in PULL_SKILLS for s in self.skills):
            o["pull obstacle"] = build_obstacle(self.scene, "pull_obstacle", self.bricks)
        if "push_past_obstacle" in self.skills:
            o["push obstacle"] = build_obstacle(self.scene, "push_obstacle", self.bricks)
        return o

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        cls.bindings = tool_bindings(cls.skills)

    def episode_bindings(self) -> dict[str, dict[str, str]]:
        return tool_bindings(self.episode_skills(), getattr(self, "_reverse", False))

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
        both = ("red tool" in o and "yellow tool" in o) or self.layout == "composition"
        side = self.pull_side if self.pull_side != "random" else ("left" if bool(torch.rand(1) < 0.5) else "right")
        self._pull_side = side
        obstacles = "pull obstacle" in o or "push obstacle" in o
        if pull_cube in o:
            # with obstacles, a pull to the left needs room on its left, one to the right on its right
            y = ((_u(n, -0.14, -0.06) if side == "left" else _u(n, -0.08, -0.02)) if obstacles else _u(n, -0.12, -0.04)) \
                if both else _u(n, -0.08, 0.08)
            set_xy(o[pull_cube], torch.stack([_u(n, 0.14, 0.2), y], 1), CUBE_HALF, _u(n, -0.3, 0.3))
        if push_cube in o:
            y = (_u(n, 0.1, 0.16) if obstacles else _u(n, 0.06, 0.14)) if both else _u(n, -0.08, 0.08)
            set_xy(o[push_cube], torch.stack([_u(n, -0.06, 0.02), y], 1), CUBE_HALF, _u(n, -0.3, 0.3))
        if "pull obstacle" in o:   # where the handle (left) or the cube and handle (right) would hit it
            c = o[pull_cube].pose.p[:, :2]
            dy = -0.05 if side == "left" else 0.0
            set_xy(o["pull obstacle"], torch.stack([c[:, 0] - PULL_OBSTACLE_BEHIND, c[:, 1] + dy], 1), 0.0)
        if "push obstacle" in o:
            c = o[push_cube].pose.p[:, :2]
            set_xy(o["push obstacle"], torch.stack([c[:, 0] + PUSH_OBSTACLE_AHEAD, c[:, 1] - 0.025], 1), 0.0)
        self._start = {k: a.pose.p.clone() for k, a in o.items()}

    def displaced(self, name: str, direction: float) -> torch.Tensor:
        """Moved at least ``DISPLACEMENT`` along x (``direction`` -1: towards the robot) and on the table."""
        p = self.objects[name].pose.p
        return (direction * (p[:, 0] - self._start[name][:, 0]) >= DISPLACEMENT) & (p[:, 2] < CUBE_HALF + 0.01)

    def lateral(self, name: str, side: float) -> torch.Tensor:
        """Moved at least ``LATERAL`` along y to ``side`` (+1: left, -1: right)."""
        return side * (self.objects[name].pose.p[:, 1] - self._start[name][:, 1]) >= LATERAL

    def still(self, name: str) -> torch.Tensor:
        """Moved less than ``STILL`` in the table plane."""
        return torch.linalg.norm(self.objects[name].pose.p[:, :2] - self._start[name][:, :2], dim=1) < STILL

    def skill_success(self, skill: str, b: dict[str, str]) -> torch.Tensor:
        """``skill``'s success check with the objects ``b`` (any skill of the family, not only the
        episode's: a left pull's objects checked as a right pull, say)."""
        ok = self.displaced(b["obj"], -1.0 if skill in PULL_SKILLS else 1.0) & self.released(self.objects[b["tool"]])
        if skill in OBSTACLE_SKILLS:
            ok = ok & self.lateral(b["obj"], SIDEWAYS[skill]) & self.still(b["obstacle"])
        return ok

    def sub_skill_success(self) -> dict[str, torch.Tensor]:
        return {s: self.skill_success(s, b) for s, b in self.episode_bindings().items()}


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


class ObstacleEnv(ToolsEnv):
    family = "obstacle_avoidance"

    def episode_skills(self) -> list[str]:
        if len(self.skills) == 1:
            return list(self.skills)
        return [f"pull_around_obstacle_{self._pull_side}", "push_past_obstacle"]


@register_env("CBF-PullAroundObstacleLeft-v1", max_episode_steps=episode_limit(["pull_around_obstacle_left"]))
class PullLeftEnv(ObstacleEnv):
    skills, pull_side = ("pull_around_obstacle_left",), "left"
    instruction = "pull back the blue cube with the red tool around the left of the pull obstacle"


@register_env("CBF-PullAroundObstacleRight-v1", max_episode_steps=episode_limit(["pull_around_obstacle_right"]))
class PullRightEnv(ObstacleEnv):
    skills, pull_side = ("pull_around_obstacle_right",), "right"
    instruction = "pull back the blue cube with the red tool around the right of the pull obstacle"


@register_env("CBF-PushPastObstacle-v1", max_episode_steps=episode_limit(["push_past_obstacle"]))
class PushPastEnv(ObstacleEnv):
    skills = ("push_past_obstacle",)
    instruction = "push away the green cube with the yellow tool avoiding the push obstacle"


_AVOID = ("pull_around_obstacle_left", "pull_around_obstacle_right", "push_past_obstacle")


@register_env("CBF-ObstacleAvoidance-v1", max_episode_steps=episode_limit(["pull_around_obstacle_left", "push_past_obstacle"]))
class ObstacleAvoidanceEnv(ObstacleEnv):
    skills, case, pull_side = _AVOID, "random", "random"
    instruction = ("pull one cube back with red tool and push another cube away with yellow tool, "
                   "while avoiding the obstacles")
    default_variation = SceneVariation.composition()


@register_env("CBF-ObstacleAvoidanceBricks-v1",
              max_episode_steps=episode_limit(["pull_around_obstacle_left", "push_past_obstacle"]))
class ObstacleAvoidanceBricksEnv(ObstacleAvoidanceEnv):
    bricks = True
