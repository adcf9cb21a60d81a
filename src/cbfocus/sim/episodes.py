"""Closed-loop episodes of the benchmark: a scene driven chunk by chunk by an action source, the
library's :class:`~cbfocus.runner.EpisodeRunner` in this process (:func:`run_episode`) or the
planner over HTTP (``harness.sim``), scored by the env's own predicates.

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
from cbfocus.runner.stages import PredictOptions
from cbfocus.sim.env import make_env, observation, to_numpy


def step_limit(env) -> int:
    """The reset episode's step limit: the scene's own (the sum of its sub-skills' budgets and the
    steps between them), else the time limit ``gym.make`` wrapped it in. ManiSkill keeps that
    limit on its own wrapper, so ``env.spec.max_episode_steps`` reads None."""
    own = getattr(env.unwrapped, "step_limit", None)
    if own is not None:
        return int(own())
    limit = getattr(env, "_max_episode_steps", None) or (env.spec.max_episode_steps if env.spec else None)
    if not limit:
        raise ValueError(f"{env.spec.id if env.spec else env!r} has no step limit: pass max_steps")
    return int(limit)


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
    focus: dict | None = None  # the focused graph the chunk came from (SceneGraph.summary()), to draw
    sub_goal_done: bool = False   # the source judged a sub-goal finished at this request


def drive(env, seed: int, start: Callable[[dict], dict], act: Callable[[int, dict], Chunk],
          max_steps: int | None = None, video: str | Path | None = None, video_name: str | None = None,
          grace_steps: int = 48, settle_steps: int = 10, on_event: Callable[[str], None] | None = None,
          video_every: int = 2) -> dict:
    """Reset ``env`` with ``seed``; ``start(obs)`` begins the episode (returns its plan as
    ``{"sub_goals": [{"skill", "objects": [{"name"}]}]}``), then ``act(step, obs)`` gives each
    chunk, whose every action is executed before the next request. Ends when the source says
    the episode is over, or the scene's sub-skill budget or step limit ends it.

    The score is the env's: its predicates when every sub-skill first holds, else at the end.
    Once they all hold, the source gets up to ``grace_steps`` more steps to see it too (its
    completion detector may judge a few steps later, e.g. once the hand has let go); an episode
    the scene ended otherwise gets one last look. When the source ends the episode first, the
    robot holds its last targets for up to ``settle_steps`` while the objects come to rest.
    ``on_event(text)`` hears each sub-goal as it ends, by the source's verdict and by the env's
    predicates. A video frame holds the render camera and the robot camera's last observation
    with the focused graph drawn in, every ``video_every``-th step (rendering the 512×512 camera
    costs more than the physics). Returns the episode's record."""
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    plan = start(obs)
    say = on_event or (lambda _text: None)
    goals = [g["skill"] for g in plan["sub_goals"]]
    env_done: dict[str, int] = {}   # skill -> the step its predicate first held
    view = None
    limit = max_steps or step_limit(env)
    frames: list[np.ndarray] = []
    steps, requests, ended, final, grace, source_done = 0, 0, "step limit", None, None, False
    while steps < limit and (grace is None or grace > 0):
        chunk = act(steps, obs)
        requests += 1
        if chunk.sub_goal_done:
            say(f"step {steps:4d}: the planner judges a sub-goal done; next: {chunk.sub_goal or 'none (episode over)'}")
        if video:
            view = _robot_view(obs, chunk.focus)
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
            if video and steps % video_every == 0:
                frames.append(_video_frame(env, chunk.sub_goal, view))
            for skill in goals:
                if skill not in env_done and skill in info and bool(info[skill][0]):
                    env_done[skill] = steps
                    say(f"step {steps:4d}: env predicate holds: {skill}")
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
        "steps": steps, "requests": requests, "ended": ended,
        # the scoring: each sub-skill's step budget, what a spent one did, and which spent theirs
        "budgets": u.sub_skill_budgets(), "on_budget": u.on_budget, "budget_spent": u.budget_spent,
        "episode_limit": limit,
        # when each sub-skill's predicate first held (None: never), beside its value at the end:
        # a later sub-goal can undo an earlier one (the score counts it only if it still holds)
        "first_held": {s: env_done.get(s) for s in u.episode_skills()}}
    if video and frames:
        import imageio.v2 as imageio

        path = Path(video) / f"{video_name or f'{env.spec.id}.seed{seed}'}.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        with imageio.get_writer(path, fps=max(1, 20 // video_every), quality=6, macro_block_size=16) as w:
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


