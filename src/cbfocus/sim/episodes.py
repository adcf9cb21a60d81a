"""Closed-loop episodes of the benchmark: a scene driven chunk by chunk by an action source, the
library's :class:`~cbfocus.runner.EpisodeRunner` in this process (:func:`run_episode`) or the
planner over HTTP (``clients.sim``), scored by the env's own predicates.

The camera renders only when a new chunk is asked for: between requests the physics steps
without observations. :class:`ExpertChunks` is a **stand-in for a trained policy**: it serves
the scripted expert's recorded actions, chunk by chunk, through the runner's predict stage, so
planning, focus and completion can be checked before any policy is trained.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cbfocus.planner.skills import SKILLS
from cbfocus.runner.stages import Observation, PredictOptions


def observation(env, obs: dict) -> Observation:
    """A ManiSkill ``rgb+depth+segmentation`` observation as the runner's observation."""
    from cbfocus.sim.convert import camera_frames, gripper_state, robot_state

    gripper, tcp = gripper_state(env)
    return Observation(camera_frames(env, obs), robot_state(env), gripper, tcp)


def make_env(env_id: str, env_kwargs: dict | None = None, render: bool = False):
    import gymnasium as gym

    import cbfocus.sim.tasks  # noqa: F401  (registers the scenes)

    kw = dict(env_kwargs or {})
    kw.setdefault("obs_mode", "rgb+depth+segmentation")
    if render:
        kw["render_mode"] = "rgb_array"
    return gym.make(env_id, **kw)


def step_physics(env, action) -> tuple[dict, bool]:
    """One control step without rendering any camera: ``(info, terminated)``. ManiSkill's own
    ``step`` renders every sensor on every step; a chunked policy looks only at the first."""
    u = env.unwrapped
    u._step_action(None if action is None else np.asarray(action, np.float32))
    u._elapsed_steps += 1
    info = u.get_info()
    return info, bool(info["success"][0]) or bool(info["fail"][0])


def expert_actions(env_id: str, seed: int, env_kwargs: dict | None = None) -> tuple[np.ndarray, dict[str, bool]]:
    """The scripted expert's actions for one seed of a scene (recorded without cameras) and
    its sub-skill results."""
    import gymnasium as gym

    from cbfocus.sim.experts import solve

    class Record(gym.Wrapper):
        actions: list = []

        def step(self, action):
            self.actions.append(np.asarray(action, np.float32).reshape(-1))
            return self.env.step(action)

    kw = {**(env_kwargs or {}), "obs_mode": "state"}
    env = Record(make_env(env_id, kw))
    env.actions = []
    try:
        ok = solve(env, seed=seed)
    finally:
        env.close()
    return np.stack(env.actions), ok


class ExpertChunks:
    """Stages whose predict serves recorded expert actions, ``n_action_steps`` per call, in
    place of a trained network (every other stage is ``base``'s). A stand-in, for checking the
    composition loop; past the recording's end it holds the last action."""

    def __init__(self, base, actions: np.ndarray) -> None:
        self.base, self.actions, self.cursor = base, np.asarray(actions, np.float32), 0

    def __getattr__(self, name: str):
        return getattr(self.base, name)

    def predict(self, features, states, text, options: PredictOptions) -> np.ndarray:
        n = self.base.info().n_action_steps
        idx = np.minimum(np.arange(self.cursor, self.cursor + n), len(self.actions) - 1)
        self.cursor += n
        return self.actions[idx]


@dataclass
class Chunk:
    actions: np.ndarray        # (n, action_dim); empty: the episode is over
    sub_goal: str | None = None
    error: str | None = None   # why the source could not go on (e.g. an object it cannot find)


