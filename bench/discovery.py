"""How often the learned segmenter's scene description gives the planner the scene's own plan.

The planner makes its plan from the first observation: the segmenter lists the objects the camera
shows (its ``discover``), the stack lifts them to nodes with their colours and relations, and the
decomposer turns the instruction and that scene graph into sub-goals. A false object (a yellow
ellipse where none is) or a missed one gives a wrong plan before any skill runs. For every
composition scene (the held-out bricks included) and seed, this resets the scene, describes its
first frame and plans from it, under each discovery rule of a grid (``min_pixels`` x
``min_probability``, :class:`cbfocus.config.DiscoveryRule`), and counts the plans equal to the
scene's own. The reference in the same run is the oracle segmenter (the simulator's ids), whose
plans should all be right.

``--write`` stores the best rule (most right plans; ties to the loosest) in the checkpoint's
``config.json``, where the stack's learned segmenter reads it. Choose it on validation seeds
(the default, 20000 up), never on the test split.

Writes ``<out>.json`` and ``<out>.md`` (default ``bench/results/discovery``). Last line:
``plan_accuracy: <chosen rule> default_rule: <min_pixels 4> oracle: <oracle> ratio: <chosen / oracle>``.

    python bench/discovery.py [--checkpoint checkpoints/segmenter] [--seeds 50] [--write]
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

from cbfocus.config import DiscoveryRule
from cbfocus.graph.builder import FocusError, GraphBuilder, describe
from cbfocus.perception.learned import LearnedSegmenter
from cbfocus.perception.segment import OracleSegmenter, SegmentationError
from cbfocus.planner.decompose import DecompositionError, RuleBasedDecomposer
from cbfocus.planner.skills import SKILLS
from cbfocus.relations.geometric import GeometricRelations
from cbfocus.sim.env import camera_frames, gripper_state
from cbfocus.sim.env import make_env
from cbfocus.sim.registry import COMPOSITIONS

OUT = Path(__file__).parent / "results" / "discovery"
VAL_SEED = 20000
MIN_PIXELS = (4, 16, 32, 64, 128)
MIN_PROBABILITY = (0.0, 0.7, 0.8, 0.9)


def plan_of(builder: GraphBuilder, instruction: str, frames, gripper, tcp) -> list | str:
    """The plan's sub-goals as [skill, objects], or the error the stack would answer instead."""
    try:
        scene = describe(builder, frames, gripper=gripper, tcp_pose=tcp)
        plan = RuleBasedDecomposer().decompose(instruction, scene, image=frames[0].rgb)
    except (DecompositionError, FocusError, SegmentationError) as exc:
        return f"{type(exc).__name__}: {exc}"
    return [[g.skill, [o.name for o in g.objects]] for g in plan.sub_goals]


