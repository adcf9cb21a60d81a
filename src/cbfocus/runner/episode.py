"""The composition loop of the paper, as a library object: plan an episode from the scene, then
for every observation focus on the current sub-goal, check its precondition and completion,
advance through the plan, and predict an action chunk.

:class:`EpisodeRunner` is stateless between calls: everything an episode needs lives in its
:class:`EpisodeState` (plain data, msgpack-able), so a service can keep it in Redis and any
replica can take the next request. The stages behind it (:mod:`cbfocus.runner.stages`) run in
this process or over HTTP.
"""

from __future__ import annotations

import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cbfocus.config import RetryConfig, ReturnToStartConfig
from cbfocus.graph.builder import GRIPPER, FocusError, FocusLost, FocusObject, NodeMemory, SegmentationError
from cbfocus.graph.scene_graph import FrameMeta, SceneGraph
from cbfocus.planner.completion import CompletionContext
from cbfocus.planner.decompose import Decomposer
from cbfocus.planner.plan import Plan, SubGoal
from cbfocus.runner.stages import Observation, PolicyInfo, PredictOptions, Stages


class RunnerError(ValueError):
    """A request the runner refuses; ``field`` names the offending input."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class StepOrderError(RunnerError):
    """A step before the episode's last one."""


class SubGoalResult(BaseModel):
    model_config = ConfigDict(extra="forbid")
    index: int
    text: str
    skill: str = ""
    success: bool
    reason: str
    start_step: int
    end_step: int
    attempt: int = 0                       # 0: the plan's turn; 1, 2, ...: the retries (RetryConfig)


class EpisodeState(BaseModel):
    """One episode: its plan and where it stands. The history holds ``{"step", "feature",
    "state"}`` of the current sub-goal's frames; ``memory`` is the :class:`NodeMemory` of the
    objects seen so far (points of objects the camera loses, e.g. under the hand)."""

    model_config = ConfigDict(arbitrary_types_allowed=True)
    episode_id: str
    instruction: str
    plan: Plan
    # the plan's sub-goals in the order they get their turns (empty: the plan's order); a retry
    # (RetryConfig) appends the failed ones once the plan's last has had its turn
    agenda: list[int] = Field(default_factory=list)
    index: int = 0                               # into the agenda
    start_step: int | None = None
    start_graph: dict[str, Any] | None = None    # SceneGraph.to_dict() at the sub-goal's start
    history: list[dict[str, Any]] = Field(default_factory=list)
    memory: dict[str, Any] | None = None
    last_step: int = -1
    done: bool = False
    results: list[SubGoalResult] = Field(default_factory=list)
    version: int = 0
    # returning to the start pose between sub-goals (ReturnToStartConfig): the robot state of the
    # episode's first observation; the last chunk's gripper targets and the step it was asked at
    # (the target held is the last one executed); since which step the arm is returning, holding which
    return_to_start: bool | None = None          # None: the runner's ReturnToStartConfig.enabled
    start_state: list[float] | None = None
    gripper_targets: list[float] | None = None
    chunk_step: int | None = None
    returning_since: int | None = None
    gripper_target: float | None = None

    def model_post_init(self, __context: Any) -> None:
        if not self.agenda:
            self.agenda = list(range(len(self.plan.sub_goals)))

    @property
    def sub_goal_index(self) -> int:
        """The plan's index of the current sub-goal (the plan's length once done)."""
        return self.agenda[self.index] if self.index < len(self.agenda) else len(self.plan.sub_goals)

    @property
    def sub_goal(self) -> SubGoal | None:
        return None if self.done else self.plan.sub_goals[self.sub_goal_index]

    def latest(self) -> dict[int, SubGoalResult]:
        """Each sub-goal's last attempt so far, by its index in the plan."""
        return {r.index: r for r in self.results}

    @property
    def score(self) -> float:
        """The fraction of the plan's sub-goals whose last attempt held (without retries, the
        only one)."""
        return sum(r.success for r in self.latest().values()) / len(self.plan.sub_goals)


@dataclass
class ActOutcome:
    actions: np.ndarray                   # (n_action_steps, action_dim); (0, action_dim) once done
    sub_goal_index: int
    sub_goal: str | None
    sub_goal_done: bool                   # a sub-goal ended at this step
    episode_done: bool
    completion: str | None = None         # why the last sub-goal that ended did
    graph: SceneGraph | None = None       # the focused graph the chunk was predicted from
    graph_key: str | None = None
    history_steps: list[int] = field(default_factory=list)   # the steps of the frames the policy saw
    feature_cached: bool | None = None    # the graph's feature came from a cache (the same graph seen before)
    timings_ms: dict[str, float] = field(default_factory=dict)
    policy_text: str | None = None        # the text the policy was conditioned on (the skill's, see PolicyInfo)


