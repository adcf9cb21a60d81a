"""Sub-goals and plans."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from cbfocus.graph.scene_graph import Role
from cbfocus.planner.predicates import Predicate


class FocusObjectSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    role: Role


class SubGoal(BaseModel):
    model_config = ConfigDict(extra="forbid")
    text: str                              # what the policy is conditioned on
    skill: str                             # atomic-skill name (cbfocus.planner.skills.SKILLS)
    objects: list[FocusObjectSpec]         # the focused objects (gripper implied)
    predicate: Predicate                   # completion predicate
    precondition: Predicate | None = None  # when false as the sub-goal starts, it is skipped
    step_budget: int = 200


class Plan(BaseModel):
    model_config = ConfigDict(extra="forbid")
    instruction: str
    sub_goals: list[SubGoal] = Field(min_length=1)
    decomposer: str = "rule"
