"""Scripted experts of the benchmark: success rate and seconds per demonstration, per atomic
skill, without and with cameras; pictures of each family's training and composition scenes
with their scene-graph overlays.

    python bench/experts.py [--seeds 50] [--camera-seeds 5]

Writes ``bench/results/experts.md``, ``experts.png`` and ``bench/results/scenes/*.png``; the last line is
``min_expert_success: <rate of the worst skill>``. Every row runs in this process; the ratio
column compares with the first skill's time without cameras.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import cbfocus.sim.tasks  # noqa: E402,F401
from cbfocus.sim.pictures import scene_picture  # noqa: E402
from cbfocus.sim.experts import solve  # noqa: E402
from cbfocus.sim.registry import COMPOSITIONS, TRAINING, env_class  # noqa: E402


def run_skill(env_id: str, seeds: range, obs_mode: str) -> tuple[float, float, float]:
    """(all sub-skills done, mean fraction of sub-skills done, median seconds) over ``seeds``."""
    env = gym.make(env_id, obs_mode=obs_mode)
    ok, frac, times = 0, 0.0, []
    try:
        for s in seeds:
            t = time.perf_counter()
            r = solve(env, seed=s)
            times.append(time.perf_counter() - t)
            ok += all(r.values())
            frac += sum(r.values()) / len(r)
    finally:
        env.close()
    return ok / len(seeds), frac / len(seeds), statistics.median(times)


def pictures(out: Path) -> list[str]:
    """Each skill in its training scene and in every composition scene that holds it (the
    first seed from 0 whose episode has the skill), with the skill's graph drawn over the view."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for skill, env_id in TRAINING.items():
        for scene_id in (env_id, *[c for c in COMPOSITIONS if skill in env_class(c).skills]):
            path = out / f"{scene_id}_{skill}.png"
            path.write_bytes(scene_picture(scene_id, skill, seed=0))
            written.append(str(path))
    return written


def plot(rows, comp, path: Path) -> None:
    """Success per atomic skill and per composition (bars), seconds per demo (dots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r[0] for r in rows] + [c[0].removeprefix("CBF-").removesuffix("-v1") for c in comp]
    rates = [r[2] for r in rows] + [c[2] for c in comp]
    secs = [r[3] for r in rows] + [c[4] for c in comp]
    fig, ax = plt.subplots(figsize=(11, 4.2))
    colors = ["tab:blue"] * len(rows) + ["tab:orange"] * len(comp)
    ax.bar(range(len(names)), rates, color=colors)
    ax.axhline(0.9, color="grey", ls="--", lw=1, label="target 0.9")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("expert success (blue: atomic skills, orange: compositions)")
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax2 = ax.twinx()
    ax2.plot(range(len(names)), secs, "k.", label="s / demo (no cameras)")
    ax2.set_ylabel("seconds per demo")
    ax.legend(loc="lower left")
    ax2.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--camera-seeds", type=int, default=5, help="seeds of the runs with cameras (slower)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "experts.md"))
    ap.add_argument("--pictures-only", action="store_true", help="only redraw the scene pictures")
    args = ap.parse_args(argv)
    if args.pictures_only:
        print("\n".join(pictures(Path(args.out).parent / "scenes")))
        return 0
    rows = []
    for skill, env_id in TRAINING.items():
        rate, _, sec = run_skill(env_id, range(args.seeds), "state")
        _, _, sec_cam = run_skill(env_id, range(args.camera_seeds), "rgb+depth+segmentation")
        rows.append((skill, env_id, rate, sec, sec_cam))
        print(f"  {skill:24s} success {rate:.2f}  {sec:.2f} s/demo  {sec_cam:.2f} s/demo with cameras",
              file=sys.stderr, flush=True)
    comp = []
    for env_id in COMPOSITIONS:
        rate, frac, sec = run_skill(env_id, range(args.seeds), "state")
        comp.append((env_id, "+".join(env_class(env_id).skills), rate, frac, sec))
    ref = rows[0][3]
    lines = [f"Experts over {args.seeds} seeds (cameras: {args.camera_seeds} seeds, one 128x128 RGB-D + segmentation "
             "camera); medians of seconds per demonstration.", "",
             "| skill | training scene | success | s/demo | s/demo with cameras | time vs first skill |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {s} | {e} | {r:.2f} | {t:.2f} | {tc:.2f} | {t / ref:.2f}x |" for s, e, r, t, tc in rows]
    lines += ["", "Composition scenes with their default variation (distractors, colours, light, camera "
              "jitter); the score is the mean fraction of sub-skills done.", "",
              "| composition scene | sub-skills | all sub-skills done | score | s/demo |", "|---|---|---|---|---|"]
    lines += [f"| {e} | {s} | {r:.2f} | {f:.2f} | {t:.2f} |" for e, s, r, f, t in comp]
    plot(rows, comp, Path(args.out).with_suffix(".png"))
    pics = pictures(Path(args.out).parent / "scenes")
    lines += ["", "Pictures: " + ", ".join(Path(p).name for p in pics)]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"min_expert_success: {min(r[2] for r in rows):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
