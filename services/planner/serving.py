"""Serving logic of the planner: plans, and ``/act``, which runs one observation through
perception -> relations -> graph (store + GAT feature) -> completion -> policy."""

from __future__ import annotations

import asyncio
import time
import uuid

import numpy as np

from cbfocus.graph.scene_graph import Edge, FrameMeta, Node, SceneGraph
from cbfocus.planner.completion import CompletionChain, CompletionContext, StepBudget, default_detector
from cbfocus.planner.decompose import DecompositionError, RuleBasedDecomposer
from services.common.app import Metrics
from services.common.protocol import ServiceError, check_array
from services.common.settings import StackSettings
from services.common.store import RedisStore
from services.planner.downstream import Downstream
from services.planner.protocol import (
    ActRequest, ActResponse, EpisodeRequest, EpisodeResponse, EpisodeStatus, SubGoalResult,
)
from services.planner.state import EpisodeState, EpisodeStore


def make_backends(s: StackSettings):
    """(decomposer, completion detector) from the settings."""
    decomposer, detector = RuleBasedDecomposer(), default_detector()
    if "llm" in (s.decomposer, s.completion):
        from services.common.openai_compat import ChatJSON
        from services.planner.llm import LLMCompletion, LLMDecomposer

        chat = ChatJSON(s.llm_base_url or "", s.llm_model or "", s.llm_api_key, s.llm_timeout_s)
        if s.decomposer == "llm":
            decomposer = LLMDecomposer(chat)
        if s.completion == "llm":
            detector = CompletionChain([LLMCompletion(chat), StepBudget()])
    return decomposer, detector


