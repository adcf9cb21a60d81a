"""Two closed-loop evaluations on the same seeds, compared episode by episode.

    python -m harness.compare results/ results/try-ddim-steps/ddim4 [--min-seed 10010] [--max-seed N] [--out compare.md]

Each folder is a ``python -m harness.evaluate`` output (``episodes.jsonl.gz`` and ``summary.json``;
an older one's ``episodes/*.json`` are read too, see harness.records).
Only the (scene, seed) episodes both hold are compared. Since the two runs share the seeds, each
episode starts from the same scene, and the difference of the two scores seed by seed is far less
noisy than the difference of two independent means. Per scene: both means, their difference and
the fraction of episodes that scored the same. Per group, the means the tables report (the
atomic skills' mean over their scenes, the composition families' mean over theirs, the held-out
scenes apart): the difference of B minus A, its standard error from a paired bootstrap and a 95 %
interval. The bootstrap resamples seeds with replacement, the same draw for both runs; when every
scene of a group has the same seeds, one draw serves all of them (a seed sets up every scene's
layout and the diffusion noise, so the scenes' outcomes are not independent), else each scene
draws its own. ``--min-seed`` / ``--max-seed`` keep a range of seeds: leave out the ones a try
was chosen on, say, so that the comparison rests on seeds that did not pick it. The last line
printed is ``single_diff: <d> se: <s> composition_diff: <d> se: <s>``.

It needs numpy and the harness's own modules, never torch or the simulator: the scenes' kinds come
from the runs' ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from harness import records
from cbfocus.benchmark import HELD_OUT
from harness.evaluate import LOOP_SETTINGS, loop_words

GROUPS = ("single", "composition", "held_out")


def load_run(path: str | Path) -> tuple[dict[tuple[str, int], float], dict[str, str], dict]:
    """(scores by (scene, seed), each scene's group, the run's scene_graph header)."""
    path = Path(path)
    summary = path / "summary.json"
    if not records.exists(path) or not summary.is_file():
        raise ValueError(f"{path} is not an evaluation's folder (it needs {records.COMPACT} and summary.json)")
    doc = json.loads(summary.read_text())
    group = {r["env_id"]: ("held_out" if r["env_id"] in HELD_OUT else
                           "single" if r["kind"] == "training" else "composition") for r in doc.get("scenes", [])}
    scores, rules = {}, {}
    for k, rec in records.load(path).items():
        if "score" in rec:
            scores[k] = float(rec["score"])
            rules[k] = scoring_of(rec)
    return scores, group, {**doc.get("scene_graph", {}), "_rules": rules}


def scoring_of(rec: dict) -> tuple[str, str]:
    """How an episode was scored: its budget rule (a record from before the rule was recorded ran
    under "end") and its sub-skills' budgets ("budgets not recorded" where missing)."""
    budgets = rec.get("budgets")
    return rec.get("on_budget", "end"), ", ".join(f"{k} {v}" for k, v in budgets.items()) if budgets else \
        "budgets not recorded"


def _rule_of(rules: dict, keys: list, side: str) -> str:
    """The one budget rule of a run's compared episodes (refusing a run that mixes rules)."""
    found = {rules[k][0] for k in keys}
    if len(found) > 1:
        raise ValueError(f"run {side} mixes scoring rules over the compared episodes ({sorted(found)}): "
                         "evaluate it again into a fresh folder")
    return f"on_budget {found.pop()}"


def _seed_range(min_seed: int | None, max_seed: int | None) -> str:
    if min_seed is None:
        return "" if max_seed is None else f" up to seed {max_seed}"
    return f" from seed {min_seed} on" if max_seed is None else f" in seeds {min_seed}–{max_seed}"


