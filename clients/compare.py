"""Two closed-loop evaluations on the same seeds, compared episode by episode.

    python -m clients.compare results/ results/try-ddim-steps/ddim4 [--min-seed 10010] [--out compare.md]

Each folder is a ``python -m clients.evaluate`` output (``episodes/*.json`` and ``summary.json``).
Only the (scene, seed) episodes both hold are compared. Since the two runs share the seeds, each
episode starts from the same scene, and the difference of the two scores seed by seed is far less
noisy than the difference of two independent means. Per scene: both means, their difference and
the fraction of episodes that scored the same. Per group, the means the tables report (the
atomic skills' mean over their scenes, the composition families' mean over theirs, the held-out
scenes apart): the difference of B minus A, its standard error from a paired bootstrap (seeds
resampled with replacement within each scene, the same draw for both runs) and a 95 % interval.
``--min-seed`` leaves out the seeds below it: the ones a try was chosen on, say, so that the
comparison rests on seeds that did not pick it. The last line printed is
``single_diff: <d> se: <s> composition_diff: <d> se: <s>``.

Numpy only, like the rest of the clients: the scenes' kinds come from the runs' ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from clients.evaluate import HELD_OUT

GROUPS = ("single", "composition", "held_out")


def load_run(path: str | Path) -> tuple[dict[tuple[str, int], float], dict[str, str], dict]:
    """(scores by (scene, seed), each scene's group, the run's scene_graph header)."""
    path = Path(path)
    eps, summary = path / "episodes", path / "summary.json"
    if not eps.is_dir() or not summary.is_file():
        raise ValueError(f"{path} is not an evaluation's folder (it needs episodes/ and summary.json)")
    doc = json.loads(summary.read_text())
    group = {r["env_id"]: ("held_out" if r["env_id"] in HELD_OUT else
                           "single" if r["kind"] == "training" else "composition") for r in doc.get("scenes", [])}
    scores = {}
    for f in sorted(eps.glob("*.json")):
        rec = json.loads(f.read_text())
        if "score" in rec:
            scores[(rec["env_id"], int(rec["seed"]))] = float(rec["score"])
    return scores, group, doc.get("scene_graph", {})


def compare(a: str | Path, b: str | Path, min_seed: int | None = None, boots: int = 2000, seed: int = 0) -> dict:
    sa, ga, ha = load_run(a)
    sb, gb, hb = load_run(b)
    keys = sorted(k for k in set(sa) & set(sb) if min_seed is None or k[1] >= min_seed)
    if not keys:
        raise ValueError(f"{a} and {b} share no episode" + (f" from seed {min_seed} on" if min_seed is not None else ""))
    group = {**gb, **ga}
    scenes = sorted({k[0] for k in keys}, key=lambda e: (GROUPS.index(group.get(e, "single")), e))
    diffs = {e: np.array([sb[k] - sa[k] for k in keys if k[0] == e]) for e in scenes}
    rows = []
    for e in scenes:
        ks = [k for k in keys if k[0] == e]
        rows.append({"env_id": e, "group": group.get(e, "single"), "episodes": len(ks),
                     "a": float(np.mean([sa[k] for k in ks])), "b": float(np.mean([sb[k] for k in ks])),
                     "diff": float(diffs[e].mean()), "same": float(np.mean([sa[k] == sb[k] for k in ks]))})
    rng = np.random.default_rng(seed)
    groups = {}
    for g in GROUPS:
        members = [e for e in scenes if group.get(e, "single") == g]
        if not members:
            continue
        d = [diffs[e] for e in members]
        draws = np.array([np.mean([x[rng.integers(0, len(x), len(x))].mean() for x in d]) for _ in range(boots)])
        groups[g] = {"scenes": len(members), "episodes": int(sum(len(x) for x in d)),
                     "a": float(np.mean([r["a"] for r in rows if r["env_id"] in members])),
                     "b": float(np.mean([r["b"] for r in rows if r["env_id"] in members])),
                     "diff": float(np.mean([x.mean() for x in d])), "se": float(draws.std()),
                     "ci95": [float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))]}
    return {"a": str(a), "b": str(b), "a_sampling": ha.get("sampling"), "b_sampling": hb.get("sampling"),
            "a_checkpoint": ha.get("checkpoint_sha256"), "b_checkpoint": hb.get("checkpoint_sha256"),
            "min_seed": min_seed, "seeds": sorted({k[1] for k in keys}), "scenes": rows, "groups": groups}


def markdown(c: dict) -> str:
    s = c["seeds"]
    lines = [f"# {c['b']} against {c['a']}", "",
             f"{len(s)} seeds ({s[0]}–{s[-1]}) of {len(c['scenes'])} scenes, episode by episode: B minus A. "
             f"A: sampling {c['a_sampling']}, weights `{str(c['a_checkpoint'])[:16]}`; "
             f"B: sampling {c['b_sampling']}, weights `{str(c['b_checkpoint'])[:16]}`. "
             "Standard errors from a paired bootstrap over the seeds of each scene.", "",
             "| group | scenes | episodes | A | B | B − A | s.e. | 95 % interval |", "|---|---|---|---|---|---|---|---|"]
    for g, v in c["groups"].items():
        lines.append(f"| {g} | {v['scenes']} | {v['episodes']} | {v['a']:.3f} | {v['b']:.3f} | {v['diff']:+.3f} | "
                     f"{v['se']:.3f} | [{v['ci95'][0]:+.3f}, {v['ci95'][1]:+.3f}] |")
    lines += ["", "| scene | group | episodes | A | B | B − A | same score |", "|---|---|---|---|---|---|---|"]
    for r in c["scenes"]:
        lines.append(f"| {r['env_id']} | {r['group']} | {r['episodes']} | {r['a']:.2f} | {r['b']:.2f} | "
                     f"{r['diff']:+.2f} | {r['same']:.2f} |")
    return "\n".join(lines) + "\n"


def last_line(c: dict) -> str:
    return " ".join(f"{g}_diff: {c['groups'][g]['diff']:+.4f} se: {c['groups'][g]['se']:.4f}"
                    for g in ("single", "composition") if g in c["groups"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m clients.compare", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="the reference evaluation's folder")
    ap.add_argument("b", help="the evaluation compared with it")
    ap.add_argument("--min-seed", type=int, help="leave out the seeds below this one")
    ap.add_argument("--boots", type=int, default=2000, help="bootstrap draws")
    ap.add_argument("--out", help="also write the markdown (and a .json beside it) here")
    args = ap.parse_args(argv)
    if args.boots < 1:
        ap.error("--boots must be at least 1")
    try:
        c = compare(args.a, args.b, args.min_seed, args.boots)
    except ValueError as exc:
        ap.error(str(exc))
    md = markdown(c)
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
