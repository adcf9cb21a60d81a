"""Instruction -> plan of sub-goals.

:class:`RuleBasedDecomposer` understands the instruction families of the benchmark (and
their paraphrases within the patterns below); anything else raises
:class:`DecompositionError` saying what it could not parse. An LLM decomposer (services)
implements the same :class:`Decomposer` interface.

Scene knowledge is optional: a scene graph of the whole scene (all objects, unfocused, with
the colour each was seen in: :meth:`~cbfocus.graph.builder.GraphBuilder.describe`) lets the
rules find which cubes lie in the bin, match objects to ellipses by colour, choose between the
stacking skills, bind "one cube" / "another cube" (the far cube is pulled back, the near one
pushed away), bind each stroke's obstacle (the one on its path) and pick the side to pull around
it. Without a scene (object names only, or nothing) the rules assume the benchmark's default
layout.
"""

from __future__ import annotations

import re
from typing import Protocol, runtime_checkable

from cbfocus.graph.scene_graph import Node, SceneGraph
from cbfocus.planner.plan import FocusObjectSpec, Plan, SubGoal
from cbfocus.planner.predicates import AllOf, rel
from cbfocus.planner.skills import SKILLS

COLORS = ("red", "green", "blue", "yellow", "purple", "orange", "pink", "cyan", "white", "black")


class DecompositionError(ValueError):
    pass


@runtime_checkable
class Decomposer(Protocol):
    name: str

    def decompose(self, instruction: str, scene: SceneGraph | list[str] | None = None, image=None) -> Plan:
        """``scene``: a scene graph of the whole scene, or its object names; ``image``: the first
        camera image (H, W, 3) for decomposers that look at it."""


def make_sub_goal(skill: str, precondition=None, **names: str) -> SubGoal:
    s = SKILLS[skill]
    objects = [FocusObjectSpec(name=names[slot], role=role) for slot, role in s.roles]
    return SubGoal(text=s.text(**names), skill=skill, objects=objects, predicate=s.predicate(**names),
                   precondition=precondition, step_budget=s.step_budget)


def _norm(text: str) -> str:
    return re.sub(r"\s+", " ", text.strip().lower().rstrip("."))


def _color_of(name: str) -> str | None:
    return next((c for c in COLORS if c in name.split()), None)


SORT_KINDS = ("apple", "banana", "cube")   # the objects with a sorting skill
PULL_SIDE_OFFSET = 0.025                   # m: an obstacle this far right of the pulled cube's line is passed on the left


def _kind(name: str) -> str | None:
    return next((k for k in SORT_KINDS if k in name.split()), None)


def _template(description: str) -> re.Pattern:
    """An atomic skill's description as a pattern with a named group per slot."""
    return re.compile(re.sub(r"\\\{(\w+)\\\}", r"(?P<\1>.+?)", re.escape(_norm(description))))


def scene_text(scene: SceneGraph) -> str:
    """The scene description a language model plans from: every object with its colour and
    where it is (table frame, metres; the robot stands at -x), then the relations."""
    lines = []
    for n in scene.nodes:
        if n.name == "gripper":
            continue
        c = n.centroid
        lines.append(f"- {n.name}" + (f" ({n.color})" if n.color else "") + f" at x={c[0]:+.2f} y={c[1]:+.2f} z={c[2]:.2f}")
    rels = [f"- {e.src} {e.relation.value.replace('_', ' ')} {e.dst}" for e in scene.edges]
    return "Objects:\n" + "\n".join(lines) + ("\nRelations:\n" + "\n".join(rels) if rels else "")


