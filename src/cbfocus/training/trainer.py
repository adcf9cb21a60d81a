"""End-to-end training of node encoder, GAT, text projection and U-Net (or of the text projection
and U-Net alone, on the features of a frozen graph encoder).

AdamW, cosine schedule with linear warm-up (diffusers ``get_scheduler``), EMA of the weights
(diffusers ``EMAModel``), noise- or sample-prediction loss under a DDPM schedule. Progress bar
(tqdm), loss CSV and PNG curve, periodic checkpoints of the EMA weights, and a resumable
training state. Batches are drawn with a generator seeded by (seed, step), so a resumed
run sees the same batches as an uninterrupted one.

Under ``torchrun`` (``WORLD_SIZE`` > 1) the model (the denoiser alone, with a frozen graph
encoder) is wrapped in DistributedDataParallel (gloo on CPU, nccl on CUDA). ``batch_size``
stays the global batch: every process draws the same global batch, noise and timesteps, and
trains on its share of the rows, so the averaged gradient is the single-process one and the
run matches a one-process run of the same batch.
Rank 0 alone logs, keeps the EMA and writes checkpoints.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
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

from cbfocus.config import GATConfig, PolicyConfig, TrainConfig, UNetConfig, WorkspaceConfig
from cbfocus.graph.tensors import NUM_RELATIONS, edges_from_bits
from cbfocus.models.policy_net import Denoiser, FocusPolicyNet, check_history_growth, longer_history
from cbfocus.policies.registry import build_policy_net
from cbfocus.models.text import TextEncoder
from cbfocus.policy.checkpoint import save_checkpoint
from cbfocus.policy.diffusion import training_scheduler
from cbfocus.policy.normalizer import PolicyNormalizer, RangeNormalizer
from cbfocus.training.dataset import EpisodeStore, SequenceSampler, check_store_observation, with_joint_ref

STATE_FILE, STATE_JSON = "train_state.safetensors", "train_state.json"


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def diffusion_loss(model: torch.nn.Module, batch: dict[str, torch.Tensor], text_emb: torch.Tensor,
                   noise_sched, gen: torch.Generator | None = None, noise: torch.Tensor | None = None,
                   timesteps: torch.Tensor | None = None) -> torch.Tensor:
    """The whole network's loss on a batch of observation histories and action chunks; ``model``
    is a :class:`FocusPolicyNet` or its DistributedDataParallel wrapper (called through
    ``forward``, as DDP needs)."""
    def unet(noisy, t, _):
        return model(batch["points"], batch["node_mask"], batch["roles"], batch["edges"], batch["state"], text_emb, noisy, t)

    return denoising_loss(unet, None, batch["action"], noise_sched, gen, noise, timesteps)


def denoising_loss(unet, cond: torch.Tensor | None, action: torch.Tensor, noise_sched,
                   gen: torch.Generator | None = None, noise: torch.Tensor | None = None,
                   timesteps: torch.Tensor | None = None) -> torch.Tensor:
    """The U-Net's loss for normalized action chunks (B, H, A) under global conditioning (B, K):
    noise them at random DDPM timesteps, predict the noise (or the clean chunk). ``noise`` and
    ``timesteps``: drawn by the caller (else from ``gen``)."""
    if noise is None:
        noise = torch.randn(action.shape, generator=gen, device="cpu")
    if timesteps is None:
        timesteps = torch.randint(0, noise_sched.config.num_train_timesteps, (len(action),), generator=gen, device="cpu")
    noise, t = noise.to(action.device), timesteps.to(action.device)
    noisy = noise_sched.add_noise(action, noise, t)
    target = action if noise_sched.config.prediction_type == "sample" else noise
    return F.mse_loss(unet(noisy, t, cond).float(), target)


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """bf16 for ``precision`` "bf16", or for "auto" where the hardware multiplies in bf16; else None."""
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda":   # bf16 tensor cores from Ampere on (older GPUs emulate it)
        return torch.bfloat16 if torch.cuda.get_device_capability(device)[0] >= 8 else None
    return torch.bfloat16 if cpu_has_bf16() else None


def cpu_has_bf16() -> bool:
    """Native bf16 dot products (AVX512-BF16) or AMX tiles, from the CPU flags (Linux; elsewhere
    False): with AVX512 alone, oneDNN only emulates bf16, slower than float32."""
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return False
    return bool({"avx512_bf16", "amx_bf16"} & flags)


class Distributed:
    """This process's place under ``torchrun`` (world size 1 without it)."""

    def __init__(self, device: torch.device) -> None:
        import torch.distributed as dist

        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        self.main = self.rank == 0

    def device(self, device: torch.device) -> torch.device:
        if device.type == "cuda" and self.world > 1:
            torch.cuda.set_device(self.local_rank)
            return torch.device("cuda", self.local_rank)
        return device

    def rows(self, batch_size: int) -> slice:
        if batch_size % self.world:
            raise ValueError(f"the global batch {batch_size} must divide by the {self.world} processes")
        per = batch_size // self.world
        return slice(self.rank * per, (self.rank + 1) * per)

    def mean(self, value: torch.Tensor) -> float:
        """The mean over the processes of a scalar (the global batch's loss, for the log)."""
        if self.world > 1:
            import torch.distributed as dist

            value = value.clone()
            dist.all_reduce(value)
            value /= self.world
        return float(value)

    def close(self) -> None:
        import torch.distributed as dist

        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()


