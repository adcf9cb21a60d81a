"""End-to-end training of node encoder, GAT, text projection and U-Net.

AdamW, cosine schedule with linear warm-up (diffusers ``get_scheduler``), EMA of the weights
(diffusers ``EMAModel``), noise- or sample-prediction loss under a DDPM schedule. Progress bar
(tqdm), loss CSV and PNG curve, periodic checkpoints of the EMA weights, and a resumable
training state. Batches are drawn with a generator seeded by (seed, step), so a resumed
run sees the same batches as an uninterrupted one.
"""

from __future__ import annotations

import csv
import json
import os
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from diffusers.optimization import get_scheduler
from diffusers.training_utils import EMAModel
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from cbfocus.config import PolicyConfig, TrainConfig
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.models.text import TextEncoder
from cbfocus.policy.checkpoint import save_checkpoint
from cbfocus.policy.diffusion import training_scheduler
from cbfocus.policy.normalizer import PolicyNormalizer
from cbfocus.training.dataset import EpisodeStore, SequenceSampler

STATE_FILE, STATE_JSON = "train_state.safetensors", "train_state.json"


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def diffusion_loss(net: FocusPolicyNet, batch: dict[str, torch.Tensor], text_emb: torch.Tensor,
                   noise_sched, gen: torch.Generator | None = None) -> torch.Tensor:
    pts = batch["points"]
    B, To = pts.shape[:2]
    flat = lambda x: x.flatten(0, 1)  # noqa: E731
    gfeat = net.encode_graph(flat(pts), flat(batch["node_mask"]), flat(batch["roles"]), flat(batch["edges"]),
                             flat(batch["state"])).view(B, To, -1)
    cond = net.global_cond(gfeat, batch["state"], text_emb)
    return denoising_loss(net.unet, cond, batch["action"], noise_sched, gen)


def denoising_loss(unet: torch.nn.Module, cond: torch.Tensor, action: torch.Tensor, noise_sched,
                   gen: torch.Generator | None = None) -> torch.Tensor:
    """The U-Net's loss for normalized action chunks (B, H, A) under global conditioning (B, K):
    noise them at random DDPM timesteps, predict the noise (or the clean chunk)."""
    noise = torch.randn(action.shape, generator=gen, device="cpu").to(action.device)
    t = torch.randint(0, noise_sched.config.num_train_timesteps, (len(action),), generator=gen, device="cpu").to(action.device)
    noisy = noise_sched.add_noise(action, noise, t)
    target = action if noise_sched.config.prediction_type == "sample" else noise
    return F.mse_loss(unet(noisy, t, cond), target)