def compare(a: str | Path, b: str | Path, min_seed: int | None = None, boots: int = 2000, seed: int = 0,
            max_seed: int | None = None) -> dict:
    sa, ga, ha = load_run(a)
    sb, gb, hb = load_run(b)
    keys = sorted(k for k in set(sa) & set(sb)
                  if (min_seed is None or k[1] >= min_seed) and (max_seed is None or k[1] <= max_seed))
    if not keys:
        raise ValueError(f"{a} and {b} share no episode{_seed_range(min_seed, max_seed)}")
    group = {}
    for e in sorted({k[0] for k in keys}):
        kinds = {g[e] for g in (ga, gb) if e in g}
        if not kinds:
            raise ValueError(f"{e}: neither run's summary.json lists this scene, so its kind is unknown")
        if len(kinds) > 1:
            raise ValueError(f"{e}: the runs' summary.json files disagree on its kind ({sorted(kinds)})")
        group[e] = kinds.pop()
    scenes = sorted(group, key=lambda e: (GROUPS.index(group[e]), e))
    seeds_of = {e: [k[1] for k in keys if k[0] == e] for e in scenes}
    diffs = {e: np.array([sb[(e, s)] - sa[(e, s)] for s in seeds_of[e]]) for e in scenes}
    rows = []
    for e in scenes:
        ks = [(e, s) for s in seeds_of[e]]
        rows.append({"env_id": e, "group": group[e], "episodes": len(ks),
                     "a": float(np.mean([sa[k] for k in ks])), "b": float(np.mean([sb[k] for k in ks])),
                     "diff": float(diffs[e].mean()), "same": float(np.mean([sa[k] == sb[k] for k in ks]))})
    rng = np.random.default_rng(seed)
    groups = {}
    for g in GROUPS:
        members = [e for e in scenes if group[e] == g]
        if not members:
            continue
        d = [diffs[e] for e in members]
        shared = all(seeds_of[e] == seeds_of[members[0]] for e in members)
        if shared:    # one draw of seeds for every scene of the group
            n = len(d[0])
            draws = np.array([np.mean([x[i].mean() for x in d]) for i in rng.integers(0, n, (boots, n))])
        else:
            draws = np.array([np.mean([x[rng.integers(0, len(x), len(x))].mean() for x in d]) for _ in range(boots)])
        groups[g] = {"scenes": len(members), "episodes": int(sum(len(x) for x in d)),
                     "bootstrap": "seeds shared by the scenes" if shared else "seeds within each scene",
                     "a": float(np.mean([r["a"] for r in rows if r["env_id"] in members])),
                     "b": float(np.mean([r["b"] for r in rows if r["env_id"] in members])),
                     "diff": float(np.mean([x.mean() for x in d])), "se": float(draws.std()),
                     "ci95": [float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))]}
    rule_a, rule_b = _rule_of(ha["_rules"], keys, "A"), _rule_of(hb["_rules"], keys, "B")
    budgets_differ = sum(ha["_rules"][k] != hb["_rules"][k] for k in keys)
    return {"a": str(a), "b": str(b), "a_sampling": ha.get("sampling"), "b_sampling": hb.get("sampling"),
            "a_scoring": rule_a, "b_scoring": rule_b, "scoring_differs": budgets_differ,
            "a_return_to_start": bool(ha.get("return_to_start")), "b_return_to_start": bool(hb.get("return_to_start")),
            **{f"{side}_{k}": bool(h.get(k)) for side, h in (("a", ha), ("b", hb)) for k in LOOP_SETTINGS},
            "a_checkpoint": ha.get("checkpoint_sha256"), "b_checkpoint": hb.get("checkpoint_sha256"),
            "min_seed": min_seed, "max_seed": max_seed, "seeds": sorted({k[1] for k in keys}), "scenes": rows,
            "groups": groups}


def _returns(c: dict, side: str) -> str:
    return loop_words(lambda k: c.get(f"{side}_{k}"))


def markdown(c: dict) -> str:
    s = c["seeds"]
    lines = [f"# {c['b']} against {c['a']}", "",
             f"{len(s)} distinct seeds from {s[0]} to {s[-1]}, {len(c['scenes'])} scenes, episode by episode: B minus A. "
             f"A: sampling {c['a_sampling']}{_returns(c, 'a')}, weights `{str(c['a_checkpoint'])[:16]}`; "
             f"B: sampling {c['b_sampling']}{_returns(c, 'b')}, weights `{str(c['b_checkpoint'])[:16]}`. "
             "Standard errors from a paired bootstrap over the seeds.", "",
             *([f"**The runs were scored differently** in {c['scoring_differs']} of the compared episodes "
                f"(A: {c['a_scoring']}, B: {c['b_scoring']}, or other step budgets): the difference holds the "
                "scoring's change too.", ""] if c.get("scoring_differs") else []),
             "| group | scenes | episodes | A | B | B − A | s.e. | 95 % interval | bootstrap over |",
             "|---|---|---|---|---|---|---|---|---|"]
    for g, v in c["groups"].items():
        lines.append(f"| {g} | {v['scenes']} | {v['episodes']} | {v['a']:.3f} | {v['b']:.3f} | {v['diff']:+.3f} | "
                     f"{v['se']:.3f} | [{v['ci95'][0]:+.3f}, {v['ci95'][1]:+.3f}] | {v['bootstrap']} |")
    lines += ["", "| scene | group | episodes | A | B | B − A | same score |", "|---|---|---|---|---|---|---|"]
    for r in c["scenes"]:
        lines.append(f"| {r['env_id']} | {r['group']} | {r['episodes']} | {r['a']:.3f} | {r['b']:.3f} | "
                     f"{r['diff']:+.3f} | {r['same']:.2f} |")
    return "\n".join(lines) + "\n"


def last_line(c: dict) -> str:
    return " ".join(f"{g}_diff: {c['groups'][g]['diff']:+.4f} se: {c['groups'][g]['se']:.4f}"
                    for g in ("single", "composition") if g in c["groups"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m harness.compare", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="the reference evaluation's folder")
    ap.add_argument("b", help="the evaluation compared with it")
    ap.add_argument("--min-seed", type=int, help="leave out the seeds below this one")
    ap.add_argument("--max-seed", type=int, help="leave out the seeds above this one")
    ap.add_argument("--boots", type=int, default=2000, help="bootstrap draws")
    ap.add_argument("--out", help="also write the markdown here (a .md path; the .json goes beside it)")
    args = ap.parse_args(argv)
    if args.boots < 1:
        ap.error("--boots must be at least 1")
    if args.out and Path(args.out).suffix != ".md":
        ap.error(f"--out must be a .md path (the .json goes beside it), got {args.out}")
    try:
        c = compare(args.a, args.b, args.min_seed, args.boots, max_seed=args.max_seed)
    except ValueError as exc:
        ap.error(str(exc))
    md = markdown(c)
    if c["scoring_differs"]:
        print(f"warning: the runs were scored differently in {c['scoring_differs']} of the compared episodes "
              f"(A: {c['a_scoring']}, B: {c['b_scoring']}, or other budgets)", file=sys.stderr)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(md)
        out.with_suffix(".json").write_text(json.dumps(c, indent=1))
    print(md)
    print(last_line(c))
    return 0


if __name__ == "__main__":
    sys.exit(main())
