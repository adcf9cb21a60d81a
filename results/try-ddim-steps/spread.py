"""The shipped policy's chunks at 1, 2, 4 and 8 DDIM steps on recorded observation histories.

    python results/try-ddim-steps/spread.py checkpoints/cbf-cpu-13skills data/skills.zarr \
        > results/try-ddim-steps/spread.json

Histories: every 16th training sequence of two demonstrations per skill (the 1st and the 51st of
each skill in the store), each sampled with 4 noise seeds. Per step count, in the policy's
normalized action units ([-1, 1] over the training data), over the executed part of the chunk:
the standard deviation across the noise seeds (how much the noise decides), the mean squared
error to the demonstrated chunk for the joints and for the gripper, and the mean absolute second
difference of the joint targets along the chunk (jitter; the demonstrations' own beside it).
These are training demonstrations: the numbers compare step counts, they are not a held-out error.
"""

import json
import sys

import numpy as np
import torch

from cbfocus.policy.policy import FocusPolicy
from cbfocus.training.dataset import EpisodeStore, SequenceSampler


def main(checkpoint: str, store_path: str) -> dict:
    torch.set_num_threads(1)
    policy = FocusPolicy.from_checkpoint(checkpoint, backend="torch")
    store = EpisodeStore(store_path)
    by_skill: dict[str, list[int]] = {}
    for i, e in enumerate(store.episodes):
        by_skill.setdefault(e["skill"], []).append(i)
    episodes = [ids[k] for ids in by_skill.values() for k in (0, 50) if k < len(ids)]
    cfg = policy.cfg
    data, ends = store.load_episodes(episodes)
    seqs = SequenceSampler.for_policy(data, ends, cfg)
    b = seqs.batch(np.arange(0, len(seqs), 16))
    B, To = len(b["state"]), cfg.n_obs_steps
    state_n = policy.normalizer.state.normalize(b["state"]).astype(np.float32)
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
    feats = policy.backend.encode_graphs(flat(b["points"]), flat(b["node_mask"]), flat(b["roles"]), flat(b["edges"]),
                                         flat(state_n)).reshape(B, To, -1)
    cache = policy.backend.cond_cache(feats, state_n, policy.text_parts(store.texts)[b["text_id"]])
    s0, n = To - 1, cfg.n_action_steps
    target = policy.normalizer.action.normalize(b["action"])[:, s0:s0 + n]
    jitter = lambda x: float(np.abs(np.diff(x[..., :-1], 2, axis=-2)).mean())  # noqa: E731
    out = {"checkpoint": checkpoint, "chunks": int(B), "noise_seeds": 4, "demonstrations_jitter": jitter(target)}
    for steps in (1, 2, 4, 8):
        sched = policy.schedulers.get("ddim", steps)
        p = np.stack([policy.sample(cache, sched, torch.Generator().manual_seed(k)).numpy()[:, s0:s0 + n]
                      for k in range(4)])
        err = (p - target[None]) ** 2
        out[f"ddim_{steps}"] = {"std_across_noise": float(p.std(axis=0).mean()),
                                "joints_mse": float(err[..., :-1].mean()), "gripper_mse": float(err[..., -1].mean()),
                                "jitter": jitter(p)}
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2]), indent=1))
