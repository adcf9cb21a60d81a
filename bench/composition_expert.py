"""The composition loop before any policy is trained: every composition scene driven in closed
loop by the library's episode runner (plan from the scene, focus, completion), with the
scripted experts' recorded actions served chunk by chunk in place of a policy (a stand-in).

Prints per scene the mean score (the env's fraction of sub-skills done), the rate at which the
planner's completion verdicts agree with the env's predicates, and seconds per episode; writes
``bench/results/composition_expert.{md,json}``. Last line:
``min_composition_score: <worst scene> verdict_agreement: <over all sub-goals>``. The reference
in the same run is the expert itself (its own success on the same seeds, without the runner).

    python bench/composition_expert.py [--seeds 10] [--first-seed 1000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from cbfocus.config import ReturnToStartConfig
from cbfocus.planner.decompose import RuleBasedDecomposer
from cbfocus.policy.policy import FocusPolicy
from cbfocus.runner import EpisodeRunner, LocalStages
from cbfocus.sim.convert import default_builder
from cbfocus.sim.episodes import ExpertChunks, expert_actions, run_episode
from cbfocus.sim.env import make_env
from cbfocus.sim.registry import COMPOSITIONS

OUT = Path(__file__).parent / "results"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=1000, help="evaluation seeds start here (demonstrations use 0..)")
    ap.add_argument("--scenes", nargs="*", default=list(COMPOSITIONS))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    policy = FocusPolicy.fresh("tiny")   # encodes graphs on the way; its actions are replaced by the expert's
    base = LocalStages(default_builder(policy.cfg.points_per_node), policy)
    rows, episodes = [], []
    for env_id in args.scenes:
        env = make_env(env_id)
        scores, expert, agree, secs = [], [], [], []
        try:
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                actions, ok = expert_actions(env_id, seed)
                t = time.perf_counter()
                # the expert's recorded actions are one unbroken demonstration: no return between its sub-goals
                rec = run_episode(EpisodeRunner(ExpertChunks(base, actions), RuleBasedDecomposer(),
                                                ReturnToStartConfig(enabled=False)), env, seed)
                secs.append(time.perf_counter() - t)
                scores.append(rec["score"])
                expert.append(sum(ok.values()) / len(ok))
                agree += [a["agree"] for a in rec["agreement"]]
                episodes.append({k: rec[k] for k in ("env_id", "seed", "score", "plan", "expected_plan", "planner",
                                                     "agreement", "steps", "requests", "ended")})
                print(json.dumps({k: rec[k] for k in ("env_id", "seed", "score", "steps", "ended")} |
                                 {"agree": [a["agree"] for a in rec["agreement"]]}), flush=True)
        finally:
            env.close()
        rows.append({"scene": env_id, "score": statistics.mean(scores), "expert_score": statistics.mean(expert),
                     "agreement": sum(agree) / len(agree), "sub_goals": len(agree),
                     "s_per_episode": statistics.median(secs), "plans_match": all(
                         e["plan"] == e["expected_plan"] for e in episodes if e["env_id"] == env_id)})
    lines = ["| scene | runner score | expert alone | verdict agreement | plans match | s / episode (median) |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['scene']} | {r['score']:.2f} | {r['expert_score']:.2f} | {r['agreement']:.2f} ({r['sub_goals']}) "
              f"| {r['plans_match']} | {r['s_per_episode']:.1f} |" for r in rows]
    OUT.mkdir(exist_ok=True)
    (OUT / "composition_expert.md").write_text(f"{args.seeds} seeds from {args.first_seed}\n\n" + "\n".join(lines) + "\n")
    (OUT / "composition_expert.json").write_text(json.dumps({"rows": rows, "episodes": episodes}, indent=1))
    print("\n".join(lines))
    total = [a for e in episodes for a in (x["agree"] for x in e["agreement"])]
    print(f"min_composition_score: {min(r['score'] for r in rows):.2f} verdict_agreement: {sum(total) / len(total):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
