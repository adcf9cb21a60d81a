"""Serving logic of the planner: the library's episode runner (:mod:`cbfocus.runner`) behind
``/episodes`` and ``/act``, its state in Redis. The stages run over HTTP on the other services
(``CBF_PLANNER_MODE=http``; geometric relations, a pure function of the node points, run here
even then) or all in this process (``embedded``)."""

from __future__ import annotations

import numpy as np

from cbfocus.config import RetryConfig, ReturnToStartConfig
from cbfocus.graph.builder import FocusError
from cbfocus.perception.segment import SegmentationError
from cbfocus.planner.completion import CompletionChain, StepBudget, default_detector
from cbfocus.planner.decompose import DecompositionError, RuleBasedDecomposer
from cbfocus.relations.base import GripperState
from cbfocus.runner import (EpisodeRunner, EpisodeState, Observation, PredictOptions, RunnerError, StepOrderError,
                            new_episode)
from services.common.app import InferenceExecutor, Metrics
from services.common.protocol import ServiceError, check_array
from services.common.settings import StackSettings
from services.common.store import RedisStore
from services.common.observation import tcp_of, to_camera_frames
from services.planner.downstream import SERVICES, Downstream, HttpStages, PolicyMeta, log
from services.planner.protocol import (
    ActRequest, ActResponse, EpisodeRequest, EpisodeResponse, EpisodeStatus, FocusEdge, FocusNode, ObservationIn,
    PlannerMetadata,
)
from services.planner.state import EpisodeStateStore
from services.common.backends import make_backend
from services.common.store import graph_key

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


def to_observation(obs: ObservationIn, field: str = "observation") -> Observation:
    frames = to_camera_frames(obs.frames, f"{field}.frames")
    pose, pos = tcp_of(obs.gripper, f"{field}.gripper")
    state = check_array(obs.robot_state, f"{field}.robot_state", dtypes=("float",), ndim=1, finite=True)
    gripper = None if pos is None else GripperState(pos, obs.gripper.width, obs.gripper.closing)
    goals = {}
    for k, v in obs.goals.items():
        if len(v) != 3 or not np.isfinite(v).all():
            raise ServiceError(422, "a goal is 3 finite numbers", f"{field}.goals.{k}")
        goals[k] = np.asarray(v, np.float32)
    return Observation(frames, state.astype(np.float32), gripper, pose, goals)


