"""The benchmark's command line.

    python -m cbfocus.sim setup                                 unpack SAPIEN's CPU Vulkan driver (once)
    python -m cbfocus.sim list                                  families, skills, scenes
    python -m cbfocus.sim render CBF-SortByColor-v1 [--skill S] [--seed 0] [--plain] [--out x.png]
    python -m cbfocus.sim dataset [--out data] [-n 100] [--workers 2] [--frame-stride 4]   all 13 skills -> data/skills.zarr
    python -m cbfocus.sim demos --skill put_into_bin -n 100 --workers 2 --out demos/
    python -m cbfocus.sim corrections --skill stack_cube -n 30 --checkpoint CKPT --out data/corrections
    python -m cbfocus.sim segframes [--demos data/demos] [--out data/segframes.zarr] [--per-skill 40] [--frames 5]
    python -m cbfocus.sim convert demos/ --skill put_into_bin --out data/put_into_bin.zarr [--workers 2] [--frame-stride 4]
    python -m cbfocus.sim lengths [--demos data/demos] [--out bench/results/expert_lengths.json]
    python -m cbfocus.sim replay demos/CBF-PutIntoBin-v1.put_into_bin.w0.<run>.h5 [--episode 0] [--out x.mp4]

Every command runs the setup step first: scripts/setup_vulkan.sh (apt-get), only while
$CBF_CACHE/vulkan holds no driver and VK_ICD_FILENAMES is unset. Importing the scenes never does.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def _sim_setup() -> int:
    """The explicit setup step; 0 when SAPIEN has a Vulkan driver to use."""
    from cbfocus.sim.setup import SCRIPT, lavapipe_icd, setup

    if not os.environ.get("VK_ICD_FILENAMES") and not lavapipe_icd().is_file():
        print(f"unpacking the CPU Vulkan driver into {lavapipe_icd().parent} ({SCRIPT.name}, apt-get) ...",
              file=sys.stderr)
    try:
        setup()
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


def _setup(args) -> int:
    print(f"VK_ICD_FILENAMES={os.environ['VK_ICD_FILENAMES']}")
    return 0


def _list(args) -> int:
    from cbfocus.benchmark import FAMILIES
    from cbfocus.planner.skills import SKILLS
    from cbfocus.sim.registry import COMPOSITIONS, TRAINING, env_class

    for fam in FAMILIES:
        print(f"{fam}:")
        for name, s in SKILLS.items():
            if s.family == fam:
                env = TRAINING.get(name, "(no scene yet)")
                print(f"  skill {name:28s} {env:30s} budget {s.step_budget:3d}  \"{s.description}\"")
        for env_id, f in COMPOSITIONS.items():
            if f == fam:
                cls = env_class(env_id)
                print(f"  composition {env_id:30s} sub-skills {', '.join(cls.skills)}")
    return 0


def _render(args) -> int:
    from cbfocus.sim.pictures import scene_picture

    out = Path(args.out or f"{args.env_id}_{args.skill or 'first'}_{args.seed}.png")
    try:
        png = scene_picture(args.env_id, args.skill, args.seed, {} if args.plain else None)
    except ValueError as exc:   # the scene holds no such skill
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out.write_bytes(png)
    print(out)
    return 0


def _convert(args) -> int:
    from cbfocus.sim.convert import convert_demos

    try:
        stats = convert_demos(args.demo_dir, args.out, args.skill, args.points, limit=args.limit, workers=args.workers,
                              frame_stride=args.frame_stride, segmenter_checkpoint=args.segmenter_checkpoint,
                              observation=args.observation)
    except ValueError as exc:   # another segmenter's or observation's store, a missing checkpoint
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(stats))
    return 0 if stats["episodes_in_store"] > 0 else 1


def _dataset(args) -> int:
    from cbfocus.sim.dataset import build_dataset

    try:
        m = build_dataset(args.out, args.n, args.workers, args.frame_stride, args.points, args.skills,
                          composition_layouts=args.composition_layouts, segmenter_checkpoint=args.segmenter_checkpoint,
                          observation=args.observation)
    except (ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({k: m[k] for k in ("store", "episodes", "frames", "frame_stride", "points_per_node")}))
    return 0


def _lengths(args) -> int:
    """The experts' demonstration lengths per skill beside the step budgets they set."""
    from cbfocus.planner.skills import SKILLS, budget_from_length
    from cbfocus.sim.demos import recorded_lengths
    from cbfocus.sim.registry import TRAINING

    import numpy as np

    rows = {}
    for skill in TRAINING:
        steps = list(recorded_lengths(Path(args.demos) / skill, skill).values())
        if not steps:
            print(f"error: no demonstrations of {skill} in {args.demos}/{skill} (python -m cbfocus.sim dataset)",
                  file=sys.stderr)
            return 1
        q = np.percentile(steps, [50, 95])
        rows[skill] = {"demonstrations": len(steps), "median": float(q[0]), "p95": float(q[1]), "max": max(steps),
                       "budget": SKILLS[skill].step_budget, "budget_from_median": budget_from_length(float(q[0]))}
    print("| skill | demonstrations | median steps | 95th percentile | max | budget | budget / median |")
    print("|---|---|---|---|---|---|---|")
    for skill, r in rows.items():
        print(f"| {skill} | {r['demonstrations']} | {r['median']:.0f} | {r['p95']:.0f} | {r['max']} | {r['budget']} | "
              f"{r['budget'] / r['median']:.2f} |")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    stale = [s for s, r in rows.items() if r["budget"] != r["budget_from_median"]]
    print(f"budgets_off_rule: {len(stale)}" + (f" ({', '.join(stale)})" if stale else ""))
    return 0


