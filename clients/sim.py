"""The simulated robot client: drive a benchmark scene (ManiSkill3) over HTTP.

    python -m clients.sim --url http://127.0.0.1:8000 --env CBF-CubeOutAndIn-v1 --seeds 0 1 2 [--video out/]

Per episode: reset the scene with the seed, start a planner episode with the scene's
instruction and object names, then each control step take one action from the action-chunk
broker (a new ``/act`` request, with the camera's RGB-D + segmentation, intrinsics,
extrinsics, joint state and gripper state, only when the chunk is used up), step the
simulator, and stop when the planner says the episode is done or the scene's step limit or
sub-skill budget ends it. Prints one JSON line per episode: the scene's score (fraction of
sub-skills done), each sub-skill predicate, the planner's sub-goal results, steps and requests.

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

from clients.broker import ActionChunkBroker
from clients.client import FocusClient, FocusClientError


def observation(env, obs: dict) -> dict:
    """A ManiSkill ``rgb+depth+segmentation`` observation as an ``/act`` observation."""
    from cbfocus.sim.convert import camera_frames, gripper_state, robot_state

    frames = [{"depth": f.depth.astype(np.int32), "rgb": f.rgb, "intrinsics": f.camera.intrinsics,
               "extrinsics": f.camera.cam2world, "segmentation": f.extras["segmentation"],
               "id_to_name": {int(k): v for k, v in f.extras["id_to_name"].items()}}
              for f in camera_frames(env, obs)]
    g, tcp = gripper_state(env)
    return {"frames": frames, "robot_state": robot_state(env),
            "gripper": {"tcp_pose": tcp, "width": float(g.width), "closing": bool(g.closing)}}


def run_episode(client: FocusClient, env_id: str, seed: int, max_steps: int | None = None,
                video: str | Path | None = None, env_kwargs: dict | None = None, **act_kwargs: Any) -> dict:
    """One episode of ``env_id`` driven by the stack behind ``client``; returns its record."""
    import gymnasium as gym

    import cbfocus.sim.tasks  # noqa: F401  (registers the scenes)

    kw = dict(env_kwargs or {})
    kw["obs_mode"] = "rgb+depth+segmentation"
    if video:
        kw["render_mode"] = "rgb_array"
    env = gym.make(env_id, **kw)
    frames: list[np.ndarray] = []
    try:
        obs, _ = env.reset(seed=seed)
        u = env.unwrapped
        ep = client.new_episode(u.instruction, scene_objects=list(u.objects))
        eid = ep["episode_id"]
        broker = ActionChunkBroker(client, eid, **act_kwargs)
        limit = max_steps or env.spec.max_episode_steps or 1000
        steps, ended = 0, "planner done"
        for step in range(limit):
            a = broker.action(step, lambda: observation(env, obs))
            if a is None:
                break
            obs, _, terminated, truncated, info = env.step(np.asarray(a, np.float32))
            steps += 1
            if video:
                frames.append(_frame(env.render()))
            if bool(terminated) or bool(truncated):
                ended = "sub-skill budget" if bool(info.get("fail", [False])[0]) else \
                    ("all sub-skills done" if bool(info["success"][0]) else "scene step limit")
                break
        else:
            ended = "max steps"
        ev = u.evaluate()
        record = {"env_id": env_id, "seed": seed, "episode_id": eid, "instruction": u.instruction,
                  "score": float(ev["score"][0]), "success": bool(ev["success"][0]),
                  "sub_skills": {s: bool(ev[s][0]) for s in u.episode_skills()}, "steps": steps,
                  "requests": broker.requests, "ended": ended,
                  "plan": [g["skill"] for g in ep["plan"]["sub_goals"]],
                  "planner": client.episode(eid).get("results", [])}
    finally:
        env.close()
    if video and frames:
        import imageio.v2 as imageio

        path = Path(video) / f"{env_id}.seed{seed}.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        with imageio.get_writer(path, fps=20, quality=6, macro_block_size=16) as w:
            for f in frames:
                w.append_data(f)
        record["video"] = str(path)
    return record


def _frame(img) -> np.ndarray:
    a = np.asarray(img.cpu().numpy() if hasattr(img, "cpu") else img)
    return (a[0] if a.ndim == 4 else a)[..., :3].astype(np.uint8)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=None)
    ap.add_argument("--env", required=True, help="a benchmark scene, e.g. CBF-CubeOutAndIn-v1")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--plain", action="store_true", help="no distractors or other scene variation")
    ap.add_argument("--video", default=None, help="folder for one mp4 per episode")
    args = ap.parse_args(argv)
    scores = []
    with FocusClient(args.url, args.token, timeout=120) as c:
        for seed in args.seeds:
            try:
                rec = run_episode(c, args.env, seed, args.max_steps, args.video,
                                  {"variation": {}} if args.plain else None)
            except FocusClientError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 1
            scores.append(rec["score"])
            print(json.dumps(rec))
    print(f"mean_score: {np.mean(scores):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