class PlannerServing:
    def __init__(self, settings: StackSettings, metrics: Metrics) -> None:
        self.settings, self.metrics = settings, metrics
        self.redis = RedisStore(settings.redis(), namespace=settings.redis_namespace)
        self.episodes = EpisodeStateStore(self.redis, settings.episode_ttl_s, settings.spill_dir())
        self.decomposer, self.detector = make_backends(settings)
        self.executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
        self.meta = PolicyMeta(settings.segmenter)
        self.down = Downstream(settings)
        self.local, self.relations = None, None
        if settings.planner_mode == "embedded":
            from services.planner.embedded import embedded_stages
            self.local = embedded_stages(settings, self.detector)
            if warning := self.local.info().segmenter_mismatch(settings.segmenter):
                log.warning(warning)
            self.urls = dict.fromkeys(SERVICES, "embedded")
        else:
            self.urls = dict(self.down.urls)
            if settings.relations_backend == "geometric":   # a pure function of the points: here, not over HTTP
                self.relations = make_backend(settings)
                self.urls["relations"] = "embedded"

    def runner(self, rid: str | None) -> EpisodeRunner:
        stages = self.local or HttpStages(self.down, self.detector, self.settings, self.meta, rid, self.relations)
        return EpisodeRunner(stages, self.decomposer, ReturnToStartConfig(
            enabled=self.settings.return_to_start, release_after_failure=self.settings.release_after_failure),
            RetryConfig(enabled=self.settings.retry_failed))

    async def _run(self, fn, *args):
        """A runner call in a worker thread, its errors as HTTP errors."""
        try:
            return await self.executor.run(fn, *args)
        except StepOrderError as exc:
            raise ServiceError(409, str(exc), exc.field) from None
        except RunnerError as exc:
            raise ServiceError(422, str(exc), exc.field) from None
        except DecompositionError as exc:
            raise ServiceError(422, str(exc), "instruction") from None
        except (FocusError, SegmentationError) as exc:
            # a focus error's field is a part of the observation; a segmentation error's is not
            field = exc.field if isinstance(exc, FocusError) else None
            raise ServiceError(422, str(exc), f"observation.{field}" if field else "observation") from None

    # ---- episodes -----------------------------------------------------------------------
    async def create_episode(self, req: EpisodeRequest, rid: str | None = None) -> EpisodeResponse:
        if req.episode_id is not None and await self.episodes.get(req.episode_id) is not None:
            raise ServiceError(409, f"episode {req.episode_id!r} exists", "episode_id")
        obs = to_observation(req.observation) if req.observation is not None else None
        plan, scene = await self._run(self.runner(rid).plan, req.instruction, obs, req.scene_objects)
        st = new_episode(req.instruction, plan, req.episode_id, scene, obs.tcp_pose if obs is not None else None,
                         return_to_start=req.return_to_start, robot_state=obs.robot_state if obs is not None else None)
        await self.episodes.put(st)
        described = None if scene is None else {
            "objects": [{"name": n.name, "color": n.color, "centroid": n.centroid.round(4).tolist()} for n in scene.nodes],
            "edges": [[e.src, e.relation.value, e.dst] for e in scene.edges]}
        return EpisodeResponse(episode_id=st.episode_id, plan=st.plan, scene=described)

    async def _state(self, eid: str, take: bool = False) -> EpisodeState:
        st = await (self.episodes.take(eid) if take else self.episodes.get(eid))
        if st is None:
            raise ServiceError(404, f"unknown episode {eid!r}", "episode_id")
        return st

    async def status(self, eid: str) -> EpisodeStatus:
        st = await self._state(eid)
        return EpisodeStatus(episode_id=eid, instruction=st.instruction, plan=st.plan, sub_goal_index=st.sub_goal_index,
                             episode_done=st.done, last_step=st.last_step, results=st.results, score=st.score,
                             state_backend="memory" if self.redis.degraded else "redis",
                             return_to_start=self.settings.return_to_start if st.return_to_start is None
                             else st.return_to_start)

    # ---- act ----------------------------------------------------------------------------
    async def act(self, req: ActRequest, rid: str) -> ActResponse:
        st = await self._state(req.episode_id, take=True)
        obs = to_observation(req.observation)
        out = await self._run(self.runner(rid).act, st, req.step, obs,
                              PredictOptions(req.sampler, req.steps, req.seed))
        key, graph_bytes = out.graph_key, None
        if self.local is not None and out.graph is not None:   # embedded: store the graph as the graph service would
            key = graph_key(st.episode_id, req.step, out.sub_goal or "", out.graph.digest())
            graph_bytes = out.graph.to_msgpack()
        with self.metrics.time_stage("state", out.timings_ms):   # the episode state (and graph): one round trip
            also = [] if graph_bytes is None else [(f"graph:{key}", graph_bytes, self.settings.cache_ttl_s)]
            await self.episodes.put(st, also)   # RedisStore never raises: a write that fails is dropped, degraded
        for stage, ms in out.timings_ms.items():
            if stage not in ("total", "state"):
                self.metrics.stage.labels(stage).observe(ms / 1e3)
        focus = out.graph.summary() if out.graph is not None else {"nodes": [], "edges": []}
        return ActResponse(episode_id=st.episode_id, step=req.step, actions=out.actions, sub_goal_index=out.sub_goal_index,
                           sub_goal=out.sub_goal, sub_goal_done=out.sub_goal_done, episode_done=out.episode_done,
                           policy_text=out.policy_text,
                           graph_key=key, completion=out.completion, history_steps=out.history_steps,
                           feature_cached=out.feature_cached, focus=[FocusNode(**n) for n in focus["nodes"]],
                           focus_edges=[FocusEdge(**e) for e in focus["edges"]], timing_ms=out.timings_ms)

    async def metadata(self, rid: str | None = None) -> PlannerMetadata:
        """What this planner serves: its mode, decomposer and the policy's checkpoint and shapes."""
        info = await self._run(lambda: self.runner(rid).stages.info())
        s = self.settings
        return PlannerMetadata(**info.model_dump(exclude={"sampling", "conditioning"}), mode=s.planner_mode,
                               decomposer=self.decomposer.name, return_to_start=s.return_to_start,
                               release_after_failure=s.release_after_failure, retry_failed=s.retry_failed,
                               segmenter=s.segmenter, masks_warning=info.segmenter_mismatch(s.segmenter))

    async def close(self) -> None:
        self.down.close()
        await self.redis.close()