def _video_frame(env, sub_goal: str | None, view: np.ndarray | None = None) -> np.ndarray:
    import cv2

    img = env.render()
    a = np.asarray(img.cpu().numpy() if hasattr(img, "cpu") else img)
    a = np.ascontiguousarray((a[0] if a.ndim == 4 else a)[..., :3].astype(np.uint8))
    if view is not None:
        a = np.concatenate([a, cv2.resize(view, (a.shape[0], a.shape[0]), interpolation=cv2.INTER_NEAREST)], axis=1)
    if sub_goal:
        cv2.putText(a, sub_goal[:90], (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return a


ROLE_COLORS = {"gripper": (255, 255, 255), "object": (255, 80, 80), "target": (80, 255, 80), "tool": (80, 160, 255),
               "obstacle": (255, 200, 0)}


def _robot_view(obs: dict, focus: dict | None, scale: int = 4) -> np.ndarray:
    """The first camera's image (what the policy saw), scaled up, with the focused graph's nodes
    (projected centroids) and edges drawn in."""
    import cv2

    name = next(iter(obs["sensor_data"]))
    rgb = to_numpy(obs["sensor_data"][name]["rgb"])[0][..., :3].astype(np.uint8)
    img = np.ascontiguousarray(cv2.resize(rgb, (rgb.shape[1] * scale, rgb.shape[0] * scale), interpolation=cv2.INTER_NEAREST))
    if not focus:
        return img
    K = to_numpy(obs["sensor_param"][name]["intrinsic_cv"])[0]
    E = to_numpy(obs["sensor_param"][name]["extrinsic_cv"])[0]
    uv = {}
    for n in focus.get("nodes", []):
        if n.get("centroid") is None:
            continue
        p = E @ np.r_[np.asarray(n["centroid"], float), 1.0]
        if p[2] <= 1e-3:
            continue
        q = K @ p
        uv[n["name"]] = (int(q[0] / q[2] * scale), int(q[1] / q[2] * scale))
    for e in focus.get("edges", []):
        if e["src"] in uv and e["dst"] in uv:
            a, b = uv[e["src"]], uv[e["dst"]]
            cv2.line(img, a, b, (230, 230, 230), 1, cv2.LINE_AA)
            mid = ((a[0] + b[0]) // 2, (a[1] + b[1]) // 2)
            cv2.putText(img, e["relation"], mid, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
    for n in focus.get("nodes", []):
        if n["name"] in uv:
            c = ROLE_COLORS.get(n["role"], (255, 255, 255))
            cv2.circle(img, uv[n["name"]], 6, c, 2, cv2.LINE_AA)
            cv2.putText(img, n["name"], (uv[n["name"]][0] + 8, uv[n["name"]][1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, c, 1,
                        cv2.LINE_AA)
    return img


def run_episode(runner, env, seed: int, max_steps: int | None = None, video: str | Path | None = None,
                options: PredictOptions | None = None, on_event: Callable[[str], None] | None = None) -> dict:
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
        return Chunk(out.actions, out.sub_goal, focus=out.graph.summary() if out.graph is not None else None,
                     sub_goal_done=out.sub_goal_done)

    record = drive(env, seed, start, act, max_steps, video, on_event=on_event)
    st = state["st"]
    record["planner"] = [r.model_dump() for r in st.results]
    record["agreement"] = agreement(record, record["planner"])
    return record
