"""Where the data set's time goes, per stage, and how long the whole default data set takes.

    python bench/data_pipeline.py [--skills put_into_bin pull_cube_with_tool] [-n 4] [--frame-stride 4]

On a few fresh demonstrations per skill (one process, so the stages are timed alone):
  demos      the scripted expert recorded without cameras (s per demonstration, the worker's
             start left out)
  restore    recorded state set, camera rendered (RGB-D + segmentation), every frame_stride-th step
  focus      those frames through the focus path: segmentation, lifting, FPS, relations
  store      frames appended to the zarr store
  original   the restore + render stage again with ManiSkill's own Panda meshes (the scenes draw
             a decimated copy, :mod:`cbfocus.sim.robot`)
and, as the reference, the old path on the same demonstrations: a physics replay with the camera
on at every step, ManiSkill's own Panda meshes and every step through the focus path. The default data set (100 demonstrations
of each of the 13 skills, 2 workers) is then extrapolated from these rates and each skill's
frames per demonstration; when ``--manifest`` (``python -m cbfocus.sim dataset``'s
``dataset.json``) holds a whole run's timings, the measured minutes are printed beside it.
Writes ``bench/results/data_pipeline.md``; the last line is ``dataset_minutes: <x>`` (measured
when a manifest has them, else extrapolated) with the ratio to the reference path.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path



class _Stamps(list):
    """A queue for the demonstration worker that notes when each attempt ended."""

    def put(self, item) -> None:
        self.append((time.perf_counter(), item))


def _expert_seconds(skill: str, out: Path, n: int) -> float:
    """Seconds per successful demonstration of the generator's own worker, run in this process:
    the time between its first and last attempt, per success (the worker's start, an env and
    the imports, is paid once per skill and worker and left out)."""
    from cbfocus.sim.demos import _worker

    stamps = _Stamps()
    _worker(skill, str(out), list(range(3 * n)), n, "bench", 0, stamps)
    ok = sum(1 for _, (_, _, good) in stamps if good)
    if len(stamps) < 2 or ok < n:
        raise RuntimeError(f"{skill}: {ok} of {n} demonstrations succeeded")
    span = stamps[-1][0] - stamps[0][0]
    return span / (len(stamps) - 1) * len(stamps) / ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skills", nargs="+", default=["put_into_bin", "pull_cube_with_tool"])
    ap.add_argument("-n", type=int, default=4, help="demonstrations per skill")
    ap.add_argument("--frame-stride", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2, help="of the full build being extrapolated")
    ap.add_argument("--manifest", default="data/dataset.json")
    ap.add_argument("--out", default="bench/results/data_pipeline.md")
    args = ap.parse_args(argv)
    if args.n < 2:
        ap.error("-n must be at least 2: the expert is timed between its first and last demonstration")

    import torch

    from cbfocus.sim.convert import convert_env, default_builder, load_trajectories, replay_episode, restore_episode
    from cbfocus.sim.registry import TRAINING
    from cbfocus.training.dataset import EpisodeInfo, EpisodeStore

    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="cbf-datapipe-"))
    rows, per_skill = [], {}
    ref_s, ref_frames = 0.0, 0
    for skill in args.skills:
        demo_s = _expert_seconds(skill, work / skill, args.n)
        builder = default_builder(100)
        h5 = next((work / skill).glob("*.h5"))
        info, episodes = load_trajectories(h5)
        env = convert_env(info)
        original_info = {**info, "env_kwargs": {**info.get("env_kwargs", {}), "robot_visuals": "original"}}
        original = convert_env(original_info)
        store = EpisodeStore(work / "s.zarr", "a", max_nodes=4, points_per_node=100, state_dim=9, action_dim=8)
        clock: dict[str, float] = {}
        clock_original: dict[str, float] = {}
        t_store, seen, steps = 0.0, 0, 0
        try:
            for ep in episodes[:args.n]:
                frames = restore_episode(env, h5, ep, skill, builder, args.frame_stride, timings=clock)
                seen += sum(f.graph is not None for f in frames)
                steps += len(frames)
                a0 = time.perf_counter()
                store.add_episode(frames, EpisodeInfo(skill))
                t_store += time.perf_counter() - a0
                restore_episode(original, h5, ep, skill, builder, args.frame_stride, timings=clock_original)
            r0 = time.perf_counter()   # the reference: physics replay, every step rendered and focused
            graphs, _, _ = replay_episode(h5, episodes[0], skill, builder, env_info=original_info)
            ref_s += time.perf_counter() - r0
            ref_frames += len(graphs)
        finally:
            env.close()
            original.close()
        convert_s = (clock["restore"] + clock["focus"] + t_store) / args.n
        per_skill[skill] = {"demo_s": demo_s, "steps": steps / args.n, "convert_s": convert_s}
        rows.append((skill, demo_s, seen / clock["restore"], seen / clock["focus"], steps / t_store, steps / args.n,
                     convert_s, seen / clock_original["restore"]))
    ref_fps = ref_frames / ref_s
    # extrapolation: every skill at the mean of the measured ones, 100 demonstrations, `workers` processes
    mean_demo = statistics.mean(v["demo_s"] for v in per_skill.values())
    mean_conv = statistics.mean(v["convert_s"] for v in per_skill.values())
    mean_steps = statistics.mean(v["steps"] for v in per_skill.values())
    n_demos = 100 * len(TRAINING)
    est_min = n_demos * (mean_demo + mean_conv) / args.workers / 60
    ref_min = n_demos * (mean_demo + mean_steps / ref_fps) / args.workers / 60
    measured = None
    m = Path(args.manifest)
    if m.is_file():
        doc = json.loads(m.read_text())
        runs = doc.get("last_run", {})
        n = doc.get("demos_per_skill")
        # a whole build from scratch: every skill converted all its demonstrations in that run
        if len(runs) == len(TRAINING) and all(v.get("converted") == n for v in runs.values()):
            measured = sum(v["demos_s"] + v["convert_s"] for v in runs.values()) / 60
    lines = ["# Data pipeline, per stage", "",
             f"{args.n} fresh demonstrations per skill, one process, frame stride {args.frame_stride}; "
             f"reference: physics replay with every step rendered and focused ({ref_fps:.1f} frames/s).", "",
             "| skill | expert s / demo | restore+render frames/s | focus path frames/s | store steps/s | steps / demo "
             "| convert s / demo | restore+render frames/s, ManiSkill's Panda meshes |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[0]} | {r[1]:.2f} | {r[2]:.1f} | {r[3]:.1f} | {r[4]:.0f} | {r[5]:.0f} | {r[6]:.2f} | {r[7]:.1f} |")
    lines += ["", f"Default data set (100 demonstrations × 13 skills, {args.workers} workers), extrapolated: "
              f"**{est_min:.1f} min**; with the reference path: {ref_min:.1f} min ({ref_min / est_min:.1f}×)."]
    if measured is not None:
        lines.append(f"Measured by the last full `python -m cbfocus.sim dataset` run ({m}): **{measured:.1f} min**.")
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)
    final = measured if measured is not None else est_min
    print(f"dataset_minutes: {final:.1f} reference_minutes: {ref_min:.1f} ratio: {ref_min / final:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
