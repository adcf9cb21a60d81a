"""Completion detection: is the current sub-goal achieved?

:class:`GeometricCompletion` evaluates the sub-goal's predicate on the current scene graph
(and the graph at the sub-goal's start, for displacement). :class:`StepBudget` ends a
sub-goal that ran out of steps. :class:`CompletionChain` asks detectors in order. An
LLM/VLM detector (services) implements the same :class:`CompletionDetector` interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from cbfocus.graph.scene_graph import SceneGraph
from cbfocus.planner.plan import SubGoal
from cbfocus.relations.base import GripperState


@dataclass
class CompletionContext:
    sub_goal: SubGoal
    graph: SceneGraph                 # the current frame (the whole scene or the focused graph)
    start_graph: SceneGraph | None    # the frame at which the sub-goal started
    steps: int                        # env steps spent on the sub-goal so far
    rgb: object | None = None         # optional image for VLM detectors
    gripper: GripperState | None = None   # the hand's own state (opening, closing), for release checks


@dataclass
class CompletionResult:
    done: bool
    success: bool                     # done because achieved (False: budget ran out)
    reason: str
    detector: str


@runtime_checkable
class CompletionDetector(Protocol):
    name: str

    def check(self, ctx: CompletionContext) -> CompletionResult | None:
        """A verdict, or None to defer to the next detector."""


class GeometricCompletion:
    name = "geometric"

    def check(self, ctx: CompletionContext) -> CompletionResult | None:
        missing = ctx.sub_goal.predicate.nodes() - set(ctx.graph.names) - {"gripper"}
        if missing:
            return CompletionResult(False, False, f"nodes {sorted(missing)} not in the graph", self.name)
        try:
            ok = ctx.sub_goal.predicate.holds(ctx.graph, ctx.start_graph, ctx.gripper)
        except KeyError as exc:
            return CompletionResult(False, False, str(exc), self.name)
        return CompletionResult(True, True, "predicate holds", self.name) if ok else None


class StepBudget:
    name = "step_budget"

    def __init__(self, default_budget: int | None = None) -> None:
        self.default_budget = default_budget

    def check(self, ctx: CompletionContext) -> CompletionResult | None:
        budget = ctx.sub_goal.step_budget or self.default_budget
        if budget is not None and ctx.steps >= budget:
            return CompletionResult(True, False, f"step budget of {budget} exhausted", self.name)
        return None


class CompletionChain:
    name = "chain"

    def __init__(self, detectors: list[CompletionDetector]) -> None:
        self.detectors = detectors

    def check(self, ctx: CompletionContext) -> CompletionResult:
        for d in self.detectors:
            r = d.check(ctx)
            if r is not None and r.done:
                return r
        return CompletionResult(False, False, "not yet", self.name)


def default_detector() -> CompletionChain:
    return CompletionChain([GeometricCompletion(), StepBudget()])