def expected_plan(u) -> list:
    return [[s, [u.episode_bindings()[s][slot] for slot, _ in SKILLS[s].roles]] for s in u.episode_skills()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/segmenter")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=VAL_SEED, help="validation seeds (20000-) by default")
    ap.add_argument("--scenes", nargs="*", default=list(COMPOSITIONS))
    ap.add_argument("--write", action="store_true", help="store the best rule in the checkpoint's config.json")
    ap.add_argument("--out", default=str(OUT), help="where the results go, without a suffix")
    args = ap.parse_args(argv)
    from tqdm.auto import tqdm

    learned = LearnedSegmenter(args.checkpoint)
    mine = GraphBuilder(learned, GeometricRelations(), points_per_node=100)
    oracle = GraphBuilder(OracleSegmenter(), GeometricRelations(), points_per_node=100)
    rules = [DiscoveryRule(min_pixels=k, min_probability=p) for k, p in itertools.product(MIN_PIXELS, MIN_PROBABILITY)]
    right = {r: 0 for r in rules}
    per_scene: dict[str, dict] = {}
    oracle_right = n = 0
    wrong_examples: dict[DiscoveryRule, list] = {r: [] for r in rules}
    episodes = [(e, s) for e in args.scenes for s in range(args.first_seed, args.first_seed + args.seeds)]
    envs: dict[str, object] = {}
    try:
        for env_id, seed in tqdm(episodes, desc="first frames", dynamic_ncols=True):
            env = envs.get(env_id) or envs.setdefault(env_id, make_env(env_id))
            obs, _ = env.reset(seed=seed)
            u = env.unwrapped
            frames = camera_frames(env, obs)
            gripper, tcp = gripper_state(env)
            want = expected_plan(u)
            n += 1
            ok = plan_of(oracle, u.instruction, frames, gripper, tcp) == want
            oracle_right += ok
            scene = per_scene.setdefault(env_id, {"episodes": 0, "oracle": 0, "rules": {}})
            scene["episodes"] += 1
            scene["oracle"] += ok
            for r in rules:
                learned.discovery = r
                got = plan_of(mine, u.instruction, frames, gripper, tcp)
                hit = got == want
                right[r] += hit
                key = f"{r.min_pixels}/{r.min_probability}"
                scene["rules"][key] = scene["rules"].get(key, 0) + hit
                if not hit and len(wrong_examples[r]) < 3:
                    wrong_examples[r].append({"env_id": env_id, "seed": seed, "plan": got, "expected": want})
    finally:
        for env in envs.values():
            env.close()
    default = DiscoveryRule(min_pixels=4)
    # the most right plans; among equals the loosest rule (fewest pixels, then the lowest probability)
    best = max(rules, key=lambda r: (right[r], -r.min_pixels, -r.min_probability))
    acc = {r: right[r] / n for r in rules}
    result = {"checkpoint": args.checkpoint, "seeds": [args.first_seed, args.first_seed + args.seeds - 1],
              "scenes": args.scenes, "episodes": n, "oracle_plan_accuracy": oracle_right / n,
              "rules": [{**r.model_dump(), "plan_accuracy": acc[r], "wrong_examples": wrong_examples[r]} for r in rules],
              "chosen": best.model_dump(), "chosen_plan_accuracy": acc[best], "default_plan_accuracy": acc[default],
              "per_scene": per_scene}
    dest = Path(args.out)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.with_name(dest.name + ".json").write_text(json.dumps(result, indent=1) + "\n")
    lines = ["# The learned segmenter's scene descriptions: plans equal to the scene's own", "",
             f"`python bench/discovery.py --seeds {args.seeds} --first-seed {args.first_seed}` with `{args.checkpoint}`: "
             f"the first frame of {n} episodes ({len(args.scenes)} composition scenes, seeds {result['seeds'][0]}-"
             f"{result['seeds'][1]}). Oracle segmenter in the same run: {oracle_right / n:.3f}.", "",
             "| min pixels | " + " | ".join(f"mean probability >= {p}" for p in MIN_PROBABILITY) + " |",
             "|---|" + "---|" * len(MIN_PROBABILITY)]
    for k in MIN_PIXELS:
        cells = [f"{acc[DiscoveryRule(min_pixels=k, min_probability=p)]:.3f}" for p in MIN_PROBABILITY]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    key = f"{best.min_pixels}/{best.min_probability}"
    lines += ["", f"- Chosen: at least {best.min_pixels} pixels at a mean probability of at least "
              f"{best.min_probability}: {acc[best]:.3f} (the rule before, 4 pixels: {acc[default]:.3f}).",
              "- Per scene, the chosen rule (oracle): " + ", ".join(
                  f"{e} {v['rules'][key] / v['episodes']:.2f} ({v['oracle'] / v['episodes']:.2f})" for e, v in per_scene.items()),
              ""]
    dest.with_name(dest.name + ".md").write_text("\n".join(lines))
    if args.write:
        cfg_path = Path(args.checkpoint) / "config.json"
        meta = json.loads(cfg_path.read_text())
        meta["discovery"] = best.model_dump()
        meta["discovery_chosen_by"] = (f"bench/discovery.py, seeds {result['seeds'][0]}-{result['seeds'][1]}: "
                                       f"{acc[best]:.3f} of the plans right")
        cfg_path.write_text(json.dumps(meta, indent=1) + "\n")
    print("\n".join(lines))
    ratio = acc[best] / (oracle_right / n) if oracle_right else float("inf")
    print(f"plan_accuracy: {acc[best]:.3f} default_rule: {acc[default]:.3f} oracle: {oracle_right / n:.3f} ratio: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
