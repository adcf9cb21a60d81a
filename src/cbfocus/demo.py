"""The main job of the library on its own: focus vs no focus on the synthetic reach task.

Builds both datasets, trains the same policy with and without focus (progress bars),
evaluates both in closed loop, and writes to ``--out``:

* ``results.md``: success rates and final distances;
* ``success.png``: the comparison as a bar chart; ``loss_{focus,nofocus}.png``: training curves;
* ``graph_focus.png`` / ``graph_nofocus.png``: top-down scene-graph pictures of one frame;
* ``rollout_focus.mp4`` / ``rollout_nofocus.mp4``: one evaluation episode each, top-down.

Usage: ``python -m cbfocus.demo [--out outputs/demo] [--steps 1500] [--episodes 100]``
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np
import torch

from cbfocus.config import TrainConfig
from cbfocus.graph.render import topdown_image
from cbfocus.models.text import make_text_encoder
from cbfocus.policy.policy import FocusPolicy
from cbfocus.training.synthetic import COLORS, ReachScene, evaluate, make_dataset, rollout, task_config
from cbfocus.training.trainer import Trainer


def rollout_video(policy: FocusPolicy, focus: bool, path: Path, seed: int = 7) -> float:
    """One evaluation episode (through the episode runner) drawn top-down, every object shown."""
    rng = np.random.default_rng(seed)
    scene = ReachScene.sample(rng)
    order = list(COLORS)
    frames = []

    def draw(s: ReachScene) -> None:
        full = s.graph(False, policy.cfg.points_per_node, rng, order)  # draw every object
        full.meta.sub_goal = s.text
        img = topdown_image(full, size=384, extent=0.5)
        cv2.putText(img, f"{'focus' if focus else 'no focus'}: {s.text}", (8, 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        frames.append(img)

    dist = rollout(policy, scene, focus, rng, order, on_step=draw)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 8, (384, 384))
    for f in frames:
        w.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    w.release()
    return dist


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="outputs/demo")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--eval-episodes", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    cfg = task_config()
    te = make_text_encoder(cfg.text)
    tc = TrainConfig(num_steps=args.steps, batch_size=64, warmup_steps=50, lr=1e-3, checkpoint_every=500, log_every=50)
    results = {}
    for focus in (True, False):
        tag = "focus" if focus else "nofocus"
        print(f"== {tag}: building {args.episodes} demonstrations", flush=True)
        store = make_dataset(str(out / f"data_{tag}"), args.episodes, focus, cfg, seed=0)
        rng = np.random.default_rng(3)
        g = ReachScene.sample(rng).graph(focus, cfg.points_per_node, rng)
        cv2.imwrite(str(out / f"graph_{tag}.png"), cv2.cvtColor(topdown_image(g), cv2.COLOR_RGB2BGR))
        print(f"== {tag}: training {args.steps} steps", flush=True)
        ck = Trainer(store, cfg, tc, out / f"run_{tag}", te).train()
        shutil.copy(out / f"run_{tag}" / "loss.png", out / f"loss_{tag}.png")
        pol = FocusPolicy.from_checkpoint(ck, text_encoder=te)
        results[tag] = evaluate(pol, args.eval_episodes, focus, seed=1000)
        rollout_video(pol, focus, out / f"rollout_{tag}.mp4")
        print(f"== {tag}: {results[tag]}", flush=True)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(4, 3.2), dpi=120)
    vals = [results["focus"]["success_rate"], results["nofocus"]["success_rate"]]
    ax.bar(["focused graph", "all objects"], vals, color=["tab:green", "tab:gray"])
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate")
    ax.set_title(f"reach the named cube ({args.eval_episodes} episodes)")
    for i, v in enumerate(vals):
        ax.text(i, v + 0.02, f"{v:.2f}", ha="center")
    fig.tight_layout()
    fig.savefig(out / "success.png")
    lines = ["| policy | success rate | median final distance (m) |", "|---|---|---|"]
    for tag, name in (("focus", "focused graph (gripper + named cube)"), ("nofocus", "no focus (all objects)")):
        r = results[tag]
        lines.append(f"| {name} | {r['success_rate']:.2f} | {r['median_final_distance']:.3f} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"outputs in {out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
