"""Training cost of one step for each method of the paper's table, on stores of the benchmark's
shapes, so that "equal compute" (the same samples, steps x batch) can be priced per method.

    python bench/method_cost.py [--batch 64] [--steps 10] [--rounds 3] [--threads 2] [--dp3-points 512]

Each method trains with :meth:`~cbfocus.training.trainer.Trainer.train_step` (what ``python -m
cbfocus.training`` runs: batch draw, forward, backward, AdamW, schedule, EMA) of the ``cpu``
preset, in float32 or with ``precision auto`` as the trainer would, on a synthetic store of its
observation's shape: the scene-graph policy and its ablations on 3 present nodes of 100 points (the
benchmark store's), padded to the preset's 8 slots, DP3 on one node of the whole scene's points (``--dp3-points``). The
methods run interleaved, round by round, so that machine noise falls on all of them alike;
medians over the rounds. The last line gives each method's milliseconds a step and its ratio to
the scene-graph policy's, measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cbfocus.config import TrainConfig, WorkspaceConfig, preset
from cbfocus.graph.scene_graph import Node, Role, SceneGraph
from cbfocus.models.text import make_text_encoder
from cbfocus.policies.registry import get_policy_type
from cbfocus.training.dataset import EpisodeInfo, EpisodeStore, Frame
from cbfocus.training.trainer import Trainer

# method -> (policy type, graph-encoder settings)
METHODS = {"scene_graph": ("scene_graph", {}), "no_gnn": ("scene_graph", {"encoder": "concat"}),
           "no_edges": ("scene_graph", {"relations": False}), "dp3": ("dp3", {})}


def synthetic_store(path: Path, nodes: int, points: int, observation: dict, episodes: int = 8,
                    frames: int = 60, seed: int = 0) -> EpisodeStore:
    """Random frames of the benchmark's shapes: ``nodes`` present nodes (the gripper first) of ``points`` each."""
    rng = np.random.default_rng(seed)
    roles = [Role.GRIPPER, Role.OBJECT, Role.TARGET][:nodes] if nodes > 1 else [Role.OBJECT]
    store = EpisodeStore(path, "a", max_nodes=max(nodes, 4) if nodes > 1 else 1, points_per_node=points,
                         state_dim=9, action_dim=8)
    store.set_observation(observation)
    for ep in range(episodes):
        out = []
        for t in range(frames):
            state = rng.normal(size=9).astype(np.float32)
            nodes_ = [Node(f"n{i}", r, rng.normal(0, 0.05, (points, 3)).astype(np.float32)) for i, r in enumerate(roles)]
            g = SceneGraph(nodes=nodes_, robot_state=state) if t % 4 == 0 else None
            out.append(Frame(g, rng.uniform(-1, 1, 8).astype(np.float32), f"skill {ep % 4}", state=state))
        store.add_episode(out, EpisodeInfo(f"skill_{ep % 4}", ep, {"frame_stride": 4}))
    store.set_frame_stride(4)
    return store


def make_trainer(method: str, root: Path, batch: int, dp3_points: int, text_encoder) -> Trainer:
    kind, gat = METHODS[method]
    pt = get_policy_type(kind)
    if pt.observation == "points":
        ws = WorkspaceConfig()
        store = synthetic_store(root / method, 1, dp3_points, {"kind": "points", "lo": list(ws.lo), "hi": list(ws.hi)})
    else:
        store = synthetic_store(root / method, 3, 100, {"kind": "graph"})
    cfg = preset("cpu", points_per_node=store.points_per_node)
    cfg = cfg.model_copy(update={"gat": type(cfg.gat).model_validate({**cfg.gat.model_dump(), **gat})})
    cfg = pt.configured(cfg)
    tc = TrainConfig(num_steps=10**6, batch_size=batch, checkpoint_every=10**6, log_every=10**6)
    return Trainer(store, cfg, tc, root / f"{method}-run", text_encoder, progress=False)


def cpu() -> str:
    """The CPU's model name, and whether it has bf16 matrix instructions (what the trainer's precision follows)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine()
    name = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), platform.machine())
    return f"{name} {'with' if 'avx512_bf16' in info else 'without'} AVX512-BF16, {os.cpu_count()} cores"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10, help="timed steps per method and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dp3-points", type=int, default=512)
    ap.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    ap.add_argument("--out", default="bench/results/method_cost.md")
    args = ap.parse_args(argv)
    if args.methods[0] != "scene_graph":
        args.methods = ["scene_graph", *[m for m in args.methods if m != "scene_graph"]]   # the reference
    torch.set_num_threads(args.threads)
    te = make_text_encoder(preset("cpu").text)
    times: dict[str, list[float]] = {m: [] for m in args.methods}
    with tempfile.TemporaryDirectory(prefix="cbfocus-method-cost-") as tmp:
        trainers = {m: make_trainer(m, Path(tmp), args.batch, args.dp3_points, te) for m in args.methods}
        for tr in trainers.values():   # warm-up: allocator, autotuning
            tr.net.train()
            for _ in range(2):
                tr.train_step()
        for r in range(args.rounds):
            for m, tr in trainers.items():
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    tr.train_step()
                times[m].append((time.perf_counter() - t0) / args.steps * 1e3)
            print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{m} {times[m][-1]:.0f} ms" for m in args.methods),
                  flush=True)
        precision = str(trainers["scene_graph"].amp or "float32").replace("torch.", "")
    med = {m: statistics.median(v) for m, v in times.items()}
    ref = med["scene_graph"]
    lines = [f"Training step per method: `python bench/method_cost.py --rounds {args.rounds} --steps {args.steps}`, "
             f"{time.strftime('%Y-%m-%d')}, {cpu()}; batch {args.batch}, "
             f"{args.threads} threads, {precision}, medians of {args.rounds} rounds of {args.steps} steps "
             f"(DP3 on {args.dp3_points} points, the others on 3 nodes of 100).", "",
             "| method | ms a step | samples a second | ratio to scene_graph |", "|---|---|---|---|"]
    lines += [f"| {m} | {med[m]:.0f} | {args.batch / med[m] * 1e3:.0f} | {med[m] / ref:.2f} |" for m in args.methods]
    print("\n" + "\n".join(lines))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text("\n".join(lines) + "\n")
    print("train_ms_per_step: " + ", ".join(f"{m} {med[m]:.0f} ({med[m] / ref:.2f}x)" for m in args.methods))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
