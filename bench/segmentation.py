"""Mask IoU of the learned segmenter on frames of the composition scenes, validation seeds.

For each composition scene (the held-out bricks scene included) and seed, the scripted expert
solves the episode; its actions are replayed with the camera on and every ``--every``-th step is
rendered. Each frame asks the segmenters for every object name the scene binds, and each mask is
scored against the simulator's ids (the oracle) where the object shows at least 10 pixels. The
learned segmenter is prompted as the stack prompts it, with the scene's names (``scene``, the
objects the episode's plan names); the ``unprompted`` column lets the whole vocabulary compete.
The vocabulary's names the scene does not hold are asked too, one at a time beside the scene's
names, and a mask of 10 pixels or more for one counts as a false mask. The reference in the same
run is the colour segmenter (HSV thresholds, no model) on the same frames and names.
``--clutter``: 4-6 distractors with every variation on, instead of the scenes' default variation.

Writes ``bench/results/segmentation[-clutter].{md,json}``. Last line:
``median_iou: <learned> color_median_iou: <reference> ratio: <learned / reference>``.

    python bench/segmentation.py [--checkpoint checkpoints/segmenter] [--seeds 5] [--every 40] [--clutter]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from cbfocus.perception.learned import LearnedSegmenter
from cbfocus.perception.segment import ColorSegmenter, OracleSegmenter, SegmentationError, normalize_name
from cbfocus.sim.env import camera_frames
from cbfocus.sim.episodes import expert_actions, step_physics
from cbfocus.sim.env import make_env
from cbfocus.sim.registry import COMPOSITIONS
from cbfocus.sim.tasks.base import SceneVariation

OUT = Path(__file__).parent / "results"
VAL_SEED = 20000


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0


def scene_frames(env_id: str, seed: int, every: int, env_kwargs: dict):
    """The camera frames of every ``every``-th step of the expert's episode, replayed with the camera on."""
    actions, _ = expert_actions(env_id, seed, env_kwargs)
    env = make_env(env_id, env_kwargs)
    try:
        obs, _ = env.reset(seed=seed)
        u = env.unwrapped
        names = sorted({normalize_name(n) for slots in u.episode_bindings().values() for n in slots.values()})
        frames = []
        for t, a in enumerate(actions):
            if t % every == 0:
                frames += camera_frames(env, u.get_obs(u.get_info()))
            step_physics(env, a)
        return names, frames
    finally:
        env.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/segmenter")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=VAL_SEED, help="validation seeds (20000-) by default")
    ap.add_argument("--every", type=int, default=40, help="render every k-th step of the expert's episode")
    ap.add_argument("--scenes", nargs="*", default=list(COMPOSITIONS))
    ap.add_argument("--clutter", action="store_true", help="4-6 distractors and every variation on")
    ap.add_argument("--out", default=None, help="where the results go, without a suffix (.json and .md are "
                    "added); default bench/results/segmentation[-clutter]")
    args = ap.parse_args(argv)
    learned, color, oracle = LearnedSegmenter(args.checkpoint), ColorSegmenter(), OracleSegmenter()
    env_kwargs = {"variation": SceneVariation.clutter().model_dump()} if args.clutter else {}
    scores: dict[str, dict[str, list[float]]] = {"learned": {}, "unprompted": {}, "color": {}}
    per_scene: dict[str, list[float]] = {}
    false_masks = absent = 0
    ms: list[float] = []
    n_frames = 0
    from tqdm.auto import tqdm

    episodes = [(e, s) for e in args.scenes for s in range(args.first_seed, args.first_seed + args.seeds)]
    for env_id, seed in tqdm(episodes, desc="expert episodes", dynamic_ncols=True):
        names, frames = scene_frames(env_id, seed, args.every, env_kwargs)
        others = [n for n in learned.vocabulary if n not in names]
        for f in frames:
            n_frames += 1
            truth = oracle.segment(f.rgb, f.depth, names, f.extras)
            t = time.perf_counter()
            mine = learned.segment(f.rgb, f.depth, names, scene=names)
            ms.append((time.perf_counter() - t) * 1e3)
            whole = learned.segment(f.rgb, f.depth, names)
            for name in names:
                if truth[name].sum() < 10:
                    continue
                scores["learned"].setdefault(name, []).append(iou(mine[name], truth[name]))
                per_scene.setdefault(env_id, []).append(scores["learned"][name][-1])
                scores["unprompted"].setdefault(name, []).append(iou(whole[name], truth[name]))
                try:
                    theirs = color.segment(f.rgb, f.depth, [name])[name]
                except SegmentationError:   # a name without a colour word: no mask
                    theirs = np.zeros_like(truth[name])
                scores["color"].setdefault(name, []).append(iou(theirs, truth[name]))
            for other in others:
                absent += 1
                false_masks += int(learned.segment(f.rgb, f.depth, [other], scene=names)[other].sum() >= 10)
    med = {k: {n: statistics.median(v) for n, v in sorted(d.items())} for k, d in scores.items()}
    overall = {k: statistics.median([x for v in d.values() for x in v]) for k, d in scores.items()}
    seeds = [args.first_seed, args.first_seed + args.seeds - 1]
    result = {"checkpoint": args.checkpoint, "clutter": args.clutter, "seeds": seeds,
              "frames": n_frames, "scored_masks": sum(map(len, scores["learned"].values())),
              "median_iou": overall["learned"], "color_median_iou": overall["color"],
              "unprompted_median_iou": overall["unprompted"],
              "median_iou_per_object": med["learned"], "color_median_iou_per_object": med["color"],
              "unprompted_median_iou_per_object": med["unprompted"],
              "median_iou_per_scene": {k: statistics.median(v) for k, v in per_scene.items()},
              "worst_object": min(med["learned"].items(), key=lambda kv: kv[1]),
              "false_mask_rate": false_masks / absent if absent else 0.0,
              "segment_ms_median": statistics.median(ms) if ms else None}
    dest = Path(args.out) if args.out else OUT / ("segmentation-clutter" if args.clutter else "segmentation")
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.with_name(dest.name + ".json").write_text(json.dumps(result, indent=1) + "\n")
    what = "4-6 distractors, every variation" if args.clutter else "default variation"
    cmd = f"python bench/segmentation.py{' --clutter' if args.clutter else ''} --seeds {args.seeds} --every {args.every}"
    lines = [f"# Learned segmenter on composition frames ({what})", "",
             f"`{cmd}`: {n_frames} frames of {len(args.scenes)} scenes, validation seeds {seeds[0]}-{seeds[1]}, "
             f"{result['scored_masks']} masks scored against the simulator's ids.", "",
             "| object | learned, prompted with the scene (median IoU) | learned, whole vocabulary | colour thresholds |",
             "|---|---|---|---|"]
    lines += [f"| {n} | {v:.3f} | {med['unprompted'][n]:.3f} | {med['color'].get(n, float('nan')):.3f} |"
              for n, v in med["learned"].items()]
    lines += ["", "- Per scene: " + ", ".join(f"{k} {v:.3f}" for k, v in result["median_iou_per_scene"].items()),
              f"- A mask of 10 pixels or more for a name the scene does not hold: {result['false_mask_rate']:.3f} of "
              f"{absent} asks.",
              f"- One camera's masks, all of a scene's names, prompted with them: {result['segment_ms_median']:.2f} ms "
              "median (ONNX Runtime, one thread).", ""]
    dest.with_name(dest.name + ".md").write_text("\n".join(lines))
    print("\n".join(lines))
    ratio = overall["learned"] / overall["color"] if overall["color"] else float("inf")
    print(f"median_iou: {overall['learned']:.3f} color_median_iou: {overall['color']:.3f} ratio: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