class RuleBasedDecomposer:
    name = "rule"

    def __init__(self, bin_name: str = "bin") -> None:
        self.bin = bin_name

    def decompose(self, instruction: str, scene: SceneGraph | list[str] | None = None, image=None) -> Plan:
        """``scene``: a graph of the whole scene, or just the names of its objects (rules read no image)."""
        if not isinstance(instruction, str) or not instruction.strip():
            raise DecompositionError("the instruction is empty")
        text = _norm(instruction)
        if isinstance(scene, list):
            objs, edges, scene = [str(n).lower() for n in scene if n != "gripper"], set(), None
        else:
            objs = [n.name.lower() for n in scene.nodes if n.name != "gripper"] if scene else []
            edges = {(e.src.lower(), e.relation.value, e.dst.lower()) for e in scene.edges} if scene else set()
            if scene is not None:  # rules look nodes up by lower-case name
                scene = SceneGraph([Node(n.name.lower(), n.role, n.points, n.mask_area, n.color) for n in scene.nodes])
        for rule in (self._atomic, self._cube_out_in, self._sort, self._stacking, self._obstacles, self._tools):
            goals = rule(text, objs, edges, scene)
            if goals:
                return Plan(instruction=instruction, sub_goals=goals, decomposer=self.name)
        raise DecompositionError(
            f"cannot parse instruction {instruction!r}: it matches none of the rule-based patterns "
            "(cube into the bin, sort by colour, stacking game, tool use, obstacle avoidance); "
            "configure an LLM decomposer for free-form instructions")

    # 0. one atomic skill, in its own words: "place the apple onto the red ellipse" -> that skill alone
    def _atomic(self, text, objs, edges, scene):
        for name, skill in SKILLS.items():
            m = _template(skill.description).fullmatch(text)
            if not m:
                continue
            names = m.groupdict()
            if objs and not all(v in objs for v in names.values()):
                continue   # a slot that names no object of the scene: a longer instruction that starts alike
            if not objs and any(len(v.split()) > 3 for v in names.values()):
                continue
            if skill.family == "sort_by_color" and name != f"place_{_kind(names['obj'])}_on_ellipse":
                continue   # the three sorting skills share one text: the object's kind picks the skill
            return [make_sub_goal(name, **names)]
        return []

    # 1. "put the blue cube into the bin so that only the blue cube remains inside"
    def _cube_out_in(self, text, objs, edges, scene):
        m = re.search(r"put the (\w+ cube) (?:into|in) the (\w+)(?: so that only the (\w+ cube) remains inside)?", text)
        if not m:
            return None
        obj, container = m.group(1), m.group(2)
        goals = []
        if m.group(3):
            inside = sorted(a for a, r, b in edges if r == "inside" and b == container and a != obj)
            if not edges:  # no scene knowledge: the benchmark's evaluation scene
                inside = [c for c in (objs or ["red cube"]) if c.endswith("cube") and c != obj]
            goals += [make_sub_goal("take_out_of_bin", obj=o, bin=container) for o in inside]
        goals.append(make_sub_goal("put_into_bin", obj=obj, bin=container))
        return goals

    # 2. "put the three objects onto the ellipses of same color"
    def _sort(self, text, objs, edges, scene):
        if not re.search(r"onto the (?:\w+ )?ellipses? of (?:the )?same colou?r", text):
            return None
        if not objs:
            objs = ["red apple", "yellow banana", "green cube", "red ellipse", "yellow ellipse", "green ellipse"]

        def colour(o):  # a colour word in the name, else the colour the scene saw it in
            return _color_of(o) or (scene.node(o).color if scene is not None and o in scene.names else None)

        ellipses = {colour(o): o for o in objs if "ellipse" in o and colour(o)}
        movable = [o for o in objs if "ellipse" not in o and _kind(o)]
        goals = []
        # in the order of the skills (apple, banana, cube), as the benchmark scene counts them
        for o in sorted(movable, key=lambda o: (SORT_KINDS.index(_kind(o)), o)):
            target = ellipses.get(colour(o))
            if target is None:
                if scene is None:
                    raise DecompositionError(f"no ellipse of the colour of {o!r} among {sorted(objs)}")
                continue  # an object of no listed ellipse's colour is not one of those to sort
            goals.append(make_sub_goal(f"place_{_kind(o)}_on_ellipse", obj=o, target=target))
        if not goals:
            raise DecompositionError("no objects with an ellipse of their colour in the scene")
        return goals

    # 3. "move the red cube to the center while avoiding the green cube, and then stack the
    #     purple cube on top of the red cube if there is no other cube on it"
    def _stacking(self, text, objs, edges, scene):
        m = re.search(r"move the (\w+ cube) to the cent(?:er|re)(?: while avoiding the (\w+ cube))?", text)
        if not m:
            return None
        obj, avoid = m.group(1), m.group(2) or "green cube"
        on_top = sorted(a for a, r, b in edges if r == "on" and b == obj)
        if on_top:
            goals = [make_sub_goal("push_stack_to_center", obj=obj, top=on_top[0])]
        else:
            goals = [make_sub_goal("lift_cube_to_center", obj=obj, obstacle=avoid)]
        s = re.search(r"stack the (\w+ cube) on (?:top of )?the (\w+ cube)( if there is no other cube on it)?", text)
        # pushing the stack keeps the other cube on the base: "if there is no other cube on it" cannot hold
        if s and not (on_top and s.group(3) and s.group(2) == obj):
            top, base = s.group(1), s.group(2)
            pre = None
            if s.group(3):
                others = [o for o in (objs or ["green cube", "purple cube", "red cube"])
                          if o.endswith("cube") and o not in (top, base)]
                pre = AllOf(of=[rel(o, "on", base, negate=True) for o in others])
            goals.append(make_sub_goal("stack_cube", precondition=pre, obj=top, target=base))
        return goals

    _TOOL = (r"(pull|push) (?:back |away )?(?:the )?(\w+ cube|one cube|another cube|the other cube)(?: back| away)? "
             r"with (?:the )?(\w+ (?:tool|stick))")

    def _tool_clauses(self, text):
        return re.findall(self._TOOL, text)

    def _bind_cubes(self, clauses, objs, scene=None):
        """Named cubes as named; "one cube" / "another cube": with a scene, the pull takes the
        free cube farthest from the robot and the push the nearest (a pull needs room in front of
        the robot, a push room beyond); without one, the free cubes in the order of ``objs``."""
        cubes = [o for o in objs if o.endswith("cube")]
        named = {c for _, c, _ in clauses if c not in ("one cube", "another cube", "the other cube")}
        free = [c for c in cubes if c not in named]
        out = []
        for verb, cube, tool in clauses:
            if cube in ("one cube", "another cube", "the other cube"):
                if not free:
                    raise DecompositionError(f"the instruction says {cube!r}: pass the scene's objects to bind it")
                if scene is not None:
                    free.sort(key=lambda c: -scene.node(c).centroid[0] if verb == "pull" else scene.node(c).centroid[0])
                cube = free.pop(0)
            out.append((verb, cube, tool))
        return out

    # 4. "pull back the blue cube with red tool and push away the green cube with yellow tool"
    def _tools(self, text, objs, edges, scene):
        clauses = self._tool_clauses(text)
        if not clauses:
            return None
        skill = {"pull": "pull_cube_with_tool", "push": "push_cube_with_stick"}
        return [make_sub_goal(skill[v], obj=c, tool=t) for v, c, t in self._bind_cubes(clauses, objs, scene)]

    # 5. "... while avoiding the obstacles"
    def _obstacles(self, text, objs, edges, scene):
        if "avoiding the obstacle" not in text:
            return None
        clauses = self._tool_clauses(text)
        if not clauses:
            return None
        obstacles = [o for o in objs if "obstacle" in o or "brick" in o] or ["obstacle"]
        goals, used = [], set()
        for verb, cube, tool in self._bind_cubes(clauses, objs, scene):
            blocking = sorted(a for a, r, b in edges if r == "blocking" and b == cube)
            obst = blocking[0] if blocking else self._obstacle_on_path(scene, cube, verb, obstacles, used)
            used.add(obst)
            if verb == "push":
                goals.append(make_sub_goal("push_past_obstacle", obj=cube, tool=tool, obstacle=obst))
            else:
                side = self._pull_side(scene, cube, obst)
                goals.append(make_sub_goal(f"pull_around_obstacle_{side}", obj=cube, tool=tool, obstacle=obst))
        return goals

    @staticmethod
    def _obstacle_on_path(g: SceneGraph | None, cube: str, verb: str, obstacles: list[str], used: set[str]) -> str:
        """The obstacle on the stroke's side of the cube (towards the robot for a pull, beyond it for
        a push) nearest to the cube's line; another stroke's obstacle only when no other is left."""
        free = [o for o in obstacles if o not in used] or obstacles
        if g is None or cube not in g.names or not all(o in g.names for o in free):
            return free[0]
        c = g.node(cube).centroid
        sign = -1.0 if verb == "pull" else 1.0

        def cost(o):
            d = g.node(o).centroid - c
            ahead = sign * d[0]
            return abs(d[1]) + 0.2 * abs(d[0]) + (0.0 if ahead > 0 else 10.0)

        return min(free, key=cost)

    @staticmethod
    def _pull_side(g: SceneGraph | None, cube: str, obstacle: str) -> str:
        """Pass the obstacle on the side away from it: left (+y) when it lies right of the cube's
        line (by more than ``PULL_SIDE_OFFSET``), else right; right without a scene."""
        if g is None or cube not in g.names or obstacle not in g.names:
            return "right"
        return "left" if g.node(obstacle).centroid[1] < g.node(cube).centroid[1] - PULL_SIDE_OFFSET else "right"
