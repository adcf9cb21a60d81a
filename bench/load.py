"""Load: 1, 4, 16 and 64 concurrent episodes against the local stack (redis-server + uvicorn
processes on loopback), every request a new frame, embedded and over HTTP.

Each episode is one thread with its own connection. Its frames are rendered and encoded before
the clock starts (the red cube, the hand and the arm move a little every frame, so the focused graph
and its digest change and the GAT runs: the feature cache's hit rate is reported and must be 0 %),
so the client's own work in the measured window is the HTTP round trip. Every row's episodes
have frames of their own (no row can be served by the graph service's Redis feature cache from
an earlier row). Two paces:

* ``back-to-back``: the next request as soon as the answer arrives (the stress figure; the
  headline ``p99_ms_16`` is this one);
* ``robot``: the answer's chunk executed first (``n_action_steps`` control steps at the benchmark's
  20 Hz, 400 ms), as a robot loop sends them.

A 503 (the planner's bounded queue full) is retried after 10 ms; the latency counted is from the
first try to the answer, and the 503s are reported. For every row: throughput, p50 and p99 of the
whole request and of each stage (the planner's ``timing_ms``; ``queue+wire`` is the request's time
outside the planner's runner), and the peak memory (VmHWM) of each process of the stack.

Variants (``--variant name:VAR=value,...``) run the same rows on a stack started with other
settings, in the same run, so a fix is shown before and after on the same machine. The knee of a
variant is the first concurrency whose throughput is below 80 % of the single episode's times the
episodes (robot pace) or, back-to-back, below 1.25× the one below it.

Writes ``bench/results/load.md`` (and ``.json``); the last line is ``p99_ms_16: <x>`` (16 episodes,
back-to-back, embedded, the last variant), then the same over HTTP and the ratio to the first
variant's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation
from services.launch import Stack

INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"
MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
STAGES = ("perception", "relations", "graph", "completion", "policy", "state")
ROBOT_PACE_S = 8 / 20          # a chunk's 8 executed steps at the benchmark's 20 Hz control
RETRY_S = 0.010


def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs, float), q)) if len(xs) else float("nan")


def episode_frames(n: int, size: int, seed: int) -> list[dict]:
    """``n`` new frames of one episode (the focused red cube, the hand and the arm move)."""
    rng = np.random.default_rng(seed)
    scene, cams = bin_scene(), default_cameras(size)
    out = []
    for _ in range(n):
        scene.move("red cube", [*rng.uniform(-0.001, 0.001, 2), 0.0])
        out.append(observation(scene, cams, size, tcp=(*rng.uniform(-0.02, 0.02, 2), 0.25),
                               robot_state=rng.normal(0, 0.01, 9).astype(np.float32)))
    return out


class Row:
    def __init__(self) -> None:
        self.lat, self.stages, self.hits, self.rejected, self.errors = [], [], [], 0, []
        self.lock = threading.Lock()


def drive(url: str, eid: str, bodies: list[bytes], pace_s: float, barrier: threading.Barrier, row: Row) -> None:
    c = httpx.Client(base_url=url, timeout=120)
    try:
        barrier.wait()
        for i, body in enumerate(bodies):
            t = time.perf_counter()
            while True:
                r = c.post("/act", content=body, headers=MP)
                if r.status_code != 503:
                    break
                with row.lock:
                    row.rejected += 1
                time.sleep(RETRY_S)
            dt = (time.perf_counter() - t) * 1e3
            if r.status_code != 200:
                with row.lock:
                    row.errors.append(f"{r.status_code}: {r.text[:200]}")
                return
            d = wire.unpackb(r.content)
            if i >= 1:     # the first: the connection's set-up
                tm = dict(d["timing_ms"])
                tm["queue+wire"] = max(0.0, dt - tm.get("total", 0.0) - tm.get("state", 0.0))
                with row.lock:
                    row.lat.append(dt)
                    row.stages.append(tm)
                    row.hits.append(bool(d.get("feature_cached")))
            if pace_s:
                time.sleep(pace_s)
    finally:
        c.close()


def measure(url: str, n_episodes: int, requests: int, size: int, pace_s: float, seed: int) -> dict:
    c = httpx.Client(base_url=url, timeout=120)
    eids, bodies = [], []
    for k in range(n_episodes):
        frames = episode_frames(requests + 1, size, seed + k)
        r = c.post("/episodes", content=wire.packb({"instruction": INSTRUCTION, "observation": frames[0]}), headers=MP)
        r.raise_for_status()
        eid = wire.unpackb(r.content)["episode_id"]
        eids.append(eid)
        bodies.append([wire.packb({"episode_id": eid, "step": 8 * i, "observation": o, "seed": 0})
                       for i, o in enumerate(frames)])
    c.close()
    row, barrier = Row(), threading.Barrier(n_episodes + 1)
    threads = [threading.Thread(target=drive, args=(url, e, b, pace_s, barrier, row)) for e, b in zip(eids, bodies)]
    for th in threads:
        th.start()
    barrier.wait()
    t0 = time.perf_counter()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    if row.errors:
        raise RuntimeError(f"{len(row.errors)} requests failed; the first: {row.errors[0]}")
    keys = list(STAGES) + ["queue+wire"]
    return {"episodes": n_episodes, "requests": len(row.lat), "throughput": (len(row.lat) + n_episodes) / wall,
            "p50": pct(row.lat, 50), "p99": pct(row.lat, 99), "rejected_503": row.rejected,
            "hit_rate": sum(row.hits) / max(1, len(row.hits)),
            "stages": {s: {"p50": pct([t.get(s, 0.0) for t in row.stages], 50),
                           "p99": pct([t.get(s, 0.0) for t in row.stages], 99)} for s in keys}}


def peak_memory_mb(st: Stack) -> dict[str, float]:
    out = {}
    for name, p in st.procs.items():
        try:
            for line in Path(f"/proc/{p.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    out[name] = int(line.split()[1]) / 1024
        except OSError:
            pass
    return out


def knee(rows: list[dict], pace: str) -> int | None:
    rows = sorted(rows, key=lambda r: r["episodes"])
    for lo, hi in zip(rows, rows[1:]):
        if pace == "robot":
            ideal = rows[0]["throughput"] * hi["episodes"] / rows[0]["episodes"]
            if hi["throughput"] < 0.8 * ideal:
                return hi["episodes"]
        elif hi["throughput"] < 1.25 * lo["throughput"]:
            return hi["episodes"]
    return None


def parse_variant(text: str) -> tuple[str, dict[str, str]]:
    name, _, rest = text.partition(":")
    env = dict(kv.split("=", 1) for kv in rest.split(",") if kv)
    return name, env


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    variants = list(dict.fromkeys(r["variant"] for r in results))
    for r in results:   # colour: the variant; line: the pace; marker: the planner's mode
        rows = sorted(r["rows"], key=lambda x: x["episodes"])
        kw = dict(color=f"C{variants.index(r['variant'])}", linestyle="-" if r["pace"] == "back-to-back" else "--",
                  marker="o" if r["mode"] == "embedded" else "s", label=f"{r['variant']} {r['mode']} {r['pace']}")
        axes[0].plot([x["episodes"] for x in rows], [x["throughput"] for x in rows], **kw)
        axes[1].plot([x["episodes"] for x in rows], [x["p99"] for x in rows], **kw)
    for ax, name in zip(axes, ("requests / s", "p99 ms")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("concurrent episodes")
        ax.set_ylabel(name)
    axes[1].axhline(100, color="grey", lw=0.8)
    axes[1].set_yscale("log")
    axes[0].legend(fontsize=6)
    fig.suptitle("POST /act under load, a new frame every request")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", default="1,4,16,64", help="concurrencies, comma-separated")
    ap.add_argument("--requests", type=int, default=24, help="requests per episode (the first is not counted)")
    ap.add_argument("--size", type=int, default=128, help="camera image side (two RGB-D cameras)")
    ap.add_argument("--modes", default="embedded,http")
    ap.add_argument("--paces", default="back-to-back,robot")
    ap.add_argument("--variant", action="append", default=[],
                    help="name:VAR=value,... a stack setting to compare (repeatable; default: the stack's defaults)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "load.md"))
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    variants = [parse_variant(v) for v in args.variant] or [("defaults", {})]
    concurrencies = [int(x) for x in args.episodes.split(",")]
    from tests.stack import running_stack

    log_dir = Path(tempfile.mkdtemp())
    results, row_index = [], 0
    for name, env in variants:
        for mode in args.modes.split(","):
            (log_dir / f"{name}-{mode}").mkdir()
            with running_stack(log_dir / f"{name}-{mode}", {"CBF_PLANNER_MODE": mode, **env},
                               planner_only=mode == "embedded") as st:
                for pace in args.paces.split(","):
                    rows = []
                    for n in concurrencies:
                        # fewer requests an episode as the episodes grow: every row about as long
                        req = max(6, args.requests // max(1, n // 4)) if pace == "back-to-back" else args.requests
                        # every row's episodes their own frames: no row may be served by the
                        # graph service's Redis feature cache from an earlier row's frames
                        row_index += 1
                        r = measure(st.s.url("planner"), n, req, args.size,
                                    ROBOT_PACE_S if pace == "robot" else 0.0, seed=100_000 * row_index)
                        rows.append(r)
                        print(f"  {name:10s} {mode:8s} {pace:12s} x{n:<3d} {r['throughput']:6.1f} req/s  "
                              f"p50 {r['p50']:7.1f}  p99 {r['p99']:7.1f} ms  503s {r['rejected_503']:4d}  "
                              f"cache hits {r['hit_rate']:.0%}", file=sys.stderr, flush=True)
                    results.append({"variant": name, "env": env, "mode": mode, "pace": pace, "rows": rows,
                                    "knee": knee(rows, pace)})
                mem = peak_memory_mb(st)
                for r in results:
                    if r["variant"] == name and r["mode"] == mode:
                        r["peak_memory_mb"] = mem
    lines = [f"`POST /act` under load over loopback: {args.size}x{args.size} RGB-D from 2 cameras, a new frame every "
             f"request, {os.cpu_count()} CPUs; robot pace = {ROBOT_PACE_S * 1e3:.0f} ms between an answer and the next "
             f"request. Stage columns: p50 / p99 ms (the planner's `timing_ms`; queue+wire = outside the runner).", "",
             "| variant | planner | pace | episodes | req/s | p50 ms | p99 ms | 503s | cache hits | "
             + " | ".join(STAGES + ("queue+wire",)) + " |", "|" + "---|" * (9 + len(STAGES) + 1)]
    for r in results:
        for x in r["rows"]:
            lines.append(f"| {r['variant']} | {r['mode']} | {r['pace']} | {x['episodes']} | {x['throughput']:.1f} | "
                         f"{x['p50']:.1f} | {x['p99']:.1f} | {x['rejected_503']} | {x['hit_rate']:.0%} | "
                         + " | ".join(f"{x['stages'][s]['p50']:.1f} / {x['stages'][s]['p99']:.1f}"
                                      for s in STAGES + ("queue+wire",)) + " |")
    lines += ["", "| variant | planner | pace | knee (episodes) | peak memory MB by process |", "|---|---|---|---|---|"]
    for r in results:
        mem = ", ".join(f"{k} {v:.0f}" for k, v in r.get("peak_memory_mb", {}).items())
        lines.append(f"| {r['variant']} | {r['mode']} | {r['pace']} | {r['knee'] or 'none'} | {mem} |")
    table = "\n".join(lines) + "\n"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(table)
    out.with_suffix(".json").write_text(json.dumps(results, indent=1))
    plot(results, out.with_suffix(".png"))
    print(table)

    def p99_16(variant: str, mode: str) -> float:
        for r in results:
            if r["variant"] == variant and r["mode"] == mode and r["pace"] == "back-to-back":
                for x in r["rows"]:
                    if x["episodes"] == 16:
                        return x["p99"]
        return float("nan")

    last, first = variants[-1][0], variants[0][0]
    emb, http = p99_16(last, "embedded"), p99_16(last, "http")
    print(f"p99_ms_16: {emb:.1f} http_p99_ms_16: {http:.1f} vs_{first}: {emb / p99_16(first, 'embedded'):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
