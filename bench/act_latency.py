"""Latency of ``POST /act`` over loopback, on a real stack (redis-server + uvicorn processes).

Rows, all from this one run:
* the HTTP stack (five services) and the embedded planner (every stage in its process);
* msgpack vs JSON bodies;
* a new frame every request, as a real robot loop sends (the focused red cube and the robot
  move a little, so the focused graph and its digest change and the GAT runs), vs the same frame
  again (its GAT feature is a cache hit: a figure no real loop sees, shown beside it); the
  feature-cache hit rate of each row is reported from the planner's ``feature_cached``;
* 1, 4 and 16 concurrent episodes (threads, one client each);
* ``--real``: frames of a real ManiSkill episode (the first validation seed of CubeOutAndIn, the
  scripted expert driving, one chunk apart, every frame new), embedded, with the oracle and with
  the learned segmenter (``CBF_SEGMENTER=learned``) in the same run: what the learned segmenter
  adds a camera is the difference of their perception medians, divided by the cameras.

Defaults of the stack: oracle segmentation, geometric relations, ``cpu`` preset, ONNX
Runtime. Per-stage medians come from the planner's ``timing_ms``. Writes
``bench/results/act_latency.md``; the last line is
``act_p50_ms: <p50> act_p99_ms: <p99>`` for 1 episode, a new frame every request, msgpack,
embedded (then the same for the repeated frame, ``warm_p50_ms``; with ``--real``,
``learned_segmenter_ms_per_camera`` and its ratio to the oracle's perception stage).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation

INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"
MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
JS = {"Content-Type": "application/json", "Accept": "application/json"}
STAGES = ("perception", "relations", "graph", "completion", "policy", "state")


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def run_episode(url: str, n: int, fmt: str, warm: bool, size: int, out: list, stages: list, hits: list) -> None:
    c = httpx.Client(base_url=url, timeout=120)
    scene, cams = bin_scene(), default_cameras(size)
    obs = observation(scene, cams, size)
    eid = wire.unpackb(c.post("/episodes", content=wire.packb({"instruction": INSTRUCTION, "observation": obs}),
                              headers=MP).content)["episode_id"]
    enc, dec, hdr = (wire.packb, wire.unpackb, MP) if fmt == "msgpack" else (wire.dumps_json, wire.loads_json, JS)
    rng = np.random.default_rng()   # fresh per episode: no row or episode replays another's frames
    for i in range(n + 2):
        if not warm:   # the first sub-goal focuses the red cube and the bin: move the cube, the hand and the arm
            scene.move("red cube", [*rng.uniform(-0.001, 0.001, 2), 0.0])
            obs = observation(scene, cams, size, tcp=(*rng.uniform(-0.02, 0.02, 2), 0.25),
                              robot_state=rng.normal(0, 0.01, 9).astype(np.float32))
        body = enc({"episode_id": eid, "step": i, "observation": obs, "seed": 0})
        t = time.perf_counter()
        r = c.post("/act", content=body, headers=hdr)
        dt = (time.perf_counter() - t) * 1e3
        if r.status_code != 200:
            raise RuntimeError(r.text)
        d = dec(r.content)
        if i >= 2:  # the first two: cold caches, connection set-up
            out.append(dt)
            stages.append(d["timing_ms"])
            hits.append(bool(d.get("feature_cached")))
    c.close()


REAL_SCENE, REAL_SEED = "CBF-CubeOutAndIn-v1", 20000


def real_frames(n: int, every: int = 8) -> tuple[str, list[dict]]:
    """The instruction and ``n + 2`` ``/act`` observations of one expert episode of the real
    scene, ``every`` control steps apart (a chunk, as the sim client sends them)."""
    from cbfocus.sim.episodes import expert_actions, step_physics
    from cbfocus.sim.env import make_env
    from harness.sim import observation as sim_observation

    actions, _ = expert_actions(REAL_SCENE, REAL_SEED)
    env = make_env(REAL_SCENE)
    try:
        obs, _ = env.reset(seed=REAL_SEED)
        u = env.unwrapped
        out = []
        for t, a in enumerate(actions):
            if t % every == 0:
                out.append(sim_observation(env, u.get_obs(u.get_info())))
                if len(out) == n + 2:
                    break
            step_physics(env, a)
        return u.instruction, out
    finally:
        env.close()


def run_real(url: str, instruction: str, frames: list[dict], every: int) -> tuple[list[float], list[dict], list[bool]]:
    c = httpx.Client(base_url=url, timeout=120)
    eid = wire.unpackb(c.post("/episodes", content=wire.packb({"instruction": instruction, "observation": frames[0]}),
                              headers=MP).content)["episode_id"]
    out, stages, hits = [], [], []
    for i, obs in enumerate(frames):
        t = time.perf_counter()
        r = c.post("/act", content=wire.packb({"episode_id": eid, "step": i * every, "observation": obs, "seed": 0}),
                   headers=MP)
        dt = (time.perf_counter() - t) * 1e3
        if r.status_code != 200:
            raise RuntimeError(r.text)
        d = wire.unpackb(r.content)
        # only answers the policy computed count: a move back to the start pose between sub-goals,
        # or an episode the planner has ended, runs no stage and would flatter the figure
        if i >= 2 and d["timing_ms"].get("policy", 0.0) > 0.0:
            out.append(dt)
            stages.append(d["timing_ms"])
            hits.append(bool(d.get("feature_cached")))
    c.close()
    if len(out) < 3:
        raise RuntimeError(f"only {len(out)} of {len(frames)} answers ran the policy (the planner ended the "
                           f"episode or moved back to the start pose): no latency to report")
    return out, stages, hits


def measure(url, episodes, n, fmt, warm, size):
    out, stages, hits, threads = [], [], [], []
    for _ in range(episodes):
        th = threading.Thread(target=run_episode, args=(url, n, fmt, warm, size, out, stages, hits))
        threads.append(th)
        th.start()
    for th in threads:
        th.join()
    per_stage = {s: statistics.median([t.get(s, 0.0) for t in stages]) for s in STAGES}
    return pct(out, 50), pct(out, 99), per_stage, sum(hits) / max(1, len(hits))


def start(mode: str, log_dir: Path, env: dict[str, str] | None = None):
    """The stack on free ports (the tests' running_stack: its environment restored afterwards);
    an embedded planner alone beside Redis."""
    from tests.stack import running_stack

    folder = Path(tempfile.mkdtemp(dir=log_dir))
    return running_stack(folder, {"CBF_PLANNER_MODE": mode, **(env or {})}, planner_only=mode == "embedded")


def plot(rows, path: Path) -> None:
    """Stacked per-stage medians of the single-episode rows, with the p50 / p99 of each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    single = [r for r in rows if r[3] == 1]
    fig, ax = plt.subplots(figsize=(8, 3.8), dpi=120)
    x = np.arange(len(single))
    bottom = np.zeros(len(single))
    for stage in STAGES:
        v = np.array([r[6][stage] for r in single])
        ax.bar(x, v, bottom=bottom, label=stage)
        bottom += v
    ax.plot(x, [r[4] for r in single], "k_", markersize=18, label="p50 total")
    ax.plot(x, [r[5] for r in single], "r_", markersize=18, label="p99 total")
    ax.set_xticks(x, [f"{m}\n{f} {w}" for m, f, w, *_ in single], fontsize=8)
    ax.set_ylabel("ms")
    ax.set_title("POST /act over loopback, one episode: stages (medians)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--requests", type=int, default=40, help="requests per episode")
    ap.add_argument("--size", type=int, default=128, help="camera image side (one RGB-D frame per camera)")
    ap.add_argument("--real", action="store_true",
                    help="also frames of a real ManiSkill episode, with the oracle and with the learned segmenter")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "act_latency.md"))
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    log_dir = Path(tempfile.mkdtemp())
    rows = []
    for mode in ("http", "embedded"):
        with start(mode, log_dir) as st:
            url = st.s.url("planner")
            configs = [("msgpack", False, 1), ("json", False, 1), ("msgpack", True, 1), ("msgpack", False, 4),
                       ("msgpack", False, 16)]
            for fmt, warm, eps in configs:
                n = max(8, args.requests // max(1, eps // 4))
                p50, p99, stages, hit = measure(url, eps, n, fmt, warm, args.size)
                frame = "same frame" if warm else "new frame"
                rows.append((mode, fmt, frame, eps, p50, p99, stages, hit))
                print(f"  {mode:8s} {fmt:7s} {frame} x{eps:<2d} p50 {p50:7.1f} ms  p99 {p99:7.1f} ms  "
                      f"feature cache hits {hit:.0%}", file=sys.stderr, flush=True)
    real = {}
    if args.real:
        every = 8
        instruction, frames = real_frames(args.requests, every)
        cams = len(frames[0]["frames"])
        for seg in ("oracle", "learned"):
            with start("embedded", log_dir, {"CBF_SEGMENTER": seg}) as st:
                out, stages, hits = run_real(st.s.url("planner"), instruction, frames, every)
            per_stage = {s: statistics.median([t.get(s, 0.0) for t in stages]) for s in STAGES}
            real[seg] = per_stage["perception"]
            rows.append(("embedded", "msgpack", f"{REAL_SCENE} frames, {seg}", 1, pct(out, 50), pct(out, 99),
                         per_stage, sum(hits) / max(1, len(hits))))
            print(f"  embedded msgpack {REAL_SCENE} {seg:8s} p50 {pct(out, 50):7.1f} ms  perception "
                  f"{real[seg]:.1f} ms ({cams} camera)", file=sys.stderr, flush=True)
    ref = rows[0][4]
    head = ["| planner | body | frames | episodes | p50 ms | p99 ms | p50 vs http/msgpack/new/1 | feature cache hits | "
            + " | ".join(f"{s} ms" for s in STAGES) + " |", "|" + "---|" * (8 + len(STAGES))]
    lines = [f"| {m} | {f} | {w} | {e} | {p50:.1f} | {p99:.1f} | {p50 / ref:.2f}x | {hit:.0%} | "
             + " | ".join(f"{st[s]:.1f}" for s in STAGES) + " |" for m, f, w, e, p50, p99, st, hit in rows]
    header = (f"`POST /act` over loopback, {args.size}x{args.size} RGB-D from 2 cameras, {os.cpu_count()} CPUs, "
              f"{args.requests} requests per single episode; per-stage columns are medians of the planner's timings.\n\n")
    table = header + "\n".join(head + lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(table)
    plot(rows, Path(args.out).with_suffix(".png"))
    print(table)
    new = next(r for r in rows if r[:4] == ("embedded", "msgpack", "new frame", 1))
    same = next(r for r in rows if r[:4] == ("embedded", "msgpack", "same frame", 1))
    extra = ""
    if real:
        added = (real["learned"] - real["oracle"]) / cams
        extra = (f" learned_segmenter_ms_per_camera: {added:.1f} "
                 f"learned_vs_oracle_perception: {real['learned'] / max(real['oracle'], 1e-9):.2f}x")
    print(f"act_p50_ms: {new[4]:.1f} act_p99_ms: {new[5]:.1f} warm_p50_ms: {same[4]:.1f} "
          f"new_frame_cache_hits: {new[7]:.2f}{extra}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