class Trainer:
    def __init__(self, store: EpisodeStore, cfg: PolicyConfig, tcfg: TrainConfig, out_dir: str | os.PathLike,
                 text_encoder: TextEncoder, progress: bool = True, episodes: Sequence[int] | None = None) -> None:
        """``episodes``: train on these episodes of the store only (default: all), e.g. to hold
        some out for :func:`cbfocus.training.evaluate.chunk_error`."""
        if store.max_nodes > cfg.gat.max_nodes or store.points_per_node != cfg.points_per_node:
            raise ValueError(f"store (max_nodes={store.max_nodes}, points={store.points_per_node}) does not fit "
                             f"the config (max_nodes={cfg.gat.max_nodes}, points={cfg.points_per_node})")
        if store.state_dim != cfg.state_dim or store.action_dim != cfg.action_dim:
            raise ValueError("store state/action dims differ from the config")
        self.cfg, self.tcfg, self.out = cfg, tcfg, Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.device = pick_device(tcfg.device)
        self.progress = progress
        if episodes is None:
            data, ends = store.load(), store.episode_ends
        else:
            data, ends = store.load_episodes(episodes)
        self.normalizer = PolicyNormalizer.fit(data["state"], data["action"])
        data["state"] = self.normalizer.state.normalize(data["state"])
        data["action"] = self.normalizer.action.normalize(data["action"])
        self.sampler = SequenceSampler.for_policy(data, ends, cfg)
        self.texts = store.texts
        self.text_table = torch.as_tensor(text_encoder.encode(self.texts), dtype=torch.float32, device=self.device)
        torch.manual_seed(tcfg.seed)
        self.net = FocusPolicyNet(cfg).to(self.device)
        self.ema = EMAModel(self.net.parameters(), power=tcfg.ema_power)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay, betas=tcfg.betas)
        self.lr_sched = get_scheduler("cosine", optimizer=self.opt, num_warmup_steps=tcfg.warmup_steps,
                                      num_training_steps=tcfg.num_steps)
        self.noise_sched = training_scheduler(cfg.diffusion)
        self.step = 0
        self.meta = {"texts": self.texts, "store": str(store.path),
                     "episodes": store.n_episodes if episodes is None else [int(e) for e in episodes],
                     "train": json.loads(tcfg.model_dump_json())}

    # ---- state ---------------------------------------------------------------------------
    def save_state(self) -> None:
        tensors = {f"net.{k}": v.detach().cpu().contiguous() for k, v in self.net.state_dict().items()}
        for i, p in enumerate(self.ema.shadow_params):
            tensors[f"ema.{i}"] = p.detach().cpu().contiguous()
        opt = self.opt.state_dict()
        for pid, st in opt["state"].items():
            for name, v in st.items():
                tensors[f"opt.{pid}.{name}"] = torch.as_tensor(v).detach().cpu().contiguous()
        tmp = self.out / (STATE_FILE + ".tmp")
        save_file(tensors, str(tmp))
        os.replace(tmp, self.out / STATE_FILE)
        doc = {"step": self.step, "ema_optimization_step": int(self.ema.optimization_step),
               "param_groups": opt["param_groups"]}
        (self.out / STATE_JSON).write_text(json.dumps(doc))

    def load_state(self) -> bool:
        if not (self.out / STATE_FILE).is_file() or not (self.out / STATE_JSON).is_file():
            return False
        doc = json.loads((self.out / STATE_JSON).read_text())
        t = load_file(str(self.out / STATE_FILE), device=str(self.device))
        self.net.load_state_dict({k[4:]: v for k, v in t.items() if k.startswith("net.")})
        for i, p in enumerate(self.ema.shadow_params):
            p.data.copy_(t[f"ema.{i}"])
        self.ema.optimization_step = doc["ema_optimization_step"]
        state: dict[int, dict[str, torch.Tensor]] = {}
        for k, v in t.items():
            if k.startswith("opt."):
                _, pid, name = k.split(".", 2)
                state.setdefault(int(pid), {})[name] = v.cpu() if name == "step" else v
        self.opt.load_state_dict({"state": state, "param_groups": doc["param_groups"]})
        self.step = int(doc["step"])
        with warnings.catch_warnings():  # replaying the schedule: no optimizer steps in between
            warnings.simplefilter("ignore", UserWarning)
            for _ in range(self.step):  # the LR schedule is a pure function of the step
                self.lr_sched.step()
        return True

    def save_policy(self, name: str = "checkpoint") -> Path:
        """The EMA weights as a policy checkpoint."""
        ema_net = FocusPolicyNet(self.cfg)
        ema_net.load_state_dict(self.net.state_dict())
        self.ema.copy_to(ema_net.parameters())
        path = self.out / name
        save_checkpoint(path, ema_net, self.cfg, self.normalizer, {**self.meta, "step": self.step})
        return path

    # ---- loop ----------------------------------------------------------------------------
    def _tensor_batch(self, b: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        dev = self.device
        return {"points": torch.from_numpy(b["points"]).to(dev), "node_mask": torch.from_numpy(b["node_mask"]).to(dev),
                "roles": torch.from_numpy(b["roles"]).to(dev), "edges": torch.from_numpy(b["edges"]).to(dev),
                "state": torch.from_numpy(b["state"]).to(dev), "action": torch.from_numpy(b["action"]).to(dev)}

    def train(self, resume: bool = True) -> Path:
        tc = self.tcfg
        if resume:
            self.load_state()
        log_path = self.out / "loss.csv"
        new_log = not log_path.exists() or self.step == 0
        logf = open(log_path, "w" if new_log else "a", newline="")
        writer = csv.writer(logf)
        if new_log:
            writer.writerow(["step", "loss", "lr", "elapsed_s"])
        t0 = time.time()
        self.net.train()
        bar = tqdm(total=tc.num_steps, initial=self.step, desc="train", disable=not self.progress, dynamic_ncols=True)
        running = []
        try:
            while self.step < tc.num_steps:
                rng = np.random.default_rng([tc.seed, self.step])
                gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
                nb = self.sampler.sample(rng, tc.batch_size)
                batch = self._tensor_batch(nb)
                text = self.text_table[torch.from_numpy(nb["text_id"]).long().to(self.device)]
                loss = diffusion_loss(self.net, batch, text, self.noise_sched, gen)
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                self.lr_sched.step()
                self.ema.step(self.net.parameters())
                self.step += 1
                running.append(loss.item())
                if self.step % tc.log_every == 0 or self.step == tc.num_steps:
                    writer.writerow([self.step, float(np.mean(running)), self.lr_sched.get_last_lr()[0],
                                     round(time.time() - t0, 2)])
                    logf.flush()
                    bar.set_postfix(loss=f"{np.mean(running):.4f}")
                    running = []
                bar.update(1)
                if self.step % tc.checkpoint_every == 0 and self.step < tc.num_steps:
                    self.save_state()
                    self.save_policy()
        finally:
            bar.close()
            logf.close()
        self.save_state()
        path = self.save_policy()
        plot_loss(log_path, self.out / "loss.png")
        return path


def plot_loss(csv_path: str | os.PathLike, png_path: str | os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(csv_path)))
    if not rows:
        return
    steps = [int(r["step"]) for r in rows]
    loss = [float(r["loss"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.plot(steps, loss, lw=1.5)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("denoising loss (MSE)")
    ax.set_title("training loss")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
