"""Training throughput of the ``cpu`` preset on the benchmark's data, and where a step's time goes.

    python bench/train_speed.py [--store data/skills.zarr] [--batch 64] [--steps 20] [--threads 2]

Batches are drawn from the store (``python -m cbfocus.sim dataset`` makes it; without one, random
points in the benchmark's shapes: 3 of 4 node slots present, 100 points each). Each variant runs
whole training steps of :class:`~cbfocus.training.trainer.Trainer`'s loss (sample a batch,
forward, backward, AdamW, EMA), interleaved round by round so that machine noise falls on all of
them alike; medians over the rounds. Per-stage times (sampling, PointNet, GAT + text + U-Net
forward, backward, optimizer, EMA) come from a separate profiled pass of each variant.

Variants, the first being the reference of the ratios:
  reference     the preset as it was: PointNet over every node slot, padded ones included
  skip-padding  PointNet over present nodes only (the graph feature is the same)
  fused         skip-padding, and AdamW and EMA updating all parameters with one fused call each
  fast          fused, with the forward and loss in bf16 autocast (the trainer's settings on a CPU
                with bf16 matrix units, ``precision: auto``)
  frozen        fast with the graph encoder frozen (``--freeze-encoder``): the text projection and
                U-Net train on graph features computed once per frame (that pass is timed apart)
  low-rank      fast with the U-Net's FiLM layers reading the condition through one shared map to
                256 entries and a 64-wide step embedding (``--cond-rank 256 --step-embed-dim 64``)
The last line is ``train_steps_per_s: <x>`` of the trainer's end-to-end settings (``fast``, what
``make train`` runs) with the ratio to the reference, then the frozen encoder's and the low-rank
FiLM's rates and ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from diffusers.training_utils import EMAModel

from cbfocus.config import preset
from cbfocus.models.policy_net import Denoiser, FocusPolicyNet
from cbfocus.policy.diffusion import training_scheduler
from cbfocus.training.dataset import EpisodeStore, SequenceSampler
from cbfocus.training.trainer import autocast_dtype, denoising_loss, make_optimizer, with_graph_features

VARIANTS = ("reference", "skip-padding", "fused", "fast", "frozen", "low-rank")
LOW_RANK = {"cond_rank": 256, "diffusion_step_embed_dim": 64}


def synthetic_data(cfg, frames: int = 4000) -> tuple[dict[str, np.ndarray], np.ndarray]:
    rng = np.random.default_rng(0)
    N, P = 4, cfg.points_per_node   # the benchmark store's node slots
    mask = np.zeros((frames, N), bool)
    mask[:, :3] = True
    data = {"points": rng.normal(0, 0.05, (frames, N, P, 3)).astype(np.float32) * mask[..., None, None],
            "node_mask": mask, "roles": np.tile(np.array([0, 1, 2, 0], np.int8), (frames, 1)),
            "edge_bits": rng.integers(0, 4, (frames, N, N)).astype(np.uint32),
            "state": rng.normal(size=(frames, cfg.state_dim)).astype(np.float32),
            "action": rng.uniform(-1, 1, (frames, cfg.action_dim)).astype(np.float32),
            "text_id": np.zeros(frames, np.int32), "observed": np.ones(frames, bool)}
    return data, np.arange(200, frames + 1, 200)


class Variant:
    def __init__(self, name: str, cfg, sampler: SequenceSampler, ends: np.ndarray, batch: int) -> None:
        torch.manual_seed(0)
        if name == "low-rank":
            cfg = cfg.model_copy(update={"unet": cfg.unet.model_copy(update=LOW_RANK)})
        self.name, self.cfg, self.sampler, self.batch = name, cfg, sampler, batch
        self.net = FocusPolicyNet(cfg)
        fused = name in ("fused", "fast", "frozen", "low-rank")
        self.amp = autocast_dtype("auto", torch.device("cpu")) if name in ("fast", "frozen", "low-rank") else None
        self.frozen = name == "frozen"
        trained = self.net
        if self.frozen:   # the trainer's frozen-encoder pass: graph features once, then the denoiser only
            for m in self.net.encoder_modules:
                m.requires_grad_(False)
            t0 = time.perf_counter()
            self.sampler = SequenceSampler.for_policy(with_graph_features(self.net, sampler.data, progress=True),
                                                      ends, cfg)
            self.feature_s = time.perf_counter() - t0
            trained = Denoiser(self.net)
        self.opt = make_optimizer(trained, 1e-4, 1e-6, (0.95, 0.999), fused=fused)
        self.ema = EMAModel(self.net.parameters(), power=0.75, foreach=fused)
        self.sched = training_scheduler(cfg.diffusion)
        self.text = torch.randn(batch, cfg.text.embed_dim)
        self.skip = name != "reference"
        self.rng = np.random.default_rng(1)

    def step(self, times: dict[str, list[float]] | None = None) -> None:
        def mark(key, t0):
            if times is not None:
                times.setdefault(key, []).append((time.perf_counter() - t0) * 1e3)
            return time.perf_counter()

        t = time.perf_counter()
        b = {k: torch.from_numpy(np.asarray(v)) for k, v in self.sampler.sample(self.rng, self.batch).items()}
        t = mark("sample", t)
        if self.frozen:
            with torch.autocast("cpu", dtype=self.amp or torch.float32, enabled=self.amp is not None):
                t = mark("pointnet+state forward", t)
                cond = self.net.global_cond(b["feature"], b["state"], self.text)
                loss = denoising_loss(self.net.unet, cond, b["action"], self.sched)
                t = mark("gat+text+unet forward", t)
            self._update(loss, t, mark)
            return
        B, To = b["points"].shape[:2]
        flat = lambda x: x.flatten(0, 1)  # noqa: E731
        net = self.net
        mask = flat(b["node_mask"])
        with torch.autocast("cpu", dtype=self.amp or torch.float32, enabled=self.amp is not None):
            x = net.node_encoder(flat(b["points"]), flat(b["roles"]).long(), flat(b["state"]), mask if self.skip else None)
            t = mark("pointnet+state forward", t)
            g = net.gat(x, flat(b["edges"]), mask).view(B, To, -1)
            cond = net.global_cond(g, b["state"], self.text)
            loss = denoising_loss(net.unet, cond, b["action"], self.sched)
            t = mark("gat+text+unet forward", t)
        self._update(loss, t, mark)

    def _update(self, loss, t, mark) -> None:
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        t = mark("backward", t)
        self.opt.step()
        t = mark("optimizer", t)
        self.ema.step(self.net.parameters())
        mark("ema", t)



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default="data/skills.zarr")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per variant and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="bench/results/train_speed.md")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if (Path(args.store) / "zarr.json").exists():
        store = EpisodeStore(args.store)
        cfg = preset("cpu", points_per_node=store.points_per_node)
        (data, ends), source = (store.load(), store.episode_ends), f"{args.store} ({store.n_episodes} episodes)"
    else:
        cfg = preset("cpu")
        (data, ends), source = synthetic_data(cfg), "random points (no store)"
    sampler = SequenceSampler.for_policy(data, ends, cfg)
    present = float(np.mean(sampler.data["node_mask"][sampler.obs_indices]))
    variants = [Variant(n, cfg, sampler, ends, args.batch) for n in VARIANTS]
    for v in variants:              # warm-up
        for _ in range(3):
            v.step()
    per_step: dict[str, list[float]] = {v.name: [] for v in variants}
    for _ in range(args.rounds):
        for v in variants:
            t0 = time.perf_counter()
            for _ in range(args.steps):
                v.step()
            per_step[v.name].append((time.perf_counter() - t0) / args.steps * 1e3)
    stages = {}
    for v in variants:
        times: dict[str, list[float]] = {}
        for _ in range(args.steps):
            v.step(times)
        stages[v.name] = {k: statistics.median(x) for k, x in times.items()}
    ms = {n: statistics.median(x) for n, x in per_step.items()}
    ref = ms["reference"]
    lines = [f"# Training step, `cpu` preset, batch {args.batch}, {args.threads} threads",
             "", f"Data: {source}; node slots present: {present:.2f}. Median of {args.rounds} interleaved rounds of "
             f"{args.steps} steps; stage times from a profiled pass.", "",
             "| variant | ms / step | steps / s | vs reference | " + " | ".join(stages["reference"]) + " |",
             "|---|---|---|---|" + "---|" * len(stages["reference"])]
    for n in VARIANTS:
        lines.append(f"| {n} | {ms[n]:.0f} | {1e3 / ms[n]:.2f} | {ref / ms[n]:.2f}x | "
                     + " | ".join(f"{stages[n][k]:.0f}" for k in stages["reference"]) + " |")
    frozen = variants[VARIANTS.index("frozen")]
    n_obs = int(np.sum(sampler.data["observed"]))
    lines += ["", f"The frozen encoder's one-off pass over the data: the graph features of {n_obs} observed frames in "
              f"{frozen.feature_s:.1f} s ({n_obs / frozen.feature_s:.0f} frames/s), before the first step."]
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)
    print(f"train_steps_per_s: {1e3 / ms['fast']:.2f} reference_steps_per_s: {1e3 / ref:.2f} "
          f"ratio: {ref / ms['fast']:.2f}x frozen_encoder_steps_per_s: {1e3 / ms['frozen']:.2f} "
          f"frozen_ratio: {ref / ms['frozen']:.2f}x low_rank_steps_per_s: {1e3 / ms['low-rank']:.2f} "
          f"low_rank_ratio: {ref / ms['low-rank']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
