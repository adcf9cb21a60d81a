"""Which denoiser should the ``cpu`` preset use? Quality vs latency of candidate U-Nets and
DDIM step counts, on demonstrations of the benchmark.

    python bench/denoiser_choice.py --store data/skills.zarr --skills put_into_bin take_out_of_bin \
        [--encoder-steps 1500] [--steps 2500]

1. The whole network of the ``cpu`` preset with the reference denoiser (``cpu-eps``: the
   preset's former noise-predicting U-Net) is trained end to end (``Trainer``) on the training
   split of the store (every ``--holdout``-th episode is held out).
2. Its node encoder, GAT and text projection are frozen, and the graph feature of every frame
   is computed once. Every candidate denoiser, the current one included, is then trained from
   scratch on these same features, with the same batches, for ``--steps`` steps (EMA weights).
   The candidates thus differ only in the denoiser; the graph encoder was shaped by the
   reference denoiser, which, if anything, favours the reference row.
3. Each candidate samples action chunks on the held-out episodes at several DDIM step counts
   (``cbfocus.training.evaluate.chunk_error``: MSE to the demonstrated chunk, normalized
   action units), and one chunk's latency is timed in ONNX Runtime (1 thread, the services'
   backend), median of ``--repeats``.

Ratios are to the reference row (``cpu-eps`` at 8 steps, the former default), measured in this
process. Writes
``bench/results/denoiser_choice.md``, ``.png`` and ``.json`` (every row; ``--replot`` redoes the
table, plot and choice from it, e.g. with another ``--tolerance``); the last line printed is
``choice: <name> steps: <n> executed_mse: <x> chunk_ms: <y>``: the fastest row whose held-out
error is within ``--tolerance`` of the best row's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from diffusers.optimization import get_scheduler
from diffusers.training_utils import EMAModel
from tqdm.auto import tqdm

from cbfocus.config import DiffusionConfig, TrainConfig, UNetConfig, preset
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.models.text import make_text_encoder
from cbfocus.policy.backends import OnnxBackend, TorchBackend, export_onnx
from cbfocus.policy.checkpoint import build_net, load_checkpoint
from cbfocus.policy.diffusion import training_scheduler
from cbfocus.policy.policy import FocusPolicy
from cbfocus.training.dataset import EpisodeStore, SequenceSampler
from cbfocus.training.evaluate import chunk_error
from cbfocus.training.trainer import Trainer, denoising_loss

REFERENCE = "cpu-eps"


@dataclass(frozen=True)
class Candidate:
    name: str
    down_dims: tuple[int, ...]
    prediction: str

    def config(self, base):
        return base.model_copy(update={
            "unet": UNetConfig(down_dims=self.down_dims),
            "diffusion": DiffusionConfig(prediction_type=self.prediction)})


CANDIDATES = (
    Candidate("cpu-eps", (64, 128, 256), "epsilon"),
    Candidate("cpu-sample", (64, 128, 256), "sample"),
    Candidate("half-eps", (32, 64, 128), "epsilon"),
    Candidate("half-sample", (32, 64, 128), "sample"),
    Candidate("two-level-sample", (32, 64), "sample"),
)


def frame_features(net: FocusPolicyNet, data: dict, normalizer, batch: int = 512) -> np.ndarray:
    """The frozen graph feature of every frame of ``data``."""
    from cbfocus.graph.tensors import NUM_RELATIONS, edges_from_bits

    out = []
    state_n = normalizer.state.normalize(data["state"])
    with torch.inference_mode():
        for i in range(0, len(state_n), batch):
            s = slice(i, i + batch)
            out.append(net.encode_graph(torch.from_numpy(data["points"][s]), torch.from_numpy(data["node_mask"][s]),
                                        torch.from_numpy(data["roles"][s].astype(np.int64)),
                                        torch.from_numpy(edges_from_bits(data["edge_bits"][s], NUM_RELATIONS)),
                                        torch.from_numpy(state_n[s])).numpy())
    return np.concatenate(out)


def train_denoiser(net: FocusPolicyNet, feats: np.ndarray, data: dict, ends: np.ndarray, normalizer, text_table,
                   steps: int, tc: TrainConfig, desc: str) -> FocusPolicyNet:
    """Train ``net.unet`` from scratch on frozen features; EMA weights copied in at the end."""
    cfg = net.cfg
    # the training windows and history spacing (indices only; only sequences whose history was observed)
    seqs = SequenceSampler.for_policy({k: data[k] for k in ("observed", "target") if k in data}, ends, cfg)
    state_n = torch.from_numpy(normalizer.state.normalize(data["state"]))
    action_n = torch.from_numpy(normalizer.action.normalize(data["action"]))
    feats_t, text_id = torch.from_numpy(feats), torch.from_numpy(data["text_id"].astype(np.int64))
    params = list(net.unet.parameters())
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay, betas=tc.betas)
    lr = get_scheduler("cosine", optimizer=opt, num_warmup_steps=min(tc.warmup_steps, steps // 10), num_training_steps=steps)
    ema = EMAModel(params, power=tc.ema_power)
    noise_sched = training_scheduler(cfg.diffusion)
    net.unet.train()
    for step in tqdm(range(steps), desc=desc, dynamic_ncols=True):
        rng = np.random.default_rng([tc.seed, step])  # the same batches for every candidate
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        rows = rng.integers(0, len(seqs), size=tc.batch_size)
        idx, obs = torch.from_numpy(seqs.indices[rows]), torch.from_numpy(seqs.obs_indices[rows])
        with torch.no_grad():
            cond = net.global_cond(feats_t[obs], state_n[obs], text_table[text_id[idx[:, 0]]])
        loss = denoising_loss(net.unet, cond, action_n[idx], noise_sched, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        lr.step()
        ema.step(params)
    ema.copy_to(params)
    return net.eval()


def chunk_ms(policy: FocusPolicy, steps: int, repeats: int) -> float:
    cfg = policy.cfg
    rng = np.random.default_rng(0)
    f = rng.normal(size=(cfg.n_obs_steps, cfg.gat.out_dim)).astype(np.float32)
    s = rng.normal(size=(cfg.n_obs_steps, cfg.state_dim)).astype(np.float32)
    text = "put the red cube into the bin"
    for _ in range(5):
        policy.predict_from_features(f, s, text, "ddim", steps, seed=0)
    ts = []
    for i in range(repeats):
        t = time.perf_counter()
        policy.predict_from_features(f, s, text, "ddim", steps, seed=i)
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True)
    ap.add_argument("--work", default=None, help="folder for the encoder run (default: a temp folder)")
    ap.add_argument("--encoder-steps", type=int, default=1500)
    ap.add_argument("--steps", type=int, default=2500, help="training steps of each candidate denoiser")
    ap.add_argument("--holdout", type=int, default=5, help="every k-th episode is held out")
    ap.add_argument("--skills", nargs="+", help="only the episodes of these skills (default: all)")
    ap.add_argument("--eval-steps", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--tolerance", type=float, default=0.25,
                    help="allowed relative excess of held-out MSE over the best row's")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "denoiser_choice"))
    ap.add_argument("--replot", action="store_true",
                    help="only redo the table, the plot and the choice from the --out .json of a previous run")
    args = ap.parse_args(argv)
    if 8 not in args.eval_steps:
        ap.error("--eval-steps must include 8 (the reference row)")
    if args.replot:
        doc = json.loads(Path(args.out).with_suffix(".json").read_text())
        for k, v in doc["args"].items():
            if k != "tolerance":  # the one setting a replot may change
                setattr(args, k, v)
        rows = [{**r, "dims": tuple(r["dims"])} for r in doc["rows"]]
        return decide(rows, args, {k: doc[k] for k in ("train", "held", "skills")})
    torch.set_num_threads(args.threads)

    store = EpisodeStore(args.store)
    eps = store.episodes_of(args.skills) if args.skills else list(range(store.n_episodes))
    held = [int(e) for i, e in enumerate(eps) if i % args.holdout == args.holdout - 1]
    train = [int(e) for i, e in enumerate(eps) if i % args.holdout != args.holdout - 1]
    base = preset("cpu", state_dim=store.state_dim, action_dim=store.action_dim, points_per_node=store.points_per_node)
    base = base.model_copy(update={"gat": base.gat.model_copy(update={"max_nodes": max(store.max_nodes, base.gat.max_nodes)})})
    text_encoder = make_text_encoder(base.text)
    work = Path(args.work or tempfile.mkdtemp(prefix="cbfocus-denoiser-"))

    # 1. the encoder: the current preset trained end to end
    tc = TrainConfig(num_steps=args.encoder_steps, checkpoint_every=10**9)
    reference = next(c for c in CANDIDATES if c.name == REFERENCE)
    trainer = Trainer(store, reference.config(base), tc, work / "encoder", text_encoder, episodes=train)
    ck = load_checkpoint(trainer.train(resume=True))
    encoder_net = build_net(ck)
    normalizer = ck.normalizer
    data, ends = store.load_episodes(train)
    feats = frame_features(encoder_net, data, normalizer)
    text_table = torch.from_numpy(text_encoder.encode(store.texts)).float()  # net.global_cond projects it

    # 2 + 3. every candidate denoiser on the frozen features
    rows = []
    for c in CANDIDATES:
        cfg = c.config(base)
        torch.manual_seed(0)
        net = FocusPolicyNet(cfg)
        frozen = {k: v for k, v in encoder_net.state_dict().items() if not k.startswith("unet.")}
        net.load_state_dict(frozen, strict=False)
        for p in net.parameters():
            p.requires_grad_(False)
        for p in net.unet.parameters():
            p.requires_grad_(True)
        net = train_denoiser(net, feats, data, ends, normalizer, text_table, args.steps,
                             TrainConfig(), desc=f"denoiser {c.name}")
        quality = FocusPolicy(cfg, normalizer, TorchBackend(net), text_encoder, c.name)
        onnx = FocusPolicy(cfg, normalizer, OnnxBackend(export_onnx(net, cfg, work / f"onnx-{c.name}")), text_encoder, c.name)
        for k in args.eval_steps:
            err = chunk_error(quality, store, held, "ddim", k, stride=args.stride)
            rows.append({"name": c.name, "dims": c.down_dims, "prediction": c.prediction, "steps": k,
                         "executed_mse": err.executed_mse, "horizon_mse": err.horizon_mse, "chunks": err.chunks,
                         "chunk_ms": chunk_ms(onnx, k, args.repeats)})
            print(rows[-1], flush=True)

    return decide(rows, args, meta={"train": train, "held": held, "skills": sorted({store.episodes[e]["skill"] for e in eps})})


def decide(rows, args, meta) -> int:
    ref = next(r for r in rows if r["name"] == REFERENCE and r["steps"] == 8)
    best = min(r["executed_mse"] for r in rows)
    ok = [r for r in rows if r["executed_mse"] <= best * (1 + args.tolerance)]
    choice = min(ok, key=lambda r: r["chunk_ms"])
    write(rows, ref, best, choice, args, meta)
    print(f"choice: {choice['name']} steps: {choice['steps']} executed_mse: {choice['executed_mse']:.4f} "
          f"chunk_ms: {choice['chunk_ms']:.2f}")
    return 0


def write(rows, ref, best, choice, args, meta) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"args": {k: getattr(args, k) for k in ("encoder_steps", "steps", "holdout", "stride", "repeats", "tolerance")},
           **meta, "rows": [{**r, "dims": list(r["dims"])} for r in rows]}
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    skills, held, train = meta["skills"], meta["held"], meta["train"]
    lines = [
        f"Denoiser candidates for the `cpu` preset, trained on {len(train)} demonstrations ({', '.join(skills)}), "
        f"evaluated on {len(held)} held-out ones. Encoder: the preset with `{REFERENCE}` trained end to end for "
        f"{args.encoder_steps} steps, then frozen; each denoiser trained from scratch on its features for "
        f"{args.steps} steps (batch 64, same batches). MSE in normalized action units (range [-1, 1]) to the "
        f"demonstrated chunk, over the executed actions and the whole horizon; chunk latency: ONNX Runtime, "
        f"1 thread, median of {args.repeats}. Ratios to `{REFERENCE}` at 8 DDIM steps.",
        "",
        "| denoiser | U-Net dims | predicts | DDIM steps | executed MSE | horizon MSE | MSE vs ref | chunk ms | ms vs ref |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        mark = " **(choice)**" if r is choice else ""
        lines.append(f"| {r['name']}{mark} | {list(r['dims'])} | {r['prediction']} | {r['steps']} | "
                     f"{r['executed_mse']:.4f} | {r['horizon_mse']:.4f} | {r['executed_mse'] / ref['executed_mse']:.2f}x | "
                     f"{r['chunk_ms']:.2f} | {r['chunk_ms'] / ref['chunk_ms']:.2f}x |")
    lines += ["", f"Choice (the fastest row within {args.tolerance:.0%} of the best executed MSE, {best:.4f}): "
              f"`{choice['name']}` at {choice['steps']} DDIM steps."]
    text = "\n".join(lines) + "\n"
    out.with_suffix(".md").write_text(text)
    sys.stdout.write(text)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for name in dict.fromkeys(r["name"] for r in rows):
        rs = [r for r in rows if r["name"] == name]
        ax.plot([r["chunk_ms"] for r in rs], [r["executed_mse"] for r in rs], "o-", label=name)
        for r in rs:
            ax.annotate(str(r["steps"]), (r["chunk_ms"], r["executed_mse"]), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
    ax.axhline(best * (1 + args.tolerance), color="grey", ls="--", lw=1, label=f"best + {args.tolerance:.0%}")
    ax.set_xlabel("one action chunk, ms (ONNX Runtime, 1 thread)")
    ax.set_ylabel("held-out executed-action MSE")
    ax.set_yscale("log")
    ax.set_title("denoiser candidates (labels: DDIM steps)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"))
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