class EpisodeRunner:
    """Runs composed episodes over a set of :class:`~cbfocus.runner.stages.Stages`."""

    def __init__(self, stages: Stages, decomposer: Decomposer, return_to_start: ReturnToStartConfig | None = None,
                 retry: RetryConfig | None = None) -> None:
        self.stages, self.decomposer = stages, decomposer
        self.return_to_start = return_to_start or ReturnToStartConfig()
        self.retry = retry or RetryConfig()

    @contextmanager
    def _timed(self, stage: str, timings: dict[str, float]):
        t = time.perf_counter()
        try:
            yield
        finally:  # a stage may run more than once per step (sub-goal changes)
            timings[stage] = round(timings.get(stage, 0.0) + (time.perf_counter() - t) * 1e3, 3)

    # ---- planning --------------------------------------------------------------------------
    def describe(self, obs: Observation, timings: dict[str, float] | None = None) -> SceneGraph:
        """The unfocused scene graph of a whole observation that plans are made from."""
        timings = {} if timings is None else timings
        with self._timed("perception", timings):
            nodes = self.stages.perceive(obs, None)
        with self._timed("relations", timings):
            edges = self.stages.relate(nodes, obs)
        return SceneGraph(nodes, edges, robot_state=obs.robot_state)

    def plan(self, instruction: str, observation: Observation | None = None,
             scene_objects: list[str] | None = None) -> tuple[Plan, SceneGraph | None]:
        """The plan, made from the scene of ``observation`` when given (every object, its
        colour and the geometric relations: :meth:`describe`), else from the object names only;
        and the scene graph it was made from."""
        scene = self.describe(observation) if observation is not None else None
        image = observation.rgb if observation is not None else None
        return self.decomposer.decompose(instruction, scene if scene is not None else scene_objects, image=image), scene

    def start(self, instruction: str, observation: Observation | None = None, scene_objects: list[str] | None = None,
              episode_id: str | None = None, return_to_start: bool | None = None) -> EpisodeState:
        """A new episode, planned by :meth:`plan`."""
        plan, scene = self.plan(instruction, observation, scene_objects)
        return new_episode(instruction, plan, episode_id, scene, observation.tcp_pose if observation else None,
                           return_to_start, observation.robot_state if observation else None)

    # ---- one step ----------------------------------------------------------------------------
    def observe(self, st: EpisodeState, step: int, obs: Observation, objects: list[FocusObject],
                memory: NodeMemory, timings: dict[str, float]) -> SceneGraph:
        """The focused graph of ``objects``; hidden objects carried by the episode's memory."""
        with self._timed("perception", timings):
            nodes = memory.fill(self.stages.perceive(obs, objects, plan_objects(st.plan)), obs.tcp_pose)
        with self._timed("relations", timings):
            edges = self.stages.relate(nodes, obs)
        sg = st.sub_goal
        graph = SceneGraph(nodes, edges, FrameMeta(st.episode_id, step, sg.text if sg else ""), obs.robot_state)
        memory.remember(graph, obs.tcp_pose)
        return graph

    def _precondition_holds(self, st, step, obs, graph, memory, timings) -> bool:
        """Preconditions may name objects outside the focus ("no other cube on it"): look at
        them too; one the segmenter does not know or no camera sees is not in the scene, so it
        cannot be on top."""
        pre = st.sub_goal.precondition
        extra = sorted(pre.nodes() - set(graph.names))
        if extra:
            objects = [FocusObject(o.name, o.role) for o in st.sub_goal.objects]
            try:
                graph = self.observe(st, step, obs, objects + [FocusObject(n, "obstacle") for n in extra], memory, timings)
            except (FocusError, SegmentationError):
                pass
        return pre.holds(graph, None)

    def act(self, st: EpisodeState, step: int, obs: Observation, options: PredictOptions | None = None) -> ActOutcome:
        """One observation at control step ``step``: advances ``st`` in place and returns the
        action chunk of the current sub-goal (none once the plan is done)."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        info = self.stages.info()
        state = np.asarray(obs.robot_state, np.float32).reshape(-1)
        if state.shape != (info.state_dim,) or not np.isfinite(state).all():
            raise RunnerError(f"robot_state must be {info.state_dim} finite numbers, got shape {state.shape}",
                              "observation.robot_state")
        obs.robot_state = state
        if step < st.last_step:
            raise StepOrderError(f"step {step} is before the last step {st.last_step}", "step")
        if st.start_state is None or len(st.start_state) != len(state) or not np.isfinite(st.start_state).all():
            st.start_state = [float(x) for x in state]   # none from the episode's creation that fits: this one
        memory = NodeMemory.from_dict(st.memory)
        sub_goal_done, completion, graph = False, None, None
        if st.returning_since is not None:
            back = self._return_chunk(st, step, state, info)
            if back is not None:
                return self._returning(st, step, back, memory, t0, timings)
        while not st.done:
            sg = st.sub_goal
            try:
                graph = self.observe(st, step, obs, [FocusObject(o.name, o.role) for o in sg.objects], memory, timings)
            except FocusLost as exc:   # the sub-goal fails as on a spent budget; the next one gets its turn
                started = st.start_graph is not None
                completion = self._finish(st, step, False, f"focus lost: {exc}")
                sub_goal_done = True
                back = self._go_back(st, step, state, info) if started else None
                if back is not None:
                    return self._returning(st, step, back, memory, t0, timings, completion)
                continue
            if st.start_graph is None:
                st.start_graph, st.start_step, st.history = graph.to_dict(), step, []
                if sg.precondition is not None and not self._precondition_holds(st, step, obs, graph, memory, timings):
                    completion = self._finish(st, step, False, "skipped: precondition does not hold")
                    sub_goal_done = True
                    continue
            with self._timed("completion", timings):
                ctx = CompletionContext(sg, graph, SceneGraph.from_dict(st.start_graph), step - st.start_step,
                                        rgb=obs.rgb, gripper=obs.gripper)
                verdict = self.stages.complete(ctx)
            if verdict.done:
                completion = self._finish(st, step, verdict.success, f"{verdict.detector}: {verdict.reason}")
                sub_goal_done = True
                back = self._go_back(st, step, state, info)
                if back is not None:
                    return self._returning(st, step, back, memory, t0, timings, completion)
                continue
            break
        st.memory = memory.to_dict()
        st.last_step = step
        if st.done:
            timings["total"] = round((time.perf_counter() - t0) * 1e3, 3)
            return ActOutcome(np.zeros((0, info.action_dim), np.float32), st.sub_goal_index, None, sub_goal_done, True,
                              completion, timings_ms=timings)
        served = self.policy_input(obs, graph, info, timings)
        with self._timed("graph", timings):
            enc = self.stages.encode(served)
        st.history.append({"step": step, "feature": np.asarray(enc.feature, np.float32), "state": state})
        window = history_window(st.history, step, info)
        text = info.conditioning_text(sg)
        with self._timed("policy", timings):
            actions = self.stages.predict(np.stack([h["feature"] for h in window]),
                                          np.stack([h["state"] for h in window]), text, options or PredictOptions())
        st.gripper_targets, st.chunk_step = [float(a) for a in np.asarray(actions, np.float32)[:, -1]], step
        oldest = step + min(info.history_offsets())
        keep = [h for h in st.history if h["step"] >= oldest]
        older = [h for h in st.history if h["step"] < oldest]
        st.history = older[-1:] + keep   # the frame at the window's edge may still be needed next time
        timings["total"] = round((time.perf_counter() - t0) * 1e3, 3)
        return ActOutcome(np.asarray(actions, np.float32), st.sub_goal_index, sg.text, sub_goal_done, False, completion,
                          graph, enc.key, [int(h["step"]) for h in window], enc.cached, timings, text)

    def policy_input(self, obs: Observation, graph: SceneGraph, info: PolicyInfo,
                     timings: dict[str, float]) -> SceneGraph:
        """What the policy is given for this step (its type's ``observation``): the focused graph,
        or for a ``points`` type (DP3) the whole scene's points as one node, with no segmentation.
        The focused graph still decides when the sub-goal is done, for every type."""
        if info.observation == "graph":
            return graph
        if info.observation == "points":
            with self._timed("perception", timings):
                node = self.stages.scene_points(obs)
            return SceneGraph([node], [], graph.meta, obs.robot_state)
        raise RunnerError(f"the {info.type!r} policy is served {info.observation!r} observations, which this stack "
                          "does not build yet (graph and points only)", "policy")

    def _go_back(self, st: EpisodeState, step: int, state: np.ndarray, info: PolicyInfo) -> np.ndarray | None:
        """After a sub-goal ended at ``step``: the first chunk back to the start pose when the episode
        returns between sub-goals and one is left (None: the next sub-goal starts here)."""
        returns = self.return_to_start.enabled if st.return_to_start is None else st.return_to_start
        if st.done or not returns:
            return None
        st.returning_since, st.gripper_target = step, None
        if st.gripper_targets:   # the last target the robot was given: step - chunk_step actions ran
            k = min(max(step - st.chunk_step, 1), len(st.gripper_targets)) - 1
            st.gripper_target = st.gripper_targets[k]
            if self.return_to_start.release_after_failure and st.results and not st.results[-1].success:
                st.gripper_target = self.return_to_start.open_gripper
        return self._return_chunk(st, step, state, info)

    @staticmethod
    def _returning(st: EpisodeState, step: int, chunk: np.ndarray, memory: NodeMemory, t0: float,
                   timings: dict[str, float], completion: str | None = None) -> ActOutcome:
        """This call's answer while the arm returns: a chunk of the way back, for the next sub-goal
        (``completion``: the reason the one before it just ended, when it ended at this call)."""
        st.memory, st.last_step = memory.to_dict(), step
        timings["total"] = round((time.perf_counter() - t0) * 1e3, 3)
        return ActOutcome(chunk, st.sub_goal_index, st.sub_goal.text, completion is not None, False, completion,
                          timings_ms=timings)

    def _return_chunk(self, st: EpisodeState, step: int, state: np.ndarray, info: PolicyInfo) -> np.ndarray | None:
        """The next chunk back to the episode's start pose, or None once the arm is there (or
        has tried for ``max_steps``): the next sub-goal then starts. The joints are the first
        ``action_dim - 1`` entries of the robot state and of an action (joint position targets);
        the action's last entry is the gripper's, held at its last target."""
        cfg, J = self.return_to_start, info.action_dim - 1
        q, home = state[:J].astype(np.float64), np.asarray(st.start_state[:J], np.float64)
        if J < 1 or st.gripper_target is None or np.abs(home - q).max() <= cfg.tolerance \
                or step - st.returning_since >= cfg.max_steps:
            st.returning_since = None
            return None
        delta = home - q
        steps = max(1, int(np.ceil(np.abs(delta).max() / cfg.max_joint_step)))
        frac = np.minimum(1.0, np.arange(1, info.n_action_steps + 1) / steps)[:, None]
        chunk = np.empty((info.n_action_steps, info.action_dim), np.float32)
        chunk[:, :J] = q + frac * delta
        chunk[:, J] = st.gripper_target
        return chunk

    def _finish(self, st: EpisodeState, step: int, success: bool, reason: str) -> str:
        i = st.sub_goal_index
        sg = st.plan.sub_goals[i]
        attempt = sum(1 for r in st.results if r.index == i)
        st.results.append(SubGoalResult(index=i, text=sg.text, skill=sg.skill, success=success, reason=reason,
                                        start_step=st.start_step if st.start_step is not None else step, end_step=step,
                                        attempt=attempt))
        st.index += 1
        st.start_graph, st.start_step, st.history = None, None, []
        if st.index >= len(st.agenda) and self.retry.enabled:   # every turn taken: the failed ones again
            st.agenda += [j for j, r in sorted(st.latest().items()) if not r.success and r.attempt < self.retry.attempts]
        st.done = st.index >= len(st.agenda)
        return reason


def new_episode(instruction: str, plan: Plan, episode_id: str | None = None, scene: SceneGraph | None = None,
                tcp_pose: np.ndarray | None = None, return_to_start: bool | None = None,
                robot_state: np.ndarray | None = None) -> EpisodeState:
    """A new episode's state; the node memory starts from the ``scene`` the plan was made from, so
    an object the camera has lost by the time its sub-goal starts (behind the arm) keeps the
    points it was first seen with. ``return_to_start``: this episode's choice (None: the runner's); ``robot_state``: the
    first observation's, where the arm returns between sub-goals (else the first ``act``'s)."""
    memory = None
    if scene is not None:
        m = NodeMemory()
        m.remember(scene, tcp_pose)
        memory = m.to_dict()
    start = None if robot_state is None else [float(x) for x in np.asarray(robot_state, np.float32).reshape(-1)]
    return EpisodeState(episode_id=episode_id or uuid.uuid4().hex[:12], instruction=instruction, plan=plan, memory=memory,
                        return_to_start=return_to_start, start_state=start)


def plan_objects(plan: Plan) -> list[str]:
    """Every object the plan's sub-goals focus on or check, in order: the scene a prompted
    segmenter is told of (the other objects that may compete with the focused ones)."""
    names: list[str] = []
    for sg in plan.sub_goals:
        names += [o.name for o in sg.objects]
        for pred in (sg.predicate, sg.precondition):
            if pred is not None:
                names += sorted(pred.nodes())
    return [n for n in dict.fromkeys(names) if n != GRIPPER]


def history_window(history: list[dict[str, Any]], step: int, info: PolicyInfo) -> list[dict[str, Any]]:
    """The frames the policy sees at ``step``: for each history offset the latest frame at or
    before ``step + offset``, the sub-goal's first frame when there is none (the training
    sampler pads at an episode's start the same way)."""
    out = []
    for off in info.history_offsets():
        before = [h for h in history if h["step"] <= step + off]
        out.append(before[-1] if before else history[0])
    return out