def drive(env, seed: int, start: Callable[[dict], dict], act: Callable[[int, dict], Chunk],
          max_steps: int | None = None, video: str | Path | None = None, video_name: str | None = None,
          grace_steps: int = 48, settle_steps: int = 10) -> dict:
    """Reset ``env`` with ``seed``; ``start(obs)`` begins the episode (returns its plan as
    ``{"sub_goals": [{"skill", "objects": [{"name"}]}]}``), then ``act(step, obs)`` gives each
    chunk, whose every action is executed before the next request. Ends when the source says
    the episode is over, or the scene's sub-skill budget or step limit ends it.

    The score is the env's: its predicates when every sub-skill first holds, else at the end.
    Once they all hold, the source gets up to ``grace_steps`` more steps to see it too (its
    completion detector may judge a few steps later, e.g. once the hand has let go); an episode
    the scene ended otherwise gets one last look. When the source ends the episode first, the
    robot holds its last targets for up to ``settle_steps`` while the objects come to rest.
    Returns the episode's record."""
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    plan = start(obs)
    limit = max_steps or env.spec.max_episode_steps or 1000
    frames: list[np.ndarray] = []
    steps, requests, ended, final, grace, source_done = 0, 0, "step limit", None, None, False
    while steps < limit and (grace is None or grace > 0):
        chunk = act(steps, obs)
        requests += 1
        if len(chunk.actions) == 0:
            ended, source_done = "planner done" if final is None else "all sub-skills done", True
            if chunk.error:
                ended = f"error: {chunk.error}"
            break
        failed = False
        for a in chunk.actions:
            info, terminated = step_physics(env, a)
            steps += 1
            if grace is not None:
                grace -= 1
            if video:
                frames.append(_video_frame(env, chunk.sub_goal))
            if final is None and bool(info["success"][0]):
                final, grace = u.evaluate(), grace_steps
            failed = final is None and bool(info["fail"][0])
            if failed or steps >= limit or (grace is not None and grace <= 0):
                break
        if failed:
            ended = "sub-skill budget"
            break
        obs = u.get_obs(u.get_info())
    else:
        if final is not None:
            ended = "all sub-skills done"
    if not source_done:
        act(steps, u.get_obs(u.get_info()))   # one last look lets the source judge the final state
        requests += 1
    elif final is None:   # the source stopped: the robot holds its last targets while the scene settles
        for _ in range(settle_steps):
            info, _ = step_physics(env, None)
            if bool(info["success"][0]):
                final = u.evaluate()
                break
    ev = final if final is not None else u.evaluate()
    record: dict[str, Any] = {
        "env_id": env.spec.id, "seed": seed, "instruction": u.instruction, "score": float(ev["score"][0]),
        "success": bool(ev["success"][0]), "sub_skills": {s: bool(ev[s][0]) for s in u.episode_skills()},
        "expected_plan": [[s, [u.episode_bindings()[s][slot] for slot, _ in SKILLS[s].roles]] for s in u.episode_skills()],
        "plan": [[g["skill"], [o["name"] for o in g["objects"]]] for g in plan["sub_goals"]],
        "steps": steps, "requests": requests, "ended": ended}
    if video and frames:
        import imageio.v2 as imageio

        path = Path(video) / f"{video_name or f'{env.spec.id}.seed{seed}'}.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        with imageio.get_writer(path, fps=20, quality=6, macro_block_size=16) as w:
            for f in frames:
                w.append_data(f)
        record["video"] = str(path)
    return record


def agreement(record: dict, results: list[dict]) -> list[dict]:
    """Per sub-goal of the plan: the planner's verdict (its ``results``; one it never finished
    counts as not achieved) beside the env's predicate of the same skill at the episode's end."""
    verdict = {r.get("skill"): bool(r["success"]) for r in results}
    out = []
    for skill, _ in record["plan"]:
        env_ok = record["sub_skills"].get(skill)
        out.append({"skill": skill, "planner": verdict.get(skill, False), "env": env_ok,
                    "agree": env_ok == verdict.get(skill, False)})
    return out


def _video_frame(env, sub_goal: str | None) -> np.ndarray:
    import cv2

    img = env.render()
    a = np.asarray(img.cpu().numpy() if hasattr(img, "cpu") else img)
    a = np.ascontiguousarray((a[0] if a.ndim == 4 else a)[..., :3].astype(np.uint8))
    if sub_goal:
        cv2.putText(a, sub_goal[:70], (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return a


def run_episode(runner, env, seed: int, max_steps: int | None = None, video: str | Path | None = None,
                options: PredictOptions | None = None) -> dict:
    """One episode of ``env`` driven by an :class:`~cbfocus.runner.EpisodeRunner` in this
    process; the record adds the planner's sub-goal results and their agreement with the env."""
    state: dict = {}

    def start(obs):
        st = runner.start(env.unwrapped.instruction, observation(env, obs), episode_id=f"seed{seed}")
        state["st"] = st
        return st.plan.model_dump(mode="json")

    def act(step, obs):
        try:
            out = runner.act(state["st"], step, observation(env, obs), options)
        except ValueError as exc:   # FocusError, SegmentationError, RunnerError: the episode cannot go on
            return Chunk(np.zeros((0, 0), np.float32), error=str(exc))
        return Chunk(out.actions, out.sub_goal)

    record = drive(env, seed, start, act, max_steps, video)
    st = state["st"]
    record["planner"] = [r.model_dump() for r in st.results]
    record["agreement"] = agreement(record, record["planner"])
    return record
