"""Latency of one action chunk: the paper's configuration vs ours, torch vs ONNX Runtime.

Every row runs in this process on the same inputs, as in closed loop: each chunk sees a
2-frame history of 3-node graphs, one new frame and the previous one (warm text cache).
``FocusPolicy.predict`` = GAT features + conditioning + the denoising loop. The paper
configuration encodes every frame of the history each time, as the published code does; the
other rows keep the previous frame's feature (``FocusPolicy``'s feature cache). Weights are
random (latency does not depend on them). Medians over ``--repeats`` runs after one warm-up. The table goes to stdout and to
``bench/results/policy_latency.md``; the last line printed is
``speedup_vs_paper: <median paper / median default>``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cbfocus.config import preset
from cbfocus.graph.scene_graph import Edge, Node, Role, SceneGraph
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.models.text import make_text_encoder
from cbfocus.policy.backends import OnnxBackend, TorchBackend, export_onnx
from cbfocus.policy.normalizer import PolicyNormalizer
from cbfocus.policy.policy import FocusPolicy

DEFAULT = ("cpu", "onnx")  # the configuration the services run by default


def frames(cfg, n, seed=0):
    """``n`` successive frames (new points each)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        nodes = [Node("gripper", Role.GRIPPER, rng.normal(size=(cfg.points_per_node, 3)) * 0.05),
                 Node("red cube", Role.OBJECT, rng.normal(size=(cfg.points_per_node, 3)) * 0.02),
                 Node("bin", Role.TARGET, rng.normal(size=(cfg.points_per_node, 3)) * 0.1)]
        out.append(SceneGraph(nodes, [Edge("red cube", "bin", "inside")], robot_state=rng.normal(size=cfg.state_dim)))
    return out


def time_chunk(policy, seq, text, sampler, steps, repeats):
    To = policy.cfg.n_obs_steps
    policy.predict(seq[:To], text, sampler=sampler, steps=steps, seed=0)  # warm-up
    ts = []
    for i in range(1, repeats + 1):
        hist = seq[i:i + To]
        t = time.perf_counter()
        policy.predict(hist, text, sampler=sampler, steps=steps, seed=i)
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def plot(rows, ref: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{n} {b}\n{s}-{k}" for n, b, s, k, _ in rows]
    ms = [r[4] for r in rows]
    fig, ax = plt.subplots(figsize=(9, 3.8), dpi=120)
    bars = ax.bar(range(len(ms)), ms, color=["tab:gray" if r[0] == "paper" else "tab:green" for r in rows])
    ax.set_yscale("log")
    ax.set_xticks(range(len(ms)), labels, fontsize=7)
    ax.set_ylabel("ms per action chunk (median, log)")
    ax.set_title("one action chunk on CPU: paper configuration vs presets")
    for b, v in zip(bars, ms):
        ax.text(b.get_x() + b.get_width() / 2, v * 1.1, f"{ref / v:.0f}x", ha="center", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--paper-repeats", type=int, default=3, help="repeats of the slow DDPM-100 rows")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--ort-threads", type=int, default=1, help="ONNX Runtime intra-op threads")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "policy_latency.md"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    text = "put the red cube into the bin"
    te = make_text_encoder(preset("cpu").text)
    te.encode([text])
    rows = []  # (label, preset, backend, sampler, steps, ms)
    tmp = tempfile.mkdtemp(prefix="cbfocus-bench-")
    for name in ("paper", "cpu", "tiny"):
        cfg = preset(name)
        torch.manual_seed(0)
        net = FocusPolicyNet(cfg).eval()
        rng = np.random.default_rng(0)
        norm = PolicyNormalizer.fit(rng.normal(size=(64, cfg.state_dim)), rng.normal(size=(64, cfg.action_dim)))
        seq = frames(cfg, max(args.repeats, args.paper_repeats) + cfg.n_obs_steps + 1)
        onnx_dir = export_onnx(net, cfg, os.path.join(tmp, name))
        backends = {"torch": TorchBackend(net), "onnx": OnnxBackend(onnx_dir, threads=args.ort_threads)}
        settings = [(cfg.diffusion.sampler, cfg.diffusion.num_inference_steps)]
        if name == "paper":
            settings.append(("ddim", 8))
        for sampler, steps in settings:
            for bname, be in backends.items():
                paper_config = (name, bname, sampler, steps) == ("paper", "torch", "ddpm", 100)
                pol = FocusPolicy(cfg, norm, be, te, feature_cache=0 if paper_config else 64)
                reps = args.paper_repeats if steps >= 50 else args.repeats
                ms = time_chunk(pol, seq, text, sampler, steps, reps)
                rows.append((name, bname, sampler, steps, ms))
                print(f"  {name:6s} {bname:5s} {sampler}-{steps:<3d} {ms:9.1f} ms", file=sys.stderr, flush=True)
    ref = next(r[4] for r in rows if r[:4] == ("paper", "torch", "ddpm", 100))
    cpu_steps = preset("cpu").diffusion.num_inference_steps
    default = next(r[4] for r in rows if (r[0], r[1]) == DEFAULT and r[2:4] == ("ddim", cpu_steps))
    lines = ["| preset | predicts | backend | sampler | steps | median ms / chunk | speedup vs paper |",
             "|---|---|---|---|---|---|---|"]
    for name, bname, sampler, steps, ms in rows:
        tag = " (paper config)" if (name, bname, sampler, steps) == ("paper", "torch", "ddpm", 100) else (
            " (our default)" if (name, bname) == DEFAULT and sampler == "ddim" and steps == cpu_steps else "")
        lines.append(f"| {name}{tag} | {preset(name).diffusion.prediction_type} | {bname} | {sampler} | {steps} | "
                     f"{ms:.1f} | {ref / ms:.1f}x |")
    table = "\n".join(lines)
    header = (f"One action chunk, torch {torch.__version__} with {args.threads} threads, onnxruntime with "
              f"{args.ort_threads} thread(s), "
              f"{os.cpu_count()} CPUs; medians of {args.repeats} runs ({args.paper_repeats} for 100-step rows).\n\n")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(header + table + "\n")
    plot(rows, ref, Path(args.out).with_suffix(".png"))
    print(header + table)
    print(f"speedup_vs_paper: {ref / default:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
