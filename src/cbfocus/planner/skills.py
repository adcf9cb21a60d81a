"""The 13 atomic skills of the benchmark's five task families, in one registry.

Each skill names the roles of its focused objects and builds its completion predicate
for concrete object names. The names in ``objects`` are the defaults of the benchmark
scenes; a sub-goal may bind other names to the same roles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from cbfocus.benchmark import FAMILIES
from cbfocus.graph.scene_graph import Role
from cbfocus.planner.predicates import (
    AllOf, DisplacedPredicate, HandEmptyPredicate, Predicate, RegionPredicate, StillPredicate, WithinPredicate, rel,
)

GRIPPER = "gripper"
TOWARDS_ROBOT = (-1.0, 0.0, 0.0)   # the robot base sits at -x of the table centre
AWAY_FROM_ROBOT = (1.0, 0.0, 0.0)
LEFT, RIGHT = (0.0, 1.0, 0.0), (0.0, -1.0, 0.0)   # as seen from the robot
TABLE_CENTER = (0.0, 0.0)
# the tool skills' thresholds, shared with the benchmark's success checks (cbfocus.sim.tasks.tools)
DISPLACEMENT = 0.1      # how far a tool stroke moves its cube along the stroke (x)
LATERAL = 0.04          # family 5: and how far sideways (the expert's diagonal strokes: 7.4-9 cm)
STILL = 0.02            # family 5: how far the obstacle may move in the table plane


def _released(obj: str) -> Predicate:
    return rel(GRIPPER, "grasping", obj, negate=True)


def _let_go(tool: str) -> Predicate:
    """A tool skill's release: no ``grasping`` edge, and the fingers hold nothing. The hand hides
    most of the handle it holds, so the edge alone may drop out while the tool is held."""
    return AllOf(of=[_released(tool), HandEmptyPredicate()])


def _stroke(obj: str, direction) -> Predicate:
    return DisplacedPredicate(node=obj, direction=direction, distance=DISPLACEMENT)


def _around(direction, side):
    """Family 5: the cube moved along ``direction`` and sideways to ``side``, the obstacle left in
    place, the tool let go (as the env's check)."""
    return lambda obj, tool, obstacle: AllOf(of=[
        _stroke(obj, direction), DisplacedPredicate(node=obj, direction=side, distance=LATERAL),
        StillPredicate(node=obstacle, tolerance=STILL), _let_go(tool)])


# A sub-skill's step budget is this many times the scripted expert's median demonstration length,
# rounded up to 10 steps: the same allowance for every skill, short or long.
BUDGET_MULTIPLE = 2.0
# control steps (pd_joint_pos, 20 Hz) of the scripted expert's demonstrations in the skill's plain
# training scene, median over the data set's 100 (seeds from 0): ``python -m cbfocus.sim lengths``
# measures them (bench/results/expert_lengths.json, with the 95th percentiles)
EXPERT_MEDIAN_STEPS: dict[str, float] = {
    "take_out_of_bin": 169.0,
    "put_into_bin": 156.0,
    "place_apple_on_ellipse": 163.5,
    "place_banana_on_ellipse": 174.0,
    "place_cube_on_ellipse": 165.0,
    "push_stack_to_center": 192.5,
    "lift_cube_to_center": 181.0,
    "stack_cube": 155.0,
    "pull_cube_with_tool": 328.0,
    "push_cube_with_stick": 311.5,
    "pull_around_obstacle_left": 378.0,
    "pull_around_obstacle_right": 359.0,
    "push_past_obstacle": 360.0,
}


def budget_from_length(expert_median_steps: float) -> int:
    """The step budget of a skill whose expert takes ``expert_median_steps`` (median)."""
    return int(math.ceil(BUDGET_MULTIPLE * expert_median_steps / 10.0)) * 10


@dataclass(frozen=True)
class AtomicSkill:
    name: str
    family: str
    description: str                       # template; {slots} filled with object names
    roles: tuple[tuple[str, Role], ...]    # (slot, role) in node order after the gripper
    predicate: Callable[..., Predicate]     # slot values -> completion predicate
    # control steps (pd_joint_pos, 20 Hz) a sub-skill may take: for the benchmark's skills
    # budget_from_length of the expert's median (BUDGET_MULTIPLE times it)
    step_budget: int = 350

    def text(self, **names: str) -> str:
        return self.description.format(**names)


def _s(name, family, description, roles, predicate):
    assert family in FAMILIES, family
    return AtomicSkill(name, family, description, tuple(roles), predicate, budget_from_length(EXPERT_MEDIAN_STEPS[name]))


SKILLS: dict[str, AtomicSkill] = {s.name: s for s in [
    # 1. cube out and in
    _s("take_out_of_bin", "cube_out_in", "remove the {obj} from the {bin}",
       [("obj", Role.OBJECT), ("bin", Role.TARGET)],
       lambda obj, bin: AllOf(of=[rel(obj, "inside", bin, negate=True), _released(obj)])),
    _s("put_into_bin", "cube_out_in", "put the {obj} into the {bin}",
       [("obj", Role.OBJECT), ("bin", Role.TARGET)],
       lambda obj, bin: AllOf(of=[rel(obj, "inside", bin), _released(obj)])),
    # 2. sort by colour
    *[_s(f"place_{kind}_on_ellipse", "sort_by_color", "place the {obj} onto the {target}",
         [("obj", Role.OBJECT), ("target", Role.TARGET)],
         lambda obj, target: AllOf(of=[rel(obj, "on", target), WithinPredicate(node=obj, target=target),
                                       _released(obj)]))      # the env: the centre within the ellipse
      for kind in ("apple", "banana", "cube")],
    # 3. blocks stacking game
    _s("push_stack_to_center", "blocks_stacking", "push the stacked {obj} and {top} together to the center",
       [("obj", Role.OBJECT), ("top", Role.OBJECT)],
       lambda obj, top: AllOf(of=[RegionPredicate(node=obj, center=TABLE_CENTER, radius=0.05), rel(top, "on", obj)])),
    _s("lift_cube_to_center", "blocks_stacking", "lift the {obj} over the {obstacle} and move it to the center",
       [("obj", Role.OBJECT), ("obstacle", Role.OBSTACLE)],
       lambda obj, obstacle: AllOf(of=[RegionPredicate(node=obj, center=TABLE_CENTER, radius=0.05), _released(obj),
                                       StillPredicate(node=obstacle, tolerance=STILL)])),   # the env's "avoiding"
    _s("stack_cube", "blocks_stacking", "stack the {obj} on the {target}",
       [("obj", Role.OBJECT), ("target", Role.TARGET)],
       lambda obj, target: AllOf(of=[rel(obj, "on", target), _released(obj)])),
    # 4. tools usage
    _s("pull_cube_with_tool", "tools_usage", "pull back the {obj} with the {tool}",
       [("obj", Role.OBJECT), ("tool", Role.TOOL)],
       lambda obj, tool: AllOf(of=[_stroke(obj, TOWARDS_ROBOT), _let_go(tool)])),
    _s("push_cube_with_stick", "tools_usage", "push away the {obj} with the {tool}",
       [("obj", Role.OBJECT), ("tool", Role.TOOL)],
       lambda obj, tool: AllOf(of=[_stroke(obj, AWAY_FROM_ROBOT), _let_go(tool)])),
    # 5. obstacle avoidance
    _s("pull_around_obstacle_left", "obstacle_avoidance", "pull back the {obj} with the {tool} around the left of the {obstacle}",
       [("obj", Role.OBJECT), ("tool", Role.TOOL), ("obstacle", Role.OBSTACLE)], _around(TOWARDS_ROBOT, LEFT)),
    _s("pull_around_obstacle_right", "obstacle_avoidance",
       "pull back the {obj} with the {tool} around the right of the {obstacle}",
       [("obj", Role.OBJECT), ("tool", Role.TOOL), ("obstacle", Role.OBSTACLE)], _around(TOWARDS_ROBOT, RIGHT)),
    _s("push_past_obstacle", "obstacle_avoidance", "push away the {obj} with the {tool} avoiding the {obstacle}",
       [("obj", Role.OBJECT), ("tool", Role.TOOL), ("obstacle", Role.OBSTACLE)], _around(AWAY_FROM_ROBOT, LEFT)),
]}