def make_optimizer(net: torch.nn.Module, lr: float, weight_decay: float, betas: tuple[float, float],
                   fused: bool = True) -> torch.optim.AdamW:
    """AdamW; ``fused``: one kernel over all parameters (CPU and CUDA), several times faster
    than the per-parameter loop on a model of many small tensors."""
    return torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay, betas=betas, fused=fused)


@torch.no_grad()
def with_graph_features(net: FocusPolicyNet, data: dict[str, np.ndarray], device: torch.device | str = "cpu",
                        batch: int = 512, progress: bool = False) -> dict[str, np.ndarray]:
    """``data`` (a loaded store, states normalized) with ``net``'s graph feature (T, G) of every
    observed frame (zeros elsewhere, never sampled) in place of the graphs' arrays; in float32,
    as a served policy computes them."""
    obs = np.flatnonzero(data["observed"])
    feats = np.zeros((len(data["state"]), net.cfg.gat.out_dim), np.float32)
    t = lambda a, dtype=None: torch.from_numpy(a if dtype is None else a.astype(dtype)).to(device)  # noqa: E731
    modes = [m.training for m in net.encoder_modules]
    for m in net.encoder_modules:
        m.eval()
    try:
        with torch.autocast(torch.device(device).type, enabled=False):
            for i in tqdm(range(0, len(obs), batch), desc="graph features", disable=not progress, dynamic_ncols=True):
                r = obs[i:i + batch]
                f = net.encode_graph(t(data["points"][r]), t(data["node_mask"][r]), t(data["roles"][r], np.int64),
                                     t(edges_from_bits(data["edge_bits"][r], NUM_RELATIONS)), t(data["state"][r]))
                feats[r] = f.float().cpu().numpy()
    finally:
        for m, mode in zip(net.encoder_modules, modes):
            m.train(mode)
    keep = {k: v for k, v in data.items() if k not in ("points", "node_mask", "roles", "edge_bits")}
    return {**keep, "feature": feats}


