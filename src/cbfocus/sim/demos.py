"""Demonstration generator: scripted experts recorded as ManiSkill trajectories (h5 + json).

    python -m cbfocus.sim.demos --skill take_out_of_bin -n 100 --workers 2 --out demos/

Each worker process records successful demonstrations only, without cameras (replay with
ManiSkill's replay tool adds observations), into its own ``<env>.<skill>.w<k>.<run>.h5/.json``
with ManiSkill's ``RecordEpisode``; the json keeps every episode's reset seed. Runs resume:
seeds already recorded in ``--out`` are skipped and only the missing demonstrations are made.
Failures are retried with new seeds, up to ``--max-tries`` per demonstration.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

from cbfocus.planner.skills import SKILLS
from cbfocus.benchmark import LAYOUTS
from cbfocus.sim.registry import TRAINING as SKILL_ENVS

TOOL_SKILLS = tuple(s for s in SKILL_ENVS if SKILLS[s].family in ("tools_usage", "obstacle_avoidance"))


def recorded_seeds(out: Path, skill: str) -> set[int]:
    seeds: set[int] = set()
    for f in out.glob(f"*.{skill}.w*.json"):
        if not f.with_suffix(".h5").exists():
            continue
        doc = json.loads(f.read_text())
        seeds |= {int(e["episode_seed"]) for e in doc.get("episodes", []) if e.get("success", True)}
    return seeds


def recorded_lengths(out: Path, skill: str) -> dict[int, int]:
    """Seed -> control steps of every successful demonstration of ``skill`` recorded in ``out``."""
    lengths: dict[int, int] = {}
    for f in sorted(Path(out).glob(f"*.{skill}.w*.json")):
        if not f.with_suffix(".h5").exists():
            continue
        for e in json.loads(f.read_text()).get("episodes", []):
            if e.get("success", True):
                lengths[int(e["episode_seed"])] = int(e["elapsed_steps"])
    return lengths


def _worker(skill: str, out: str, seeds: list[int], need: int, run: str, k: int, q, env_kwargs: dict) -> None:
    import gymnasium as gym
    from mani_skill.utils.wrappers.record import RecordEpisode

    import cbfocus.sim.tasks  # noqa: F401
    from cbfocus.sim.experts import solve

    env_id = SKILL_ENVS[skill]
    env = RecordEpisode(gym.make(env_id, obs_mode="state", control_mode="pd_joint_pos", **env_kwargs), out, save_trajectory=True,
                        save_video=False,
                        trajectory_name=f"{env_id}.{skill}.w{k}.{run}", source_type="motion_planning",
                        source_desc="cbfocus scripted expert (mplib)")
    made, last_ok = 0, False
    try:
        for seed in seeds:
            if made >= need:
                break
            env.reset(seed=seed, save=last_ok)  # flushes the previous episode, kept only if it succeeded
            last_ok = solve(env, [skill], reset=False)[skill]
            made += last_ok
            q.put((k, seed, bool(last_ok)))
        env.reset(save=last_ok)
    finally:
        env.close()


def generate(skill: str, out: str | Path, n: int, workers: int = 1, max_tries: int = 3, progress: bool = True,
             first_seed: int = 0, env_kwargs: dict | None = None) -> int:
    """Make ``n`` successful demonstrations of ``skill`` in ``out`` (counting those already there),
    from seed ``first_seed`` up (a training set starts at 0; fresh demonstrations elsewhere).
    ``env_kwargs`` go to the training scene (``{"layout": "composition"}`` for a tool skill); the
    recordings keep them, so the conversion replays the same scenes."""
    from tqdm.auto import tqdm

    if skill not in SKILL_ENVS:
        raise ValueError(f"no expert for skill {skill!r}; experts: {sorted(SKILL_ENVS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done = recorded_seeds(out, skill)
    missing = max(0, n - len(done))
    if missing == 0:
        return len(done)
    run = time.strftime("%Y%m%d-%H%M%S")
    candidates = [s for s in range(first_seed, first_seed + n * max_tries + len(done)) if s not in done]
    workers = max(1, min(workers, missing))
    per = [missing // workers + (i < missing % workers) for i in range(workers)]
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(skill, str(out), candidates[i::workers], per[i], run, i, q,
                                                  dict(env_kwargs or {})))
             for i in range(workers)]
    for p in procs:
        p.start()
    bar = tqdm(total=n, initial=len(done), desc=skill, disable=not progress)
    made = 0
    while any(p.is_alive() for p in procs) or not q.empty():
        try:
            _, _, ok = q.get(timeout=0.5)
        except Exception:  # noqa: BLE001 - queue.Empty: poll again
            continue
        made += ok
        bar.update(int(ok))
    bar.close()
    for p in procs:
        p.join()
    return len(recorded_seeds(out, skill))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skill", required=True, choices=sorted(SKILL_ENVS))
    ap.add_argument("-n", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="demos")
    ap.add_argument("--max-tries", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0, help="seeds from here up (fresh demonstrations: beyond a "
                    "training set's)")
    ap.add_argument("--layout", choices=LAYOUTS, default=None,
                    help="a tool skill's cube where its family's composition scene puts it (composition), "
                         "or as in its training scene (training, the default)")
    args = ap.parse_args(argv)
    if args.layout is not None and args.skill not in TOOL_SKILLS:
        ap.error(f"--layout applies to the tool skills only: {', '.join(TOOL_SKILLS)}")
    total = generate(args.skill, args.out, args.n, args.workers, args.max_tries, first_seed=args.first_seed,
                     env_kwargs={"layout": args.layout} if args.layout else None)
    print(f"{args.skill}: {total} successful demonstrations in {args.out}")
    return 0 if total >= args.n else 1


if __name__ == "__main__":
    raise SystemExit(main())
