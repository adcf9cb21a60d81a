"""Closed-loop evaluation over HTTP: N seeds of benchmark scenes against the planner's ``/act``,
through the simulated robot client, as a real robot would drive the stack.

    python -m harness.evaluate --url http://127.0.0.1:8000 --suite table --seeds 50 --workers 2 --out results/
    python -m harness.evaluate --scenes CBF-CubeOutAndIn-v1 --seeds 10 --video 2 --out outputs/eval

Suites: ``table`` (every atomic skill in its training scene, then every composition scene, held-out
bricks included), ``single``, ``composition``, or ``--scenes`` by id. Seeds come from a split:
``--split val`` (20000 up, the default) is where every try is chosen, ``--split test`` (10000 up)
scores a shipped checkpoint once for its table; both lie apart from the demonstrations' (which
count from 0). The seeds are checked against the demonstrations' manifest (``--dataset``, a data
set's ``dataset.json``, and the checkpoint's own copy): an overlap is refused, and so is an
evaluation with no manifest at all unless ``--no-seed-check``. ``--on-budget``: what a spent
sub-skill budget does, ``next`` (the paper's scoring: the next sub-skill gets its budget, the
episode ends after the last) or ``end`` (the rule before: the episode ends there). Episodes run in ``--workers`` processes,
each with its own client and scene. Per episode one JSON line in ``<out>/episodes.jsonl.gz``
(harness.records: appended to ``<out>/episodes.jsonl`` as each episode ends, compacted at the end
of the run), with the served checkpoint's id, sampling, text conditioning and whether the arm
returned to its start pose between sub-goals (the planner's ``/metadata``); an interrupted run
resumes, losing at most the episode being written and skipping the episodes already there of the
same checkpoint, sampling, conditioning, return, step limit (the episode's, as the scene sets it
now), budget rule, sub-skill budgets and segmenter whose noise was seeded as now.
Every chunk's diffusion noise is seeded from the episode's seed, so an episode replays exactly on
the same machine. An episode the stack could not serve (it was down, refused the client, or a
worker died) is not recorded, and the command exits 1 after the others. Then ``<out>/results.md``
(scores per scene and per sub-skill, the env's predicates), ``<out>/table.json`` (per family, the paper's
shape), ``<out>/scores.png``, and ``--video K`` mp4s (the first K seeds of each scene) with the
current sub-goal drawn in. The score of an episode is the paper's: the fraction of its sub-skills
whose predicate holds at the end, under the step budgets. Every summary names its split and rule.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from cbfocus.benchmark import HELD_OUT, PAPER_COMPOSITION as PAPER, VARIATIONS
from harness import records as episode_records

EVAL_SEED_BASE = 10_000   # the test split
# where each split's seeds start: tries are chosen on "val"; a shipped checkpoint is scored once on "test"
SPLITS = {"val": 20_000, "test": EVAL_SEED_BASE}
# what a spent sub-skill budget does (the scenes' on_budget, cbfocus.sim.tasks.base): "next", the paper's
# scoring, goes on to the next sub-skill; "end", the rule before, ends the episode
BUDGET_RULES = {"next": "a spent budget moves on to the next sub-skill",
                "end": "a spent budget ends the episode"}
# a checkpoint folder's manifest of the data set it was trained on (cbfocus.training.release)
CHECKPOINT_DATASET = "dataset.json"
DEFAULT_DATASET = "data/dataset.json"   # make dataset's manifest
# the planner's loop settings besides the return to the start pose, as /metadata names them (an
# episode is recorded with those that were on), with the words summaries use for them
LOOP_SETTINGS = {"release_after_failure": ", the hand opened on the way back after a failed one",
                 "retry_failed": ", each failed sub-goal tried once more after the plan's last (not the paper's scoring)"}


def same_loop(record: dict, loop: dict[str, bool]) -> bool:
    """Whether a recorded episode ran under the loop settings ``loop`` (those of
    :data:`LOOP_SETTINGS`; a record without one ran without it), or under others that could not have
    changed it: the hand opened on the way back after a failed sub-goal acts only where another
    sub-goal follows, so an episode of one sub-goal without retries ran the same with it or without."""
    retries = bool(record.get("retry_failed")) or bool(loop.get("retry_failed"))
    alone = len(record.get("plan") or record.get("sub_skills") or ()) < 2 and not retries
    return all(bool(record.get(k)) == bool(loop.get(k)) or (k == "release_after_failure" and alone)
               for k in LOOP_SETTINGS)


def loop_words(setting) -> str:
    """The loop's settings in the words summaries use: ``setting(name)`` is true for each that was
    on (``return_to_start`` and those of :data:`LOOP_SETTINGS`)."""
    words = {"return_to_start": ", the arm back to its start pose between sub-goals", **LOOP_SETTINGS}
    return "".join(w for k, w in words.items() if setting(k))


def suite(name: str) -> list[tuple[str, str, str]]:
    """(env id, kind, family key) of a suite's scenes."""
    from cbfocus.sim.registry import scenes

    rows = scenes()
    if name == "single":
        return [r for r in rows if r[1] == "training"]
    if name == "composition":
        return [r for r in rows if r[1] == "composition"]
    if name == "table":
        return rows
    raise ValueError(f"unknown suite {name!r}")