class Trainer:
    def __init__(self, store: EpisodeStore, cfg: PolicyConfig, tcfg: TrainConfig, out_dir: str | os.PathLike,
                 text_encoder: TextEncoder, progress: bool = True, episodes: Sequence[int] | None = None,
                 fresh: bool = False, init_from: str | os.PathLike | None = None, freeze_encoder: bool = False,
                 keep_normalizer: bool = False) -> None:
        """``episodes``: train on these episodes of the store only (default: all), e.g. to hold
        some out for :func:`cbfocus.training.evaluate.chunk_error`. ``fresh``: discard a training
        state in ``out_dir`` (rank 0 deletes it, the others wait). ``init_from``: a policy
        checkpoint whose weights the network starts from (fine-tuning, e.g. on a new data set);
        its architecture must be ``cfg``'s. The optimizer, the schedule and the normalizer start
        anew (the normalizer is fitted on this store); a training state in ``out_dir`` still wins
        on resume. ``freeze_encoder`` (with ``init_from``): keep that checkpoint's graph encoder
        (node encoder and GAT) and its state normalizer as they are, compute the graph feature of every
        observed frame once, and train the text projection and the U-Net on those features, the
        ones a policy with this encoder computes at serving time; a step then skips the
        PointNet and the GAT, forward and backward. ``keep_normalizer`` (with ``init_from``): keep
        that checkpoint's state and action scaling instead of fitting them on this store, so that
        frames outside the range it was trained on (an expert correction's start, where the
        policy drove) do not rescale every input and output the network has learned."""
        if freeze_encoder and init_from is None:
            raise ValueError("freeze_encoder needs init_from: the checkpoint whose graph encoder is kept")
        if keep_normalizer and init_from is None:
            raise ValueError("keep_normalizer needs init_from: the checkpoint whose normalizer is kept")
        if not tcfg.min_timestep < cfg.diffusion.num_train_timesteps:
            raise ValueError(f"min_timestep {tcfg.min_timestep} must be below num_train_timesteps "
                             f"{cfg.diffusion.num_train_timesteps}")
        check_store_observation(store, cfg)   # first: a store of another observation, said as such
        if store.max_nodes > cfg.gat.max_nodes or store.points_per_node != cfg.points_per_node:
            raise ValueError(f"store (max_nodes={store.max_nodes}, points={store.points_per_node}) does not fit "
                             f"the config (max_nodes={cfg.gat.max_nodes}, points={cfg.points_per_node})")
        if store.state_dim != cfg.state_dim or store.action_dim != cfg.action_dim:
            raise ValueError("store state/action dims differ from the config")
        if cfg.obs_stride % store.frame_stride:
            raise ValueError(f"the store was observed every {store.frame_stride} steps: the history spacing "
                             f"(obs_stride {cfg.obs_stride}) must be a multiple of it")
        self.cfg, self.tcfg, self.out = cfg, tcfg, Path(out_dir)
        self.dist = Distributed(pick_device(tcfg.device))
        if fresh and self.dist.main:
            shutil.rmtree(self.out, ignore_errors=True)
        self.out.mkdir(parents=True, exist_ok=True)
        self.dist.barrier()
        init = self._read_init(init_from) if init_from is not None else None
        self.frozen = bool(freeze_encoder)
        # the features come from the encoder of `init`: a saved state made otherwise cannot go on with them
        self.frozen_on = init.checkpoint_id if self.frozen else None
        self._check_saved_state()
        self.device = self.dist.device(pick_device(tcfg.device))
        self.amp = autocast_dtype(tcfg.precision, self.device)
        self.progress = progress and self.dist.main
        if episodes is None:
            data, ends = store.load(), store.episode_ends
        else:
            data, ends = store.load_episodes(episodes)
        self.relative = cfg.action_space == "relative"
        skill_texts = store.skill_texts(episodes)
        if self.relative:   # chunks offset from the newest frame's raw joints
            data = with_joint_ref(data, cfg, store.texts, skill_texts, store.texts_by_skill(episodes))
        if keep_normalizer:   # the start policy's scaling, nothing fitted on this store
            if init.config.action_space != cfg.action_space or \
                    (init.normalizer.absolute is None) != (not (self.relative and cfg.absolute_skills)):
                raise ValueError("keep_normalizer: the checkpoint's action spaces differ from this run's")
            self.normalizer = init.normalizer
        elif self.relative:   # fitted on every sequence's chunks
            chunks = SequenceSampler.for_policy(data, ends, cfg)
            every = np.arange(len(chunks))
            drawn, kept = chunks.chunks(every), chunks.absolute_rows(every)
            if cfg.absolute_skills and (kept.all() or not kept.any()):
                raise ValueError(f"absolute_skills {cfg.absolute_skills}: the store must hold both absolute and "
                                 "relative skills' sequences")
            self.normalizer = PolicyNormalizer(RangeNormalizer.fit(data["state"]), RangeNormalizer.fit(drawn[~kept]),
                                               RangeNormalizer.fit(drawn[kept]) if cfg.absolute_skills else None)
            del drawn
        else:
            self.normalizer = PolicyNormalizer.fit(data["state"], data["action"])
        if self.frozen and not keep_normalizer:   # the encoder reads normalized states: keep its scaling
            self.normalizer = PolicyNormalizer(init.normalizer.state, self.normalizer.action, self.normalizer.absolute)
        data["state"] = self.normalizer.state.normalize(data["state"])
        if not self.relative:   # relative chunks are normalized as they are drawn (each its own offset)
            data["action"] = self.normalizer.action.normalize(data["action"])
        self.texts = store.texts
        self.text_table = torch.as_tensor(text_encoder.encode(self.texts), dtype=torch.float32, device=self.device)
        torch.manual_seed(tcfg.seed)
        self.net = build_policy_net(cfg).to(self.device)
        if init is not None:
            weights = init.state_dict
            if init.config.n_obs_steps != cfg.n_obs_steps:
                weights = longer_history(weights, init.config, cfg)
            self.net.load_state_dict({k: v.to(self.device) for k, v in weights.items()})
        trained: torch.nn.Module = self.net
        if self.frozen:
            for m in self.net.encoder_modules:
                m.requires_grad_(False)
            data = with_graph_features(self.net, data, self.device, progress=self.progress)
            trained = Denoiser(self.net)
        self.sampler = SequenceSampler.for_policy(data, ends, cfg)
        self.model = trained   # what the loss runs: DDP's wrapper under torchrun
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.model = DistributedDataParallel(trained, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.ema = EMAModel(self.net.parameters(), power=tcfg.ema_power, foreach=True)
        self.opt = make_optimizer(trained, tcfg.lr, tcfg.weight_decay, tcfg.betas)
        self.lr_sched = get_scheduler("cosine", optimizer=self.opt, num_warmup_steps=tcfg.warmup_steps,
                                      num_training_steps=tcfg.num_steps)
        self.noise_sched = training_scheduler(cfg.diffusion)
        # the sequences of each skill text, for balance_skills
        seq_text = np.asarray(data["text_id"])[self.sampler.indices[:, 0]]
        self.groups = [np.flatnonzero(seq_text == k) for k in np.unique(seq_text)]
        self.step = 0
        self.meta = {"texts": self.texts, "skill_texts": skill_texts, "store": str(store.path), "segmenter": store.segmenter,
                     "observation": store.observation,
                     "episodes": store.n_episodes if episodes is None else [int(e) for e in episodes],
                     "train": json.loads(tcfg.model_dump_json()), "processes": self.dist.world,
                     "precision": str(self.amp).replace("torch.", "") if self.amp else "float32"}
        if init is not None:
            self.meta["init_from"] = {"checkpoint_id": init.checkpoint_id, "step": init.meta.get("step"),
                                      "store": init.meta.get("store"), "path": str(init_from),
                                      "frozen_encoder": self.frozen, "kept_normalizer": bool(keep_normalizer)}

    def _read_init(self, path: str | os.PathLike):
        """The policy checkpoint to start from, refused when its architecture is not this run's."""
        from cbfocus.policy.checkpoint import load_checkpoint

        ck = load_checkpoint(path)
        # What may differ: how it is served (not what it learned); the points per node, which
        # shape no weight (the PointNet pools over any number of points), so a run may fine-tune
        # on a store with another count and serves that count; and a longer history at the same
        # spacing, which starts from the shorter one's weights (:func:`longer_history`); and the
        # action space (and its absolute skills), which shapes no weight either (the run learns the new targets).
        free = {"diffusion": {"sampler", "num_inference_steps"}, "action_smoothing": True,
                "points_per_node": True, "n_obs_steps": True, "action_space": True,
                "absolute_skills": True}
        mine, theirs = self.cfg.model_dump(exclude=free), ck.config.model_dump(exclude=free)
        if self.cfg.n_obs_steps != ck.config.n_obs_steps:
            try:
                check_history_growth(ck.config, self.cfg)
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from None
        if mine != theirs:
            diff = sorted(k for k in mine if mine[k] != theirs.get(k))
            raise ValueError(f"{path}: its policy config differs from this run's in {', '.join(diff)}")
        return ck

    # ---- state ---------------------------------------------------------------------------
    def save_state(self) -> None:
        tensors = {f"net.{k}": v.detach().cpu().contiguous() for k, v in self.net.state_dict().items()}
        for i, p in enumerate(self.ema.shadow_params):
            tensors[f"ema.{i}"] = p.detach().cpu().contiguous()
        opt = self.opt.state_dict()
        for pid, st in opt["state"].items():
            for name, v in st.items():
                tensors[f"opt.{pid}.{name}"] = torch.as_tensor(v).detach().cpu().contiguous()
        doc = {"step": self.step, "ema_optimization_step": int(self.ema.optimization_step),
               "param_groups": opt["param_groups"], "frozen_encoder": self.frozen_on, **self._recipe()}
        tmp = self.out / (STATE_FILE + ".tmp")
        # the step and the optimizer's settings travel inside the tensor file: one atomic rename
        save_file(tensors, str(tmp), metadata={"train_state": json.dumps(doc)})
        os.replace(tmp, self.out / STATE_FILE)
        (self.out / STATE_JSON).write_text(json.dumps(doc))   # the same, readable

    def _saved_doc(self) -> dict | None:
        """The saved training state's step and settings (None: no state)."""
        if not (self.out / STATE_FILE).is_file():
            return None
        from safetensors import safe_open

        with safe_open(str(self.out / STATE_FILE), "pt") as f:
            meta = f.metadata() or {}
        if "train_state" in meta:
            return json.loads(meta["train_state"])
        if (self.out / STATE_JSON).is_file():   # a state written before the step moved into the file
            return json.loads((self.out / STATE_JSON).read_text())
        return None

    def _recipe(self) -> dict:
        """What a resumed run must share with the state it goes on from, beside the encoder setting:
        the policy type and its crop, the targets (the action space), the U-Net's FiLM conditioning
        and how batches and timesteps are drawn."""
        return {"action_space": self.cfg.action_space, "absolute_skills": list(self.cfg.absolute_skills),
                "cond_rank": self.cfg.unet.cond_rank,
                "step_embed_dim": self.cfg.unet.diffusion_step_embed_dim, "min_timestep": self.tcfg.min_timestep,
                "balance_skills": self.tcfg.balance_skills, "graph_encoder": self.cfg.gat.encoder,
                "relations": self.cfg.gat.relations, "type": self.cfg.type,
                "workspace": [list(self.cfg.workspace.lo), list(self.cfg.workspace.hi)]}

    def _check_saved_state(self) -> None:
        """Refuse to go on from a state made with another graph encoder setting, action space, FiLM
        conditioning or draw of batches and timesteps, before any work (a state saved before these were recorded
        ran with the defaults)."""
        doc = self._saved_doc()
        if doc is None:
            return
        unet, gat = UNetConfig.model_fields, GATConfig.model_fields
        defaults = {"graph_encoder": gat["encoder"].default, "relations": gat["relations"].default,
                    "action_space": PolicyConfig.model_fields["action_space"].default, "absolute_skills": [],
                    "cond_rank": unet["cond_rank"].default, "step_embed_dim": unet["diffusion_step_embed_dim"].default,
                    **{k: TrainConfig.model_fields[k].default for k in ("min_timestep", "balance_skills")},
                    "type": PolicyConfig.model_fields["type"].default,
                    "workspace": [list(WorkspaceConfig().lo), list(WorkspaceConfig().hi)]}
        differ = {k: (doc.get(k, defaults[k]), v) for k, v in self._recipe().items() if doc.get(k, defaults[k]) != v}
        if differ:
            what = ", ".join(f"{k} {a!r} (this run: {b!r})" for k, (a, b) in differ.items())
            raise ValueError(f"the training state in {str(self.out)!r} was trained with {what}: resume it the same "
                             "way, or start anew (--fresh)")
        saved = doc.get("frozen_encoder") or None
        if saved != self.frozen_on:
            how = lambda f: f"with the graph encoder of policy {f} frozen" if f else "end to end"  # noqa: E731
            raise ValueError(f"the training state in {str(self.out)!r} was trained {how(saved)}, this run would "
                             f"train {how(self.frozen_on)}: resume it the same way, or start anew (--fresh)")

    def load_state(self) -> bool:
        doc = self._saved_doc()
        if doc is None:
            return False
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
        ema_net = build_policy_net(self.cfg)
        ema_net.load_state_dict(self.net.state_dict())
        self.ema.copy_to(ema_net.parameters())
        path = self.out / name
        save_checkpoint(path, ema_net, self.cfg, self.normalizer, {**self.meta, "step": self.step})
        return path

    # ---- loop ----------------------------------------------------------------------------
    def _tensor_batch(self, b: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v).to(self.device) for k, v in b.items() if k != "text_id"}

    def draw(self, rng: np.random.Generator, gen: torch.Generator) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
        """A step's global batch: the sequences (in proportion to frames, or evenly over the skill
        texts with ``balance_skills``), the noise, and the timesteps from ``min_timestep`` up."""
        tc, T = self.tcfg, self.noise_sched.config.num_train_timesteps
        if tc.balance_skills:
            group = rng.integers(0, len(self.groups), size=tc.batch_size)
            within = rng.random(tc.batch_size)
            picks = np.array([self.groups[g][int(u * len(self.groups[g]))] for g, u in zip(group, within)], np.int64)
        else:
            picks = rng.integers(0, len(self.sampler), size=tc.batch_size)
        noise = torch.randn((tc.batch_size, self.cfg.horizon, self.cfg.action_dim), generator=gen)
        t = torch.randint(tc.min_timestep, T, (tc.batch_size,), generator=gen)
        return picks, noise, t

    def _loss(self, batch: dict[str, torch.Tensor], text: torch.Tensor, noise: torch.Tensor,
              t: torch.Tensor) -> torch.Tensor:
        if not self.frozen:
            return diffusion_loss(self.model, batch, text, self.noise_sched, noise=noise, timesteps=t)

        def unet(noisy, ts, _):
            return self.model(batch["feature"], batch["state"], text, noisy, ts)

        return denoising_loss(unet, None, batch["action"], self.noise_sched, noise=noise, timesteps=t)

    def train_step(self, rows: slice | None = None) -> float:
        """One optimizer step at :attr:`step` (then advanced): its batch drawn from the step's seed,
        forward, backward, AdamW, the schedule and the EMA; returns the loss (averaged over the
        processes). ``rows``: this process's rows of the global batch (default: its share)."""
        tc = self.tcfg
        rows = self.dist.rows(tc.batch_size) if rows is None else rows
        rng = np.random.default_rng([tc.seed, self.step])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        # the global batch's rows (the draw of SequenceSampler.sample), noise and timesteps, the
        # same in every process; each decodes only its own rows
        picks, noise, t = self.draw(rng, gen)
        nb = self.sampler.batch(picks[rows])
        if self.relative:
            nb["action"] = self.normalizer.normalize_chunks(nb["action"], self.sampler.absolute_rows(picks[rows]))
        batch = self._tensor_batch(nb)
        text = self.text_table[torch.from_numpy(nb["text_id"]).long().to(self.device)]
        with torch.autocast(self.device.type, dtype=self.amp or torch.float32, enabled=self.amp is not None):
            loss = self._loss(batch, text, noise[rows], t[rows])
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.lr_sched.step()
        if self.dist.main:
            self.ema.step(self.net.parameters())
        self.step += 1
        return self.dist.mean(loss.detach())

    def train(self, resume: bool = True, stop_at: int | None = None) -> Path:
        """Train to ``num_steps`` (resuming a saved state), or only to ``stop_at``: the state and
        policy at that step of the ``num_steps`` schedule, as an uninterrupted run passes it."""
        tc = self.tcfg
        end = tc.num_steps if stop_at is None else min(int(stop_at), tc.num_steps)
        if resume:
            self.load_state()
        main = self.dist.main
        log_path = self.out / "loss.csv"
        new_log = not log_path.exists() or self.step == 0
        logf = open(log_path, "w" if new_log else "a", newline="") if main else None
        writer = csv.writer(logf) if main else None
        if main and new_log:
            writer.writerow(["step", "loss", "lr", "elapsed_s"])
        rows = self.dist.rows(tc.batch_size)
        t0 = time.time()
        self.net.train()
        bar = tqdm(total=tc.num_steps, initial=self.step, desc="train", disable=not self.progress, dynamic_ncols=True)
        running = []
        try:
            while self.step < end:
                running.append(self.train_step(rows))
                if main and (self.step % tc.log_every == 0 or self.step == end):
                    writer.writerow([self.step, float(np.mean(running)), self.lr_sched.get_last_lr()[0],
                                     round(time.time() - t0, 2)])
                    logf.flush()
                    bar.set_postfix(loss=f"{np.mean(running):.4f}")
                    running = []
                bar.update(1)
                if main and self.step % tc.checkpoint_every == 0 and self.step < tc.num_steps:
                    self.save_state()
                    self.save_policy()
        finally:
            bar.close()
            if logf:
                logf.close()
        path = self.out / "checkpoint"
        if main:
            self.save_state()
            path = self.save_policy()
            plot_loss(log_path, self.out / "loss.png")
        self.dist.barrier()
        self.dist.close()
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
