"""Offline evaluation of a policy on recorded episodes: how far its sampled action chunks are
from the demonstrated ones.

For every ``stride``-th training sequence of the given (held-out) episodes, the policy sees
the same observation history a trained policy sees in closed loop (``n_obs_steps`` focused
graphs, robot states, the skill text) and samples one chunk. Errors are mean squared errors in
the normalized action space of the policy (each action dimension scaled to [-1, 1] over the
training data), over the executed part of the chunk (``n_action_steps`` actions from the last
observation on) and over the whole horizon. This is not a success rate: it says whether the
denoiser reproduces the demonstrations, which is what a choice of network size or sampler
step count changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from cbfocus.policy.policy import FocusPolicy
from cbfocus.training.dataset import EpisodeStore, SequenceSampler, check_store_observation, with_joint_ref


@dataclass
class ChunkError:
    executed_mse: float   # over the n_action_steps executed actions
    horizon_mse: float    # over the whole predicted chunk
    chunks: int           # chunks sampled


def chunk_error(policy: FocusPolicy, store: EpisodeStore, episodes: Sequence[int], sampler: str | None = None,
                steps: int | None = None, stride: int = 4, batch_size: int = 128, seed: int = 0) -> ChunkError:
    cfg = policy.cfg
    check_store_observation(store, cfg)   # a points policy is scored on the points it is served, not on graphs
    data, ends = store.load_episodes(episodes)
    # raw states: relative chunks as trained (and a per-skill action space's absolute ones)
    seqs = SequenceSampler.for_policy(with_joint_ref(data, cfg, store.texts, policy.skill_texts), ends, cfg)
    rows = np.arange(0, len(seqs), max(1, int(stride)))
    sched = policy.schedulers.get(sampler or cfg.diffusion.sampler, int(steps or cfg.diffusion.num_inference_steps))
    text_table = policy.text_parts(store.texts)
    gen = torch.Generator().manual_seed(seed)
    To, start, n_exec = cfg.n_obs_steps, cfg.n_obs_steps - 1, cfg.n_action_steps
    sq_exec, sq_all = [], []
    for i in range(0, len(rows), batch_size):
        b = seqs.batch(rows[i:i + batch_size])
        B = len(b["state"])
        state_n = policy.normalizer.state.normalize(b["state"]).astype(np.float32)
        flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731 - (B, To, ...) -> (B * To, ...)
        feats = policy.backend.encode_graphs(flat(b["points"]), flat(b["node_mask"]), flat(b["roles"]),
                                             flat(b["edges"]), flat(state_n)).reshape(B, To, -1)
        cache = policy.backend.cond_cache(feats, state_n, text_table[b["text_id"]])  # text part per sequence
        pred = policy.sample(cache, sched, gen).numpy()
        target = policy.normalizer.normalize_chunks(b["action"], seqs.absolute_rows(rows[i:i + batch_size]))
        err = (pred - target) ** 2
        sq_exec.append(err[:, start:start + n_exec].mean(axis=(1, 2)))
        sq_all.append(err.mean(axis=(1, 2)))
    return ChunkError(float(np.concatenate(sq_exec).mean()), float(np.concatenate(sq_all).mean()), int(len(rows)))