def eval_seeds(n: int, base: int = EVAL_SEED_BASE) -> list[int]:
    return list(range(base, base + n))


def split_of(seeds: list[int]) -> str:
    """The split the seeds lie in ("val", "test"), or "custom"."""
    for name, base in SPLITS.items():
        if seeds and base <= min(seeds) and max(seeds) < base + SPLITS_SPAN:
            return name
    return "custom"


SPLITS_SPAN = 10_000   # a split's seeds: base .. base + 9,999


def seed_manifests(dataset: str | Path | None, checkpoint: str | Path | None) -> list[Path]:
    """The demonstrations' manifests there are to check against: ``dataset`` (a data set's
    ``dataset.json``) and the checkpoint's own copy, where they exist."""
    found = [Path(dataset)] if dataset and Path(dataset).is_file() else []
    if checkpoint and (Path(checkpoint) / CHECKPOINT_DATASET).is_file():
        found.append(Path(checkpoint) / CHECKPOINT_DATASET)
    return found


def check_disjoint(seeds: list[int], manifests: list[str | Path] | str | Path | None) -> None:
    """Refuse seeds a demonstration used, and refuse to judge without knowing them: at least one
    manifest must be given (``--no-seed-check`` skips the check instead)."""
    if isinstance(manifests, (str, Path)):
        manifests = [manifests]
    manifests = [Path(m) for m in manifests or []]
    missing = [str(m) for m in manifests if not m.is_file()]
    if not manifests or missing:
        where = ", ".join(missing) or "none given"
        raise ValueError(f"no demonstrations' manifest to check the evaluation seeds against ({where}): give a "
                         "data set's dataset.json with --dataset or a checkpoint that holds one (--checkpoint), "
                         "or --no-seed-check")
    for manifest in manifests:
        used = {s for v in json.loads(manifest.read_text())["seeds"].values() for s in v}
        clash = sorted(used & set(seeds))
        if clash:
            raise ValueError(f"evaluation seeds {clash[:5]}... were used for demonstrations in {manifest}")


# ---- workers --------------------------------------------------------------------------------

_CLIENT: dict[str, Any] = {}


