"""Closed-loop success vs DDIM step count, noise vs clean-chunk prediction, on the synthetic
reach task (``cbfocus.training.synthetic``).

    python bench/synthetic_steps.py [--episodes 100] [--train-steps 1500]

For each prediction type, one focused ``tiny`` policy is trained on the same 100
demonstrations (the learning test's recipe) and run closed loop on the same ``--episodes``
scenes at 1, 2, 4 and 8 DDIM steps. This complements ``bench/denoiser_choice.py`` (offline error
on benchmark demonstrations) with a success rate. Ratios are to noise prediction at 8 steps, in
this process. Writes ``bench/results/synthetic_steps.md``; the last line printed is
``sample_success_at_2: <rate> epsilon_success_at_2: <rate>``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

from cbfocus.config import DiffusionConfig, TrainConfig
from cbfocus.models.text import make_text_encoder
from cbfocus.policy.policy import FocusPolicy
from cbfocus.training.synthetic import evaluate, make_dataset, task_config
from cbfocus.training.trainer import Trainer

PREDICTIONS = ("epsilon", "sample")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100, help="closed-loop episodes per setting")
    ap.add_argument("--demos", type=int, default=100)
    ap.add_argument("--train-steps", type=int, default=1500)
    ap.add_argument("--steps", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "synthetic_steps.md"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="cbfocus-synth-steps-"))
    tc = TrainConfig(num_steps=args.train_steps, batch_size=64, warmup_steps=50, lr=1e-3,
                     checkpoint_every=10**9, log_every=100)
    text_encoder = make_text_encoder(task_config().text)
    rows = {}
    for pred in PREDICTIONS:
        cfg = task_config(diffusion=DiffusionConfig(prediction_type=pred))
        store = make_dataset(str(work / f"data-{pred}"), args.demos, True, cfg, seed=0)
        ck = Trainer(store, cfg, tc, work / f"run-{pred}", text_encoder).train()
        policy = FocusPolicy.from_checkpoint(ck, text_encoder=text_encoder)
        for k in args.steps:
            rows[pred, k] = evaluate(policy, args.episodes, True, seed=1000, steps=k)
            print(f"  {pred:7s} DDIM-{k}: {rows[pred, k]}", file=sys.stderr, flush=True)
    ref = rows.get(("epsilon", 8)) or next(iter(rows.values()))
    lines = [f"Synthetic reach task, focused `tiny` policy, {args.demos} demonstrations, {args.train_steps} training "
             f"steps, {args.episodes} closed-loop episodes per row (the same scenes); ratios to noise prediction at "
             f"8 DDIM steps.", "",
             "| predicts | DDIM steps | success rate | median final distance (m) | success vs ref |",
             "|---|---|---|---|---|"]
    for (pred, k), r in rows.items():
        ratio = r["success_rate"] / ref["success_rate"] if ref["success_rate"] else float("nan")
        lines.append(f"| {'noise' if pred == 'epsilon' else 'clean chunk'} | {k} | {r['success_rate']:.2f} | "
                     f"{r['median_final_distance']:.4f} | {ratio:.2f}x |")
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)
    at2 = {p: rows.get((p, 2), {}).get("success_rate", float("nan")) for p in PREDICTIONS}
    print(f"sample_success_at_2: {at2['sample']:.2f} epsilon_success_at_2: {at2['epsilon']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