def _replay(args) -> int:
    from cbfocus.sim.pictures import replay_video

    out = args.out or str(Path(args.h5).with_suffix("")) + f".ep{args.episode}.mp4"
    print(json.dumps(replay_video(args.h5, out, args.episode)))
    return 0


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


OBSERVATION_HELP = ("the frames' observation: focused scene graphs, or the whole scene's points in the workspace "
                    "box with no segmentation (a dp3 policy's; --points sets their count, 512 say)")
SEGMENTER_HELP = ("segment the frames with this learned segmenter checkpoint (e.g. checkpoints/segmenter), as "
                  "CBF_SEGMENTER=learned serves, instead of the simulator's ids (default: the oracle)")


def main(argv=None) -> int:
    from cbfocus.planner.skills import SKILLS
    from cbfocus.sim.registry import TRAINING, scenes

    ap = argparse.ArgumentParser(prog="python -m cbfocus.sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="verb", required=True)
    sub.add_parser("setup", help="unpack SAPIEN's CPU Vulkan driver (Mesa lavapipe, apt-get) unless it is there")
    sub.add_parser("list", help="families, atomic skills and scenes")
    r = sub.add_parser("render", help="a scene picture with a skill's scene-graph overlay")
    r.add_argument("env_id", choices=[e for e, _, _ in scenes()], metavar="ENV_ID")
    r.add_argument("--skill", choices=sorted(SKILLS))
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--plain", action="store_true", help="no distractors or other variation")
    r.add_argument("--out")
    sub.add_parser("demos", help="generate expert demonstrations (see its --help)", add_help=False)
    sub.add_parser("corrections", help="the policy drives, the expert takes over: correction episodes (see its --help)",
                   add_help=False)
    sub.add_parser("segframes", help="labelled camera frames for the learned segmenter (see its --help)",
                   add_help=False)
    c = sub.add_parser("convert", help="demonstrations -> scene-graph episode store (zarr)")
    c.add_argument("demo_dir")
    c.add_argument("--skill", required=True, choices=sorted(TRAINING))
    c.add_argument("--out", required=True)
    c.add_argument("--points", type=int, default=100, help="points per node")
    c.add_argument("--limit", type=int, help="at most this many episodes in the store")
    c.add_argument("--workers", type=int, default=2, help="render processes")
    c.add_argument("--frame-stride", type=_positive, default=1, help="render every k-th step")
    c.add_argument("--segmenter-checkpoint", help=SEGMENTER_HELP)
    c.add_argument("--observation", choices=["graph", "points"], default="graph", help=OBSERVATION_HELP)
    d = sub.add_parser("dataset", help="demonstrations of every atomic skill -> one episode store (resumable)")
    d.add_argument("--out", default="data")
    d.add_argument("-n", type=int, default=100, help="demonstrations per skill")
    d.add_argument("--workers", type=int, default=2)
    d.add_argument("--frame-stride", type=_positive, default=4, help="render every k-th step (a divisor of obs_stride)")
    d.add_argument("--points", type=int, default=100, help="points per node")
    d.add_argument("--skills", nargs="+", choices=sorted(TRAINING), help="default: all 13")
    d.add_argument("--composition-layouts", type=int, default=0, metavar="N",
                   help="also N demonstrations of each tool skill in the composition layout (its cube where "
                        "the composition scene puts it; seeds from 30000), into the same store")
    d.add_argument("--segmenter-checkpoint", help=SEGMENTER_HELP)
    d.add_argument("--observation", choices=["graph", "points"], default="graph", help=OBSERVATION_HELP)
    le = sub.add_parser("lengths", help="the experts' demonstration lengths per skill beside the step budgets")
    le.add_argument("--demos", default="data/demos", help="a data set's demos/ folder (one folder per skill)")
    le.add_argument("--out", help="also write the table as JSON here")
    p = sub.add_parser("replay", help="replay a demonstration to mp4")
    p.add_argument("h5")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--out")
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["demos"], ["corrections"], ["segframes"]):
        if argv[0] == "demos":
            from cbfocus.sim.demos import main as verb_main
        elif argv[0] == "corrections":
            from cbfocus.sim.corrections import main as verb_main
        else:
            from cbfocus.sim.segframes import main as verb_main

        if not {"-h", "--help"} & set(argv):
            if rc := _sim_setup():
                return rc
        return verb_main(argv[1:])
    args = ap.parse_args(argv)
    if rc := _sim_setup():
        return rc
    return {"setup": _setup, "list": _list, "render": _render, "convert": _convert, "dataset": _dataset,
            "lengths": _lengths, "replay": _replay}[args.verb](args)


if __name__ == "__main__":
    raise SystemExit(main())