def _die_with_parent(parent_pid: int) -> None:
    """Ask the kernel to end this process when the evaluation that started it ends, even when that
    is killed hard (``PR_SET_PDEATHSIG``, Linux only): otherwise a worker runs its episode to the
    end against a stack that is gone."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)   # 1: PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:   # it died before the call took effect
        os._exit(1)


def _init_worker(url: str, token: str | None, threads: int, verbose: bool = False, parent_pid: int | None = None) -> None:
    import torch

    from clients.client import FocusClient

    if parent_pid is not None:
        _die_with_parent(parent_pid)

    torch.set_num_threads(threads)
    _CLIENT["c"] = FocusClient(url, token, timeout=300)
    _CLIENT["verbose"] = verbose


def _episode(job: tuple[str, int, str | None, int | None, str | None, str | None, str | None, int | None, bool,
                        str, str]) -> dict:
    """Run one episode in a worker; its record goes back to the parent, the one writer of the run's records."""
    import httpx

    from clients.client import FocusClientError
    from harness.sim import run_episode

    env_id, seed, video, max_steps, checkpoint_id, sampling, conditioning, execute, returns, on_budget, segmenter, \
        variation, loop = job
    env_kwargs = {"on_budget": on_budget}
    if variation != "scene":
        from cbfocus.sim.tasks.base import SceneVariation

        env_kwargs["variation"] = SceneVariation.named(variation).model_dump()
    t0 = time.perf_counter()

    def say(text: str) -> None:
        print(f"{env_id} seed {seed} | {text}", flush=True)

    if _CLIENT.get("verbose"):
        say("started")
    try:
        rec = run_episode(_CLIENT["c"], env_id, seed, max_steps, video=video, env_kwargs=env_kwargs,
                          on_event=say if _CLIENT.get("verbose") else None, sample_seed=seed, execute=execute)
    except (FocusClientError, httpx.HTTPError) as exc:   # the stack could not serve: not the episode's outcome
        return {"env_id": env_id, "seed": seed, "unserved": f"{type(exc).__name__}: {exc}"}
    rec["wall_s"] = round(time.perf_counter() - t0, 2)
    rec["checkpoint_id"], rec["sampling"], rec["max_steps"] = checkpoint_id, sampling, max_steps
    rec["conditioning"], rec["sample_seed"], rec["return_to_start"] = conditioning, seed, returns
    rec["segmenter"], rec["variation"] = segmenter, variation
    rec.update({k: True for k, on in loop.items() if on})   # absent in a record without the setting (or before it)
    if _CLIENT.get("verbose"):
        say(f"score {rec['score']:.2f} ({rec.get('ended', rec.get('error'))}), sub-skills {rec['sub_skills']}, "
            f"{rec.get('steps', 0)} steps in {rec['wall_s']:.0f} s")
    return rec


def current_budgets(record: dict) -> dict[str, int]:
    """The step budgets the sub-skills of a recorded episode have now (an episode recorded under
    other budgets is run again)."""
    from cbfocus.planner.skills import SKILLS

    return {s: SKILLS[s].step_budget for s in record.get("sub_skills", {}) if s in SKILLS}


def current_limit(record: dict, max_steps: int | None) -> int:
    """The step limit a recorded episode would run under now: ``max_steps``, else its scene's
    limit for the sub-skills it drew (an episode recorded under another limit is run again)."""
    from cbfocus.sim.tasks.base import episode_limit

    return max_steps or episode_limit(list(record.get("sub_skills", {})))