class PlannerServing:
    def __init__(self, settings: StackSettings, metrics: Metrics) -> None:
        self.settings, self.metrics = settings, metrics
        self.redis = RedisStore(settings.redis())
        self.episodes = EpisodeStore(self.redis, settings.episode_ttl_s)
        if settings.planner_mode == "embedded":
            from services.planner.embedded import EmbeddedDownstream
            self.down = EmbeddedDownstream(settings, metrics)
        else:
            self.down = Downstream(settings)
        self.decomposer, self.detector = make_backends(settings)
        self.meta: dict | None = None

    async def policy_meta(self, rid: str | None = None) -> dict:
        if self.meta is None:
            self.meta = await self.down.call("policy", "GET", "/metadata", request_id=rid)
        return self.meta

    # ---- episodes -----------------------------------------------------------------------
    async def create_episode(self, req: EpisodeRequest) -> EpisodeResponse:
        try:
            plan = await asyncio.to_thread(self.decomposer.decompose, req.instruction, req.scene_objects)
        except DecompositionError as exc:
            raise ServiceError(422, str(exc), "instruction") from None
        eid = req.episode_id or uuid.uuid4().hex[:12]
        if await self.episodes.get(eid) is not None:
            raise ServiceError(409, f"episode {eid!r} exists", "episode_id")
        await self.episodes.put(EpisodeState(episode_id=eid, instruction=req.instruction, plan=plan))
        return EpisodeResponse(episode_id=eid, plan=plan)

    async def _state(self, eid: str) -> EpisodeState:
        st = await self.episodes.get(eid)
        if st is None:
            raise ServiceError(404, f"unknown episode {eid!r}", "episode_id")
        return st

    async def status(self, eid: str) -> EpisodeStatus:
        st = await self._state(eid)
        n = len(st.plan.sub_goals)
        return EpisodeStatus(episode_id=eid, instruction=st.instruction, plan=st.plan, sub_goal_index=st.index,
                             episode_done=st.done, last_step=st.last_step, results=st.results,
                             score=sum(r.success for r in st.results) / n,
                             state_backend="memory" if self.redis.degraded else "redis")

    # ---- act ----------------------------------------------------------------------------
    async def _observe(self, st: EpisodeState, req: ActRequest, rid: str, timings: dict,
                       extra: list[str] = ()) -> SceneGraph:
        """The graph of the sub-goal's objects (plus ``extra`` objects, as obstacles)."""
        sg = st.plan.sub_goals[st.index]
        obs = req.observation
        frames = [f.model_dump(exclude_none=True) for f in obs.frames]
        objects = [o.model_dump(mode="json") for o in sg.objects] + [{"name": n, "role": "obstacle"} for n in extra]
        with self.metrics.time_stage("perception", timings):
            seg = await self.down.call("perception", "POST", "/segment", {
                "frames": frames, "objects": objects, "gripper": obs.gripper.model_dump(exclude_none=True)}, rid)
        pose = obs.gripper.tcp_pose
        pos = obs.gripper.position or (np.asarray(pose)[:3, 3].tolist() if pose is not None else None)
        objects = [{"name": n["name"], "points": n["points"]} for n in seg["nodes"] if n["role"] != "gripper"]
        with self.metrics.time_stage("relations", timings):
            rel = await self.down.call("relations", "POST", "/relations", {
                "objects": objects, "goals": obs.goals,
                "gripper": None if pos is None else {"position": list(pos), "width": obs.gripper.width,
                                                     "closing": obs.gripper.closing}}, rid)
        nodes = [Node(n["name"], n["role"], n["points"], n["mask_area"]) for n in seg["nodes"]]
        edges = [Edge(e["src"], e["dst"], e["relation"]) for e in rel["edges"]]
        return SceneGraph(nodes, edges, FrameMeta(st.episode_id, req.step, sg.text), obs.robot_state)

    async def _precondition_holds(self, st: EpisodeState, req: ActRequest, rid: str, timings: dict,
                                  graph: SceneGraph) -> bool:
        """Preconditions may name objects outside the focus ("no other cube on it"): look at them too."""
        pre = st.plan.sub_goals[st.index].precondition
        extra = sorted(pre.nodes() - set(graph.names))
        if extra:
            try:
                graph = await self._observe(st, req, rid, timings, extra)
            except ServiceError as exc:
                if exc.status != 422:  # an object of the precondition is not in the scene: it cannot be on top
                    raise
        return pre.holds(graph, None)

    async def act(self, req: ActRequest, rid: str) -> ActResponse:
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        meta = await self.policy_meta(rid)
        st = await self._state(req.episode_id)
        state = check_array(req.observation.robot_state, "observation.robot_state", dtypes=("float",),
                            shape=(meta["state_dim"],), finite=True).astype(np.float32)
        req.observation.robot_state = state
        if req.step < st.last_step:
            raise ServiceError(409, f"step {req.step} is before the last step {st.last_step}", "step")
        A = meta["action_dim"]
        sub_goal_done, completion = False, None
        while not st.done:
            sg = st.plan.sub_goals[st.index]
            graph = await self._observe(st, req, rid, timings)
            if st.start_graph is None:
                st.start_graph, st.start_step, st.history = graph.to_dict(), req.step, []
                if sg.precondition is not None and not await self._precondition_holds(st, req, rid, timings, graph):
                    self._finish(st, req.step, False, "skipped: precondition does not hold")
                    sub_goal_done, completion = True, st.results[-1].reason
                    continue
            start = SceneGraph.from_dict(st.start_graph)
            with self.metrics.time_stage("completion", timings):
                ctx = CompletionContext(sg, graph, start, req.step - (st.start_step or 0), rgb=req.observation.frames[0].rgb)
                verdict = await asyncio.to_thread(self.detector.check, ctx)
            if verdict.done:
                self._finish(st, req.step, verdict.success, f"{verdict.detector}: {verdict.reason}")
                sub_goal_done, completion = True, st.results[-1].reason
                continue
            break
        if st.done:
            st.last_step = req.step
            await self.episodes.put(st)
            timings["total"] = round((time.perf_counter() - t0) * 1e3, 3)
            return ActResponse(episode_id=st.episode_id, step=req.step, actions=np.zeros((0, A), np.float32),
                               sub_goal_index=st.index, sub_goal=None, sub_goal_done=sub_goal_done, episode_done=True,
                               completion=completion, timing_ms=timings)
        with self.metrics.time_stage("graph", timings):
            enc = await self.down.call("graph", "POST", "/encode", {"graph": {
                "episode_id": st.episode_id, "frame": req.step, "sub_goal": sg.text,
                "nodes": [{"name": n.name, "role": n.role.value, "points": n.points, "mask_area": n.mask_area}
                          for n in graph.nodes],
                "edges": [{"src": e.src, "dst": e.dst, "relation": e.relation.value} for e in graph.edges],
                "robot_state": state}}, rid)
        hist = (st.history + [{"feature": enc["feature"], "state": state}])[-meta["n_obs_steps"]:]
        with self.metrics.time_stage("policy", timings):
            pred = await self.down.call("policy", "POST", "/predict", {
                "features": np.stack([h["feature"] for h in hist]).astype(np.float32),
                "states": np.stack([h["state"] for h in hist]).astype(np.float32),
                "text": sg.text, "sampler": req.sampler, "steps": req.steps, "seed": req.seed}, rid)
        if pred.get("checkpoint_id") != meta.get("checkpoint_id"):
            self.meta = None  # the policy service was restarted with other weights: re-read its dims next time
        st.history = hist[-(meta["n_obs_steps"] - 1):] if meta["n_obs_steps"] > 1 else []
        st.last_step = req.step
        with self.metrics.time_stage("state", timings):
            await self.episodes.put(st)
        timings["total"] = round((time.perf_counter() - t0) * 1e3, 3)
        return ActResponse(episode_id=st.episode_id, step=req.step, actions=pred["executable"], sub_goal_index=st.index,
                           sub_goal=sg.text, sub_goal_done=sub_goal_done, episode_done=False, graph_key=enc["key"],
                           completion=completion, timing_ms=timings)

    def _finish(self, st: EpisodeState, step: int, success: bool, reason: str) -> None:
        sg = st.plan.sub_goals[st.index]
        st.results.append(SubGoalResult(index=st.index, text=sg.text, success=success, reason=reason,
                                        start_step=st.start_step if st.start_step is not None else step, end_step=step))
        st.index += 1
        st.start_graph, st.start_step, st.history = None, None, []
        st.done = st.index >= len(st.plan.sub_goals)
