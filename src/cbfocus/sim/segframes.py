"""Labelled frames for the text-prompted segmenter, rendered from the atomic skills' demonstrations
in their training scenes with every scene variation on.

    python -m cbfocus.sim segframes --demos data/demos --out data/segframes.zarr [--per-skill 40] [--frames 5]

For each demonstration taken (the first ``--per-skill`` of each skill, by seed), the skill's
training scene is built with :data:`SEG_VARIATION` (0-6 random distractors, each at even odds a
copy of one of the benchmark's objects the scene lacks, under that object's name
(:mod:`cbfocus.sim.tasks.lookalikes`); the table's and the floor's colour and the lighting, except
in a third of the resets, which keep the training scenes' own look; the camera jittered by up to
3 cm) and reset with a seed of its own
(from :data:`SEG_SEED_BASE`, apart from the demonstrations', the evaluation splits' and the
corrections' seeds). ``--frames`` of the demonstration's recorded states are restored into it: the
robot and the skill's objects as demonstrated, the distractors placed again clear of the objects
where they are now. The camera renders each; the simulator's ids give the labels. Never a
composition scene: those are what the segmenter is measured on (``bench/segmentation.py``).

Clutter in the perception data is fair (Grounded-SAM learned from cluttered images); the policy
still trains on the plain scenes only.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from cbfocus.perception.segment import normalize_name
from cbfocus.sim.registry import TRAINING as SKILL_ENVS

SEG_SEED_BASE = 60000
# a third of the resets keep the training scenes' own look (the textured table, the default floor
# and light), which the policy's plain scenes have: with colours and light always varied, the
# segmenter never saw that table, and found almost no apple, banana or push obstacle on it
# half the distractors are copies of benchmark objects the scene lacks: with primitives only, each
# object was seen only in its own skill's scene, and composition frames called the banana the
# yellow tool and the apple the red cube
SEG_VARIATION = dict(distractors=(0, 6), table_color=True, background_color=True, lighting=True, camera_jitter=0.03,
                     default_look=1 / 3, lookalikes=0.5)


def benchmark_vocabulary() -> list[str]:
    """Every object name a sub-goal of the benchmark binds (its scenes' ``bindings``), sorted:
    the closed vocabulary of the learned segmenter."""
    import cbfocus.sim.tasks  # noqa: F401  (registers the scenes)
    from mani_skill.utils.registration import REGISTERED_ENVS

    from cbfocus.sim.registry import scenes

    names = {normalize_name(n) for env_id, _, _ in scenes() for slots in REGISTERED_ENVS[env_id].cls.bindings.values()
             for n in slots.values()}
    return sorted(names)


def label_map(seg: np.ndarray, id_to_name: dict[int, str], vocabulary: list[str]) -> np.ndarray:
    """(H, W) uint8: the vocabulary index + 1 of the object at each pixel by the simulator's ids, 0 elsewhere."""
    index = {n: i + 1 for i, n in enumerate(vocabulary)}
    lut = np.zeros(max(int(seg.max()), max(id_to_name, default=0)) + 1, np.uint8)
    for i, name in id_to_name.items():
        lut[int(i)] = index.get(normalize_name(name), 0)
    return lut[np.asarray(seg, np.int64)]


def render_frames(env, h5_path, episode: dict, seed: int, n_frames: int, vocabulary: list[str]):
    """``n_frames`` states of one recorded demonstration restored into ``env`` (a training scene with
    the variation on) after a reset with ``seed``; returns rgb, depth (mm), labels and per-frame meta."""
    import torch

    from cbfocus.sim.convert import recorded_states
    from cbfocus.sim.env import id_to_name, to_numpy

    _, states = recorded_states(h5_path, int(episode["episode_id"]))
    env.reset(seed=seed)
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    steps = sorted(rng.choice(len(states), size=min(n_frames, len(states)), replace=False).tolist())
    ids = id_to_name(env)
    # the distractors that copy a benchmark object carry its name (a primitive is "distractor_<i>")
    lookalikes = sorted(n for n in (normalize_name(d.name) for d in u._distractors) if n in vocabulary)
    rgbs, depths, labels, meta = [], [], [], []
    for t in steps:
        u.set_state_dict(states[t])
        torch.manual_seed(seed * 1000 + t)
        u._place_distractors(1)   # clear of the objects where the demonstration has them now
        obs = u.get_obs()
        for cam, data in obs["sensor_data"].items():
            rgbs.append(to_numpy(data["rgb"])[0].astype(np.uint8))
            depths.append(np.clip(to_numpy(data["depth"])[0, ..., 0], 0, 65535).astype(np.uint16))
            labels.append(label_map(to_numpy(data["segmentation"])[0, ..., 0], ids, vocabulary))
            meta.append({"env_id": env.spec.id, "source": Path(h5_path).name, "episode_id": int(episode["episode_id"]),
                         "seed": int(seed), "step": int(t), "camera": cam, "distractors": len(u._distractors),
                         "default_look": bool(u._default_look), "lookalikes": lookalikes})
    return np.stack(rgbs), np.stack(depths), np.stack(labels), meta


_ENVS: dict = {}


def _job(job):
    h5, episode, env_info, seed, n_frames, vocabulary = job
    from cbfocus.sim.env import make_env
    from cbfocus.sim.tasks.base import SceneVariation

    key = env_info["env_id"]
    if key not in _ENVS:
        for old in _ENVS.values():
            old.close()
        _ENVS.clear()
        kw = {**env_info.get("env_kwargs", {}), "obs_mode": "rgb+depth+segmentation",
              "variation": SceneVariation(**SEG_VARIATION).model_dump()}
        _ENVS[key] = make_env(key, kw)
    return h5, episode, render_frames(_ENVS[key], h5, episode, seed, n_frames, vocabulary)


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def build(demos: str | Path, out: str | Path, per_skill: int = 40, n_frames: int = 5, workers: int = 2,
          skills: list[str] | None = None, progress: bool = True) -> dict:
    """Frames of the first ``per_skill`` demonstrations of each skill in ``demos`` (``<skill>/`` folders,
    as ``python -m cbfocus.sim dataset`` writes them) into the frame store ``out``; resumable."""
    from tqdm.auto import tqdm

    from cbfocus.sim.convert import load_trajectories
    from cbfocus.training.segframes import FrameStore

    vocabulary = benchmark_vocabulary()
    store = FrameStore(out, "a", vocabulary=vocabulary, image_size=128)
    have = store.sources
    jobs = []
    for k, skill in enumerate(skills or list(SKILL_ENVS)):
        found = []
        for h5 in sorted((Path(demos) / skill).glob(f"*.{skill}.w*.h5")):
            info, episodes = load_trajectories(h5)
            found += [(int(ep["episode_seed"]), str(h5), ep, info) for ep in episodes if ep.get("success", True)]
        found.sort(key=lambda j: (j[0], j[1]))
        for j, (_, h5, ep, info) in enumerate(found[:per_skill]):
            if (Path(h5).name, int(ep["episode_id"])) not in have:
                jobs.append((h5, ep, info, SEG_SEED_BASE + 1000 * k + j, n_frames, vocabulary))
    t0 = time.perf_counter()
    made = 0
    if workers > 1 and len(jobs) > 1:
        pool = mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=_worker_init)
        results = pool.imap(_job, jobs)
    else:
        pool, results = None, map(_job, jobs)
    try:
        for h5, ep, (rgb, depth, labels, meta) in tqdm(results, total=len(jobs), desc="segmenter frames",
                                                       disable=not progress):
            store.append(rgb, depth, labels, meta, (Path(h5).name, int(ep["episode_id"])))
            made += len(meta)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return {"frames": len(store), "new_frames": made, "demonstrations": len(jobs),
            "seconds": round(time.perf_counter() - t0, 1), "vocabulary": vocabulary}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cbfocus.sim segframes", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", default="data/demos", help="a data set's demos/ folder (one folder per skill)")
    ap.add_argument("--out", default="data/segframes.zarr")
    ap.add_argument("--per-skill", type=int, default=40, help="demonstrations taken per skill")
    ap.add_argument("--frames", type=int, default=5, help="frames rendered per demonstration")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skills", nargs="+", choices=sorted(SKILL_ENVS), help="default: all 13")
    args = ap.parse_args(argv)
    print(json.dumps(build(args.demos, args.out, args.per_skill, args.frames, args.workers, args.skills)))
    return 0
