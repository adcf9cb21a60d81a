"""The simulated robot client: drive a benchmark scene (ManiSkill3) over HTTP.

    python -m harness.sim --url http://127.0.0.1:8000 --env CBF-CubeOutAndIn-v1 --seeds 0 1 2 [--video out/]

Per episode: reset the scene with the seed, start a planner episode with the scene's
instruction and its first observation (the planner plans from that scene), then request a
chunk (``/act`` with the camera's RGB-D + segmentation, intrinsics, extrinsics, joint state and
gripper state; the camera renders only then) and execute all of its actions, until the planner
says the episode is done or the scene's step limit or sub-skill budget ends it
(:func:`cbfocus.sim.episodes.drive`). Prints one JSON line per episode: the scene's score
(fraction of sub-skills done), each sub-skill predicate, the plan beside the scene's own, the
planner's sub-goal results and their agreement with the env, steps and requests.

It needs the ``sim`` extra (ManiSkill, hence torch, in this process only); the planner and the
other services may run anywhere.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from clients.client import FocusClient, FocusClientError


def observation(env, obs: dict) -> dict:
    """A ManiSkill ``rgb+depth+segmentation`` observation as an ``/act`` observation."""
    from cbfocus.sim.env import camera_frames, gripper_state, robot_state

    frames = [{"depth": f.depth.astype(np.int32), "rgb": f.rgb, "intrinsics": f.camera.intrinsics,
               "extrinsics": f.camera.cam2world, "segmentation": f.extras["segmentation"],
               "id_to_name": {int(k): v for k, v in f.extras["id_to_name"].items()}}
              for f in camera_frames(env, obs)]
    g, tcp = gripper_state(env)
    return {"frames": frames, "robot_state": robot_state(env),
            "gripper": {"tcp_pose": tcp, "width": float(g.width), "closing": bool(g.closing)}}


SEED_STRIDE = 1_000_000   # request seeds of one episode: sample_seed * SEED_STRIDE + step


def run_episode(client: FocusClient, env_id: str, seed: int, max_steps: int | None = None,
                video: str | Path | None = None, env_kwargs: dict | None = None, expert: bool = False,
                on_event=None, sample_seed: int | None = None, execute: int | None = None, **act_kwargs: Any) -> dict:
    """One episode of ``env_id`` driven by the stack behind ``client``; returns its record.
    ``expert``: execute the scripted expert's recorded actions, chunk by chunk, in place of the
    returned chunks (a stand-in for a trained policy: the planning, focus and completion are the
    stack's). ``sample_seed``: seed every chunk's diffusion noise (request seed
    ``sample_seed * 1,000,000 + step``), so the episode replays exactly on the same machine.
    ``execute``: run only the first K actions of each chunk before asking again (the history the
    policy sees keeps its spacing: the runner picks frames by step)."""
    from cbfocus.sim.episodes import Chunk, agreement, drive, expert_actions
    from cbfocus.sim.env import make_env

    if sample_seed is not None and "seed" in act_kwargs:
        raise ValueError("give sample_seed or a fixed request seed, not both")
    if execute is not None and execute < 1:
        raise ValueError(f"execute must be at least 1 action a chunk, got {execute}")

    env = make_env(env_id, env_kwargs, render=bool(video))
    recorded = expert_actions(env_id, seed, env_kwargs)[0] if expert else None
    ep: dict = {}

    def start(obs):
        # the expert's recorded actions are one unbroken demonstration: no return between its sub-goals
        ep.update(client.new_episode(env.unwrapped.instruction, observation=observation(env, obs),
                                     return_to_start=False if expert else None))
        return ep["plan"]

    def act(step, obs):
        try:
            noise = {} if sample_seed is None else {"seed": sample_seed * SEED_STRIDE + step}
            r = client.act(ep["episode_id"], step, observation(env, obs), **noise, **act_kwargs)
        except FocusClientError as exc:
            if exc.status != 422:   # the stack is down or refuses the client: not the episode's fault
                raise
            return Chunk(np.zeros((0, 0), np.float32), error=str(exc))
        actions = r.actions if execute is None else r.actions[:execute]
        if recorded is not None and len(actions):
            actions = recorded[np.minimum(np.arange(step, step + len(actions)), len(recorded) - 1)]
        return Chunk(actions, r.sub_goal, focus={"nodes": r.focus, "edges": r.focus_edges}, sub_goal_done=r.sub_goal_done)

    try:
        record = drive(env, seed, start, act, max_steps, video, on_event=on_event)
    finally:
        env.close()
    record["episode_id"] = ep.get("episode_id")
    record["planner"] = client.episode(ep["episode_id"]).get("results", []) if ep else []
    record["agreement"] = agreement(record, record["planner"])
    return record


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=None)
    ap.add_argument("--env", required=True, help="a benchmark scene, e.g. CBF-CubeOutAndIn-v1")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--plain", action="store_true", help="no distractors or other scene variation")
    ap.add_argument("--video", default=None, help="folder for one mp4 per episode")
    ap.add_argument("--expert", action="store_true",
                    help="execute the scripted expert's actions in place of the policy's (checks planning and completion)")
    args = ap.parse_args(argv)
    scores = []
    with FocusClient(args.url, args.token, timeout=120) as c:
        for seed in args.seeds:
            try:
                rec = run_episode(c, args.env, seed, args.max_steps, args.video,
                                  {"variation": {}} if args.plain else None, expert=args.expert)
            except FocusClientError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 1
            scores.append(rec["score"])
            print(json.dumps(rec))
    print(f"mean_score: {np.mean(scores):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
