"""The shipped policy's chunks with their joint targets smoothed, on recorded observation histories.

    python results/try-chunk-smoothing/offline.py checkpoints/cbf-cpu-13skills data/skills.zarr \
        > results/try-chunk-smoothing/offline.json

Histories: every 8th training sequence of three demonstrations per skill (the 1st, 51st and 100th
of each skill in the store), one noise seed (the chunks barely depend on it:
``results/try-ddim-steps/spread.json``). Per filter (``cbfocus.policy.policy.smooth_joint_targets``
and two box filters for comparison), in the policy's normalized action units, over the executed
part of the chunk: the joints' mean squared error to the demonstrated chunk, the same for the
first executed action alone, and the mean absolute second difference of the joint targets along
the chunk (jitter; the demonstrations' own beside it). These are training demonstrations: the
numbers compare filters, they are not a held-out error.
"""

import json
import sys

import numpy as np
import torch

from cbfocus.policy.policy import FocusPolicy
from cbfocus.training.dataset import EpisodeStore, SequenceSampler


def box(chunk: np.ndarray, width: int) -> np.ndarray:
    r = width // 2
    j = chunk[:, :, :-1]
    padded = np.concatenate([np.repeat(j[:, :1], r, 1), j, np.repeat(j[:, -1:], r, 1)], 1)
    out = chunk.copy()
    out[:, :, :-1] = sum(padded[:, i:i + chunk.shape[1]] for i in range(width)) / width
    return out


def main(checkpoint: str, store_path: str) -> dict:
    from cbfocus.policy.policy import smooth_joint_targets

    torch.set_num_threads(1)
    policy = FocusPolicy.from_checkpoint(checkpoint, backend="torch")
    store = EpisodeStore(store_path)
    by_skill: dict[str, list[int]] = {}
    for i, e in enumerate(store.episodes):
        by_skill.setdefault(e["skill"], []).append(i)
    episodes = [ids[k] for ids in by_skill.values() for k in (0, 50, 99) if k < len(ids)]
    cfg = policy.cfg
    data, ends = store.load_episodes(episodes)
    seqs = SequenceSampler.for_policy(data, ends, cfg)
    b = seqs.batch(np.arange(0, len(seqs), 8))
    B, To = len(b["state"]), cfg.n_obs_steps
    state_n = policy.normalizer.state.normalize(b["state"]).astype(np.float32)
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
    feats = policy.backend.encode_graphs(flat(b["points"]), flat(b["node_mask"]), flat(b["roles"]), flat(b["edges"]),
                                         flat(state_n)).reshape(B, To, -1)
    cache = policy.backend.cond_cache(feats, state_n, policy.text_parts(store.texts)[b["text_id"]])
    s0, n = To - 1, cfg.n_action_steps
    target = policy.normalizer.action.normalize(b["action"])[:, s0:s0 + n]
    sampled = policy.sample(cache, policy.schedulers.get("ddim", 1), torch.Generator().manual_seed(0)).numpy()
    jitter = lambda x: float(np.abs(np.diff(x[..., :-1], 2, axis=-2)).mean())  # noqa: E731
    out = {"checkpoint": checkpoint, "chunks": int(B), "demonstrations_jitter": jitter(target)}
    filters = {"none": lambda c: c}
    for w in (3, 5, 7):
        filters[f"binomial_{w}"] = lambda c, w=w: np.stack([smooth_joint_targets(x, w) for x in c])
    for w in (3, 5):
        filters[f"box_{w}"] = lambda c, w=w: box(c, w)
    for name, f in filters.items():
        p = f(sampled)[:, s0:s0 + n]
        err = (p - target) ** 2
        out[name] = {"joints_mse": float(err[..., :-1].mean()), "first_action_joints_mse": float(err[:, 0, :-1].mean()),
                     "jitter": jitter(p)}
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2]), indent=1))
