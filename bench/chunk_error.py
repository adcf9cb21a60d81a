"""Fit or generalisation? A policy's chunk error on demonstrations it trained on against fresh ones.

    python bench/chunk_error.py --checkpoint checkpoints/cbf-cpu-13skills [--demos data/demos] [-n 10] \
        [--fresh-seed 5000] [--work data/chunk-error]

Per atomic skill: the first ``n`` training demonstrations (``--demos``, the data set's own) and
``n`` fresh ones made now from seed ``--fresh-seed`` up (the same scripted expert in the same
plain training scene, new seeds: beyond the demonstrations' and apart from the evaluation
ranges), both converted through the same focus path as the data set
(:func:`cbfocus.sim.convert.convert_demos`, every 4th step). On each, the policy samples the
chunk of every 2nd training sequence with the history it would see at ``/act``
(:func:`cbfocus.training.evaluate.chunk_error`), and the mean squared error to the demonstrated
chunk over its executed part is taken in the policy's normalized action units.

Reading it: a fresh error far above the training one means the demonstrations do not cover the
scenes the policy meets (more or more varied data, corrections); equal errors mean fit and
precision limit it (the training recipe, the action representation). Writes
``bench/results/chunk_error.{md,json}``; the last line is ``fresh_over_train: <median ratio over
skills>``, the reference being the training demonstrations' error measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/cbf-cpu-13skills")
    ap.add_argument("--demos", default="data/demos", help="the data set's demonstrations (one folder per skill)")
    ap.add_argument("-n", type=int, default=10, help="demonstrations per skill, each side")
    ap.add_argument("--fresh-seed", type=int, default=5000)
    ap.add_argument("--work", default="data/chunk-error", help="the fresh demonstrations and both stores")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skills", nargs="+", help="default: all 13")
    ap.add_argument("--out", default=str(RESULTS / "chunk_error"))
    args = ap.parse_args(argv)

    import torch

    import cbfocus.sim.tasks  # noqa: F401  (registers the scenes, points Vulkan at lavapipe)
    from cbfocus.policy.policy import FocusPolicy
    from cbfocus.sim.convert import convert_demos
    from cbfocus.sim.demos import generate, recorded_seeds
    from cbfocus.sim.registry import TRAINING
    from cbfocus.training.dataset import EpisodeStore
    from cbfocus.training.evaluate import chunk_error

    torch.set_num_threads(max(1, args.workers))
    policy = FocusPolicy.from_checkpoint(args.checkpoint, backend="torch")
    points = policy.cfg.points_per_node
    work = Path(args.work)
    skills = args.skills or list(TRAINING)
    observation = policy.info().observation   # a points policy (DP3) is scored on the points it is served
    for skill in skills:
        train_dir = Path(args.demos) / skill
        if len(recorded_seeds(train_dir, skill)) < args.n:
            print(f"error: fewer than {args.n} demonstrations of {skill} in {train_dir} (make dataset)", file=sys.stderr)
            return 1
        fresh_dir = work / "fresh-demos" / skill
        if generate(skill, fresh_dir, args.n, workers=args.workers, first_seed=args.fresh_seed) < args.n:
            print(f"error: the expert made fewer than {args.n} fresh demonstrations of {skill}", file=sys.stderr)
            return 1
        for src, store in ((train_dir, work / "train.zarr"), (fresh_dir, work / "fresh.zarr")):
            convert_demos(src, store, skill, points, workers=args.workers, frame_stride=4, max_episodes=args.n,
                          observation=observation)
    rows = {}
    stores = {name: EpisodeStore(work / f"{name}.zarr") for name in ("train", "fresh")}
    for skill in skills:
        row = {}
        for name, store in stores.items():
            eps = [i for i, e in enumerate(store.episodes) if e["skill"] == skill][:args.n]
            seeds = sorted(int(store.episodes[i]["seed"]) for i in eps)
            err = chunk_error(policy, store, eps, stride=2)
            row[name] = {"executed_mse": err.executed_mse, "horizon_mse": err.horizon_mse, "chunks": err.chunks,
                         "seeds": seeds}
        row["ratio"] = row["fresh"]["executed_mse"] / max(row["train"]["executed_mse"], 1e-12)
        rows[skill] = row
        print(f"{skill}: train {row['train']['executed_mse']:.5f} fresh {row['fresh']['executed_mse']:.5f} "
              f"ratio {row['ratio']:.2f}", flush=True)
    overlap = {s for s in skills for x in rows[s]["fresh"]["seeds"] if x in set(rows[s]["train"]["seeds"])}
    if overlap:
        print(f"error: fresh seeds overlap the training ones for {sorted(overlap)}", file=sys.stderr)
        return 1
    ratio = statistics.median(r["ratio"] for r in rows.values())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"checkpoint": args.checkpoint, "checkpoint_id": policy.checkpoint_id, "n": args.n,
           "fresh_seed": args.fresh_seed, "skills": rows, "fresh_over_train_median": ratio}
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [f"# Chunk error on training and fresh demonstrations ({policy.checkpoint_id})", "",
             f"{args.n} demonstrations per skill each side; fresh seeds from {args.fresh_seed}; every 2nd training "
             "sequence; mean squared error over the executed part of the chunk, normalized action units.", "",
             "| skill | training demonstrations | fresh demonstrations | fresh / training |", "|---|---|---|---|"]
    lines += [f"| {s} | {r['train']['executed_mse']:.5f} | {r['fresh']['executed_mse']:.5f} | {r['ratio']:.2f} |"
              for s, r in rows.items()]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"fresh_over_train: {ratio:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
