"""Pictures and videos of the benchmark: a scene's camera view with the focused scene graph of
one skill drawn over it, and demonstrations replayed to mp4 (the render camera beside the
robot camera's graph overlay)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from cbfocus.graph.render import _png, overlay_image
from cbfocus.perception.segment import OracleSegmenter
from cbfocus.sim.convert import load_trajectories, replay_episode, skill_graph
from cbfocus.sim.env import camera_frames


def graph_overlay(env, obs, graph, scale: int = 4) -> np.ndarray:
    f = camera_frames(env, obs)[0]
    names = [n for n in graph.names if n != "gripper"]
    masks = OracleSegmenter().segment(f.rgb, f.depth, names, f.extras)
    return overlay_image(graph, f.rgb, f.camera, masks, scale)


def scene_picture(env_id: str, skill: str | None = None, seed: int = 0, variation: dict | None = None,
                  tries: int = 20) -> bytes:
    """PNG of ``env_id`` after ``reset(seed)``: the camera view, ``skill``'s focused objects
    tinted and its graph's nodes and edges drawn (default: the episode's first sub-skill).
    Where the seed's episode does not hold ``skill`` (compositions draw their case), the next
    seeds are tried, up to ``tries``, so the picture shows the objects bound in a real episode."""
    import gymnasium as gym

    import cbfocus.sim.tasks  # noqa: F401

    kw = {} if variation is None else {"variation": variation}
    env = gym.make(env_id, obs_mode="rgb+depth+segmentation", **kw)
    try:
        for s in range(seed, seed + tries):
            obs, _ = env.reset(seed=s)
            u = env.unwrapped
            skill = skill or u.episode_skills()[0]
            if skill in u.episode_skills():
                break
        else:
            raise ValueError(f"{env_id}: no episode with {skill!r} in seeds {seed}..{seed + tries - 1}")
        names = u.episode_bindings()[skill]
        return _png(graph_overlay(env, obs, skill_graph(env, obs, skill, names)))
    finally:
        env.close()


def replay_video(h5_path: str | Path, out: str | Path, episode: int = 0, fps: int = 20) -> dict:
    """Replay episode ``episode`` of a trajectory file to an mp4: the 512x512 render camera on
    the left, the robot camera with the skill's focused graph on the right."""
    import imageio.v2 as imageio

    env_info, episodes = load_trajectories(h5_path)
    ep = next((e for e in episodes if int(e["episode_id"]) == episode), None)
    if ep is None:
        raise ValueError(f"{h5_path}: no episode {episode} (has {[e['episode_id'] for e in episodes]})")
    frames: list[np.ndarray] = []
    last = {}

    def on_step(env, obs, graph):
        if graph is not None:
            last["g"] = graph
        view = env.render()
        view = np.asarray(view.cpu().numpy() if hasattr(view, "cpu") else view)
        view = view[0] if view.ndim == 4 else view
        over = graph_overlay(env, obs, last["g"])
        over = cv2.resize(over, (view.shape[1], view.shape[0]), interpolation=cv2.INTER_AREA)
        frames.append(np.concatenate([view[..., :3].astype(np.uint8), over], axis=1))

    _, _, ok = replay_episode(h5_path, ep, on_step=on_step, render=True, env_info=env_info)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(out, fps=fps, quality=6, macro_block_size=16) as w:
        for f in frames:
            w.append_data(f)
    return {"path": str(out), "frames": len(frames), "success": ok}