def run(url: str, scenes: list[tuple[str, str, str]], seeds: list[int], out: str | Path, workers: int = 2,
        videos: int = 0, token: str | None = None, threads: int = 1, progress: bool = True,
        max_steps: int | None = None, verbose: bool = False,
        checkpoint_id: str | None = None, sampling: str | None = None,
        conditioning: str | None = None, execute: int | None = None,
        return_to_start: bool = False, on_budget: str = "next",
        segmenter: str = "oracle", variation: str = "scene",
        loop: dict[str, bool] | None = None) -> tuple[list[dict], int, list[dict]]:
    """Every (scene, seed) episode not yet under ``out`` for this checkpoint, sampling (the
    executed actions a chunk included), text conditioning, return between sub-goals, step limit,
    budget rule, sub-skill budgets, segmenter (a record without one used the oracle), the loop's
    other settings (``loop``, of :data:`LOOP_SETTINGS`, as :func:`same_loop` compares them) and scene
    variation (``scene``: each scene's own; ``plain``; ``clutter``, 4-6 distractors); returns the
    records of these scenes and seeds, how many ran now, and the unserved ones."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    from tqdm.auto import tqdm

    out, loop = Path(out), loop or {}
    jobs, records, unserved = [], [], []
    have = episode_records.load(out)   # the .gz, the journal of a run cut short, or an older episodes/ folder
    for env_id, _, _ in scenes:
        for i, seed in enumerate(seeds):
            old = have.get((env_id, seed))
            if old and (old.get("checkpoint_id"), old.get("sampling"), old.get("conditioning"), old.get("max_steps"),
                        old.get("sample_seed"), old.get("return_to_start", False), old.get("on_budget", "end")) \
                    == (checkpoint_id, sampling, conditioning, max_steps, seed, return_to_start, on_budget) \
                    and old.get("budgets") == current_budgets(old) and old.get("segmenter", "oracle") == segmenter \
                    and old.get("episode_limit") == current_limit(old, max_steps) \
                    and old.get("variation", "scene") == variation \
                    and same_loop(old, loop):
                records.append(old)
            else:
                jobs.append((env_id, seed, str(out / "videos") if i < videos else None, max_steps,
                             checkpoint_id, sampling, conditioning, execute, return_to_start, on_budget, segmenter,
                             variation, loop))
    bar = tqdm(total=len(jobs) + len(records), initial=len(records), desc="episodes", disable=not progress,
               dynamic_ncols=True)
    scores: list[float] = [r["score"] for r in records]
    if jobs:
        # a worker that dies (a simulator crash, the OOM killer) breaks the pool: its episodes are
        # reported unserved instead of waited for
        with ProcessPoolExecutor(max(1, workers), mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                 initargs=(url, token, threads, verbose, os.getpid())) as pool:
            futures = {pool.submit(_episode, j): j for j in jobs}
            for fut in as_completed(futures):
                try:
                    rec = fut.result()
                except BrokenProcessPool as exc:
                    j = futures[fut]
                    rec = {"env_id": j[0], "seed": j[1], "unserved": f"worker died: {exc}"}
                if "unserved" in rec:
                    unserved.append(rec)
                    bar.write(f"unserved: {rec['env_id']} seed {rec['seed']}: {rec['unserved']}")
                else:
                    episode_records.append(out, rec)   # on disk before the next one: a run killed loses none
                    records.append(rec)
                    scores.append(rec["score"])
                    bar.set_postfix(mean=f"{statistics.mean(scores):.2f}", last=f"{rec['env_id'][4:-3]}:{rec['score']:.2f}")
                bar.update(1)
    bar.close()
    # the journal (or an older episodes/ folder) into episodes.jsonl.gz; a run cut short leaves its
    # journal, which the next one reads
    episode_records.compact(out)
    return records, len(jobs) - len(unserved), unserved


# ---- summaries ------------------------------------------------------------------------------

def summarize(records: list[dict], scenes: list[tuple[str, str, str]], checkpoint_sha: str | None,
              seeds: list[int], wall_s: float | None = None, ran: int | None = None,
              sampling: str | None = None, conditioning: str | None = None,
              return_to_start: bool | None = None, on_budget: str = "next", segmenter: str | None = None,
              variation: str | None = None) -> dict:
    """Per scene and per family; ``ran`` episodes took ``wall_s`` (the episodes per hour). The
    summary names the split its seeds lie in, the scoring (the budget rule) and the segmenter
    (None: the one the records name, the oracle for records that name none)."""
    if segmenter is None:
        segmenter = ", ".join(sorted({r.get("segmenter", "oracle") for r in records})) or "oracle"
    if variation is None:
        variation = ", ".join(sorted({r.get("variation", "scene") for r in records})) or "scene"
    by_scene: dict[str, list[dict]] = {}
    for r in records:
        by_scene.setdefault(r["env_id"], []).append(r)
    rows = []
    for env_id, kind, fam in scenes:
        recs = by_scene.get(env_id, [])
        if not recs:
            continue
        subs: dict[str, list[bool]] = {}
        for r in recs:
            for s, ok in r.get("sub_skills", {}).items():
                subs.setdefault(s, []).append(bool(ok))
        rows.append({"env_id": env_id, "kind": kind, "family": fam, "episodes": len(recs),
                     "score": statistics.mean(r["score"] for r in recs),
                     "success": statistics.mean(float(r.get("success", False)) for r in recs),
                     "plan_ok": statistics.mean(float("plan" in r and r["plan"] == r.get("expected_plan")) for r in recs),
                     "errors": sum(1 for r in recs if "error" in r or str(r.get("ended", "")).startswith("error")),
                     "sub_skills": {s: statistics.mean(v) for s, v in subs.items()},
                     "wall_s_median": statistics.median(r.get("wall_s", 0.0) for r in recs)})
    table: dict[str, dict] = {"single": {}, "composition": {}}
    for kind, key in (("training", "single"), ("composition", "composition")):
        fams: dict[str, list[float]] = {}
        for row in rows:
            if row["kind"] == kind and row["env_id"] not in HELD_OUT:
                fams.setdefault(row["family"], []).append(row["score"])
        table[key] = {f: round(statistics.mean(v), 4) for f, v in fams.items()}
    held = {row["env_id"]: round(row["score"], 4) for row in rows if row["env_id"] in HELD_OUT}
    out = {"scene_graph": {**table, "held_out": held, "seeds": len(seeds), "split": split_of(seeds),
                           "seed_range": [min(seeds), max(seeds)] if seeds else [],
                           "on_budget": on_budget, "scoring": BUDGET_RULES[on_budget],
                           "checkpoint_sha256": checkpoint_sha, "sampling": sampling, "conditioning": conditioning,
                           "segmenter": segmenter, "variation": variation,
                           **({} if return_to_start is None else {"return_to_start": return_to_start}),
                           **{k: True for k in LOOP_SETTINGS if any(r.get(k) for r in records)}},
           "scenes": rows, "seed_range": [min(seeds), max(seeds)] if seeds else [], "split": split_of(seeds)}
    if wall_s and ran:
        out["episodes_per_hour"] = round(ran / wall_s * 3600, 1)
    return out


def markdown(summary: dict) -> str:
    sg = summary["scene_graph"]
    split = summary.get("split") or sg.get("split") or "custom"
    lines = [f"# Closed-loop evaluation over HTTP, {split} split ({sg['seeds']} seeds per scene, seeds "
             f"{summary['seed_range'][0]}–{summary['seed_range'][1]})", "",
             f"Checkpoint sha256: `{sg['checkpoint_sha256']}`"
             + (f", sampling {sg['sampling']}" if sg.get("sampling") else "")
             + (f", conditioned on the {sg['conditioning']}" if sg.get("conditioning") else "")
             + loop_words(sg.get)
             + f", object masks by the {sg.get('segmenter', 'oracle')} segmenter"
             + {"scene": "", "plain": ", every scene plain (no distractors or other variation)",
                "clutter": ", every scene cluttered (4–6 distractors, every variation on)"}.get(
                 sg.get("variation", "scene"), f", variation {sg.get('variation')}")
             + ". Score: the fraction of the episode's sub-skills "
             "completed under the step limits (the env's predicates), mean over seeds; "
             + BUDGET_RULES.get(sg.get("on_budget", "end"), "") + ".", ""]
    if summary.get("episodes_per_hour"):
        lines += [f"Throughput: {summary['episodes_per_hour']} episodes per hour.", ""]
    lines += ["| family | single (mean over its atomic skills) | composition | paper (composition) |", "|---|---|---|---|"]
    for fam in PAPER:
        s, c = sg["single"].get(fam), sg["composition"].get(fam)
        lines.append(f"| {fam} | {'—' if s is None else f'{s:.2f}'} | {'—' if c is None else f'{c:.2f}'} | {PAPER[fam]:.2f} |")
    for env_id, v in sg.get("held_out", {}).items():
        lines.append(f"| held out: {env_id} | | {v:.2f} | |")
    lines += ["", "| scene | kind | episodes | score | all done | plan as the scene's | errors | per sub-skill | median s |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in summary["scenes"]:
        subs = ", ".join(f"{k} {v:.2f}" for k, v in r["sub_skills"].items())
        lines.append(f"| {r['env_id']} | {r['kind']} | {r['episodes']} | {r['score']:.2f} | {r['success']:.2f} | "
                     f"{r['plan_ok']:.2f} | {r['errors']} | {subs} | {r['wall_s_median']:.1f} |")
    return "\n".join(lines) + "\n"


def plot(summary: dict, path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    sg = summary["scene_graph"]
    fams = list(PAPER)
    x = np.arange(len(fams))
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=120)
    ax.bar(x - 0.2, [sg["single"].get(f, 0) for f in fams], 0.4, label="single skill (training scene)")
    ax.bar(x + 0.2, [sg["composition"].get(f, 0) for f in fams], 0.4, label="composition")
    ax.scatter(x + 0.2, [PAPER[f] for f in fams], marker="_", s=400, c="k", label="paper, composition", zorder=3)
    ax.set_xticks(x, [f.replace("_", "\n") for f in fams], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("score")
    ax.set_title(f"scene-graph policy, {sg.get('split', 'custom')} split, {sg['seeds']} seeds per scene")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write(summary: dict, out: str | Path) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps({"scene_graph": summary["scene_graph"]}, indent=1))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "results.md").write_text(markdown(summary))
    plot(summary, out / "scores.png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m harness.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=None)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--suite", choices=["table", "single", "composition"], default="table")
    g.add_argument("--scenes", nargs="+", help="scene ids")
    ap.add_argument("--seeds", type=int, default=50, help="seeds per scene")
    ap.add_argument("--split", choices=sorted(SPLITS), default="val",
                    help="the seeds: val (20000 up) to choose a try on, test (10000 up) for a shipped checkpoint's table")
    ap.add_argument("--seed-base", type=int, help="the first seed, in place of the split's (a custom range)")
    ap.add_argument("--on-budget", choices=sorted(BUDGET_RULES), default="next",
                    help="what a spent sub-skill budget does: next (the paper's scoring) or end (the rule before)")
    ap.add_argument("--variation", choices=VARIATIONS, default="scene",
                    help="scene variation: scene (each scene's own: the compositions' 1-3 distractors, colours, "
                         "light and camera jitter; none in the training scenes), plain (none), or clutter "
                         "(4-6 distractors and every variation, in every scene)")
    ap.add_argument("--workers", type=int, default=2, help="episode processes")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per episode process")
    ap.add_argument("--video", type=int, default=0, help="mp4s of the first K seeds of each scene")
    ap.add_argument("--checkpoint", help="the served checkpoint folder (its weights' sha256 goes into the table)")
    ap.add_argument("--dataset", help="refuse seeds the demonstrations used in this data set's dataset.json "
                    f"(default: {DEFAULT_DATASET} where it exists; also checked: the checkpoint's own dataset.json)")
    ap.add_argument("--no-seed-check", action="store_true",
                    help="evaluate without a demonstrations' manifest to keep the seeds apart from")
    ap.add_argument("--max-steps", type=int, help="cut every episode at this many steps (default: the scene's limit)")
    ap.add_argument("--execute", type=int, help="execute only the first K actions of each chunk, then ask again "
                    "(default: all the policy returns, its n_action_steps)")
    ap.add_argument("--verbose", action="store_true", help="print each sub-goal's outcome as it happens")
    ap.add_argument("--out", default="results")
    args = ap.parse_args(argv)
    from cbfocus.sim.registry import scenes as all_scenes

    if args.scenes:
        known = {e: (e, k, f) for e, k, f in all_scenes()}
        bad = [s for s in args.scenes if s not in known]
        if bad:
            print(f"error: unknown scenes {bad}", file=sys.stderr)
            return 2
        chosen = [known[s] for s in args.scenes]
    else:
        chosen = suite(args.suite)
    seeds = eval_seeds(args.seeds, SPLITS[args.split] if args.seed_base is None else args.seed_base)
    if args.execute is not None and args.execute < 1:
        print(f"error: --execute must be at least 1 action a chunk, got {args.execute}", file=sys.stderr)
        return 2
    if args.no_seed_check:
        print("warning: --no-seed-check: the evaluation seeds are not checked against the demonstrations'",
              file=sys.stderr)
    else:
        if args.dataset and not Path(args.dataset).is_file():   # named, so it must be there
            print(f"error: --dataset {args.dataset}: no such file", file=sys.stderr)
            return 2
        dataset = args.dataset or DEFAULT_DATASET
        try:
            check_disjoint(seeds, seed_manifests(dataset, args.checkpoint)
                           or [dataset] + ([Path(args.checkpoint) / CHECKPOINT_DATASET] if args.checkpoint else []))
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    from clients.client import FocusClient, FocusClientError

    try:
        with FocusClient(args.url, args.token) as c:
            meta = c.metadata()
        if not {"checkpoint_id", "sampler", "denoise_steps"} <= set(meta):
            print(f"error: the planner at {args.url} does not name its checkpoint and sampling in /metadata "
                  "(an older stack?)", file=sys.stderr)
            return 1
        # the planner words its sampling (an older one only names the sampler and steps)
        served = meta["checkpoint_id"]
        sampling = meta.get("sampling") or f"{meta['sampler']} {meta['denoise_steps']} step(s)"
        if args.execute:
            sampling += f", {args.execute} actions executed a chunk"
        conditioning = meta.get("conditioning", "sub-goal text")
        segmenter = meta.get("segmenter", "oracle")
        returns = bool(meta.get("return_to_start", False))   # a planner setting, not the checkpoint's
        loop = {k: bool(meta.get(k, False)) for k in LOOP_SETTINGS}   # the planner's, as /metadata names them
        loop["release_after_failure"] &= returns
    except (FocusClientError, OSError, httpx.HTTPError) as exc:
        print(f"error: the planner at {args.url} does not answer /metadata: {exc}", file=sys.stderr)
        return 1
    sha = None
    if args.checkpoint:
        from cbfocus.policy.checkpoint import WEIGHTS_FILE, sha256_file

        sha = sha256_file(Path(args.checkpoint) / WEIGHTS_FILE)
        if not sha.startswith(served):
            print(f"error: the stack serves checkpoint {served}, not {args.checkpoint} ({sha[:16]})", file=sys.stderr)
            return 1
    t0 = time.perf_counter()
    records, ran, unserved = run(args.url, chosen, seeds, args.out, args.workers, args.video, args.token, args.threads,
                                 max_steps=args.max_steps, verbose=args.verbose, progress=not args.verbose,
                                 checkpoint_id=served, sampling=sampling, conditioning=conditioning,
                                 execute=args.execute, return_to_start=returns, on_budget=args.on_budget,
                                 segmenter=segmenter, variation=args.variation, loop=loop)
    summary = summarize(records, chosen, sha or served, seeds, time.perf_counter() - t0, ran, sampling, conditioning,
                        returns, args.on_budget, segmenter, args.variation)
    summary["unserved"] = len(unserved)
    write(summary, args.out)
    print(markdown(summary))
    sg = summary["scene_graph"]
    comp = list(sg["composition"].values())
    print(f"composition_mean: {statistics.mean(comp) if comp else float('nan'):.3f} "
          f"single_mean: {statistics.mean(sg['single'].values()) if sg['single'] else float('nan'):.3f}")
    if unserved:
        print(f"error: {len(unserved)} episodes were not served (see above); rerun to retry them", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
