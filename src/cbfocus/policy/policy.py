"""``FocusPolicy``: observation history of scene graphs + sub-goal text -> action chunk."""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from cbfocus.config import PolicyConfig
from cbfocus.graph.scene_graph import SceneGraph
from cbfocus.graph.tensors import graph_arrays
from cbfocus.lru import LRU
from cbfocus.models.text import TextEncoder, make_text_encoder
from cbfocus.policies.registry import build_policy_net, get_policy_type
from cbfocus.policy.backends import OnnxBackend, TorchBackend, checkpoint_onnx_dir, export_onnx
from cbfocus.policy.checkpoint import CheckpointError, build_net, load_checkpoint
from cbfocus.policy.diffusion import SchedulerCache
from cbfocus.policy.info import ORACLE_MASKS, PolicyInfo, masks_of
from cbfocus.policy.normalizer import PolicyNormalizer


class PolicyInputError(ValueError):
    """Bad inputs to the policy (shapes, history length, sampler settings)."""


@dataclass
class ActionChunk:
    actions: np.ndarray        # (horizon, action_dim), unnormalized
    executable: np.ndarray     # (n_action_steps, action_dim): actions[T_o-1 : T_o-1+n_action_steps]
    sampler: str
    steps: int
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ChunkRequest:
    """One episode's call of :meth:`FocusPolicy.predict_from_features`."""
    features: np.ndarray       # (t, G) GAT features, oldest first
    states: np.ndarray         # (t, S) robot states
    text: str
    sampler: str | None = None
    steps: int | None = None
    seed: int | None = None


# the observations this class is given as scene graphs: the focused graph, or the whole scene's
# points as one node (cbfocus.graph.builder.ScenePointsBuilder)
GRAPH_OBSERVATIONS = ("graph", "points")


def check_graph_observation(cfg: PolicyConfig) -> None:
    """Raise :class:`CheckpointError` unless ``cfg``'s policy type is served an observation this
    class stacks as scene graphs (:data:`GRAPH_OBSERVATIONS`); a type of another observation
    (``rgb``) needs its own processor and is refused here rather than fed graphs."""
    obs = get_policy_type(cfg.type).observation
    if obs not in GRAPH_OBSERVATIONS:
        raise CheckpointError(f"a {cfg.type!r} policy is served {obs!r} observations; this policy class stacks "
                              f"scene graphs ({', '.join(GRAPH_OBSERVATIONS)}), so serve it with its own type's processor")


def smooth_joint_targets(actions: np.ndarray, width: int) -> np.ndarray:
    """``actions`` (horizon, action_dim) with every dimension but the last (the gripper) run
    through a binomial filter of ``width`` taps along the chunk, the ends repeated (``width`` 1:
    unchanged). The policy's joint targets jitter from step to step about ten times as much as
    the demonstrations' do; the filter keeps their course and drops that jitter."""
    if width == 1:
        return actions
    k = np.array([math.comb(width - 1, i) for i in range(width)], np.float64) / 2.0 ** (width - 1)
    r = width // 2
    joints = actions[:, :-1].astype(np.float64)
    padded = np.concatenate([np.repeat(joints[:1], r, 0), joints, np.repeat(joints[-1:], r, 0)])
    out = actions.copy()
    out[:, :-1] = sum(w * padded[i:i + len(actions)] for i, w in enumerate(k))
    return out


def stack_graphs(graphs: Sequence[SceneGraph], cfg: PolicyConfig) -> dict[str, np.ndarray]:
    """Pad to the largest graph of the batch, not to ``max_nodes``: padding costs PointNet time."""
    n = max(len(g.nodes) for g in graphs)
    if n > cfg.gat.max_nodes:
        raise ValueError(f"scene graph has {n} nodes, the model takes at most {cfg.gat.max_nodes}")
    arrs = [graph_arrays(g, n, cfg.points_per_node) for g in graphs]
    return {k: np.stack([a[k] for a in arrs]) for k in arrs[0]}


def skill_texts_of(meta: dict) -> dict[str, str]:
    """A checkpoint's ``{atomic skill: the text its demonstrations carried}`` (empty for a
    checkpoint trained before it was recorded, or on texts that name no skill)."""
    st = meta.get("skill_texts") or {}
    if not isinstance(st, dict) or not all(isinstance(k, str) and isinstance(v, str) and v.strip()
                                           for k, v in st.items()):
        raise CheckpointError("checkpoint meta 'skill_texts' must map skill names to non-empty texts")
    return dict(st)


class FocusPolicy:
    def __init__(self, cfg: PolicyConfig, normalizer: PolicyNormalizer, backend, text_encoder: TextEncoder | None = None,
                 checkpoint_id: str = "untrained", feature_cache: int = 64,
                 skill_texts: dict[str, str] | None = None, masks: str = ORACLE_MASKS, untrained: bool = False) -> None:
        """``text_encoder=None`` makes the configured one on first use (a graph-feature-only
        user never loads it). ``feature_cache``: GAT features kept by graph digest, so the
        previous frame of the observation history is not encoded again (0: off).
        ``skill_texts``: the text each atomic skill was trained with (the checkpoint's
        ``meta["skill_texts"]``), which the episode runner conditions on. ``masks``: the segmenter
        whose masks the training frames had (:func:`~cbfocus.policy.info.masks_of`); ``untrained``:
        seeded weights (:meth:`fresh`)."""
        self.cfg, self.normalizer, self.backend = cfg, normalizer, backend
        self._text_encoder = text_encoder
        self.checkpoint_id = checkpoint_id
        self.skill_texts = dict(skill_texts or {})
        self.masks, self.untrained = masks, untrained
        self._info: PolicyInfo | None = None
        # a per-skill action space: the sub-goal texts whose chunks are absolute joint positions
        missing = [k for k in cfg.absolute_skills if k not in self.skill_texts]
        if missing:
            raise CheckpointError(f"absolute_skills {missing} have no skill text: their chunks cannot be told apart")
        if cfg.absolute_skills and normalizer.absolute is None:
            raise CheckpointError("a per-skill action space needs the absolute chunks' normalizer")
        self.absolute_texts = {self.skill_texts[k] for k in cfg.absolute_skills}
        self.schedulers = SchedulerCache(cfg.diffusion)
        self._te_lock = threading.Lock()
        self.feature_cache = feature_cache
        self._features: LRU[np.ndarray] = LRU(feature_cache)
        self._text_parts: LRU[np.ndarray] = LRU(256)  # the text's share of the FiLM conditioning
        self.batcher = None                            # serve_batched

    @property
    def text_encoder(self) -> TextEncoder:
        with self._te_lock:
            if self._text_encoder is None:
                self._text_encoder = make_text_encoder(self.cfg.text)
            return self._text_encoder

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, backend: str = "torch", onnx_dir: str | None = None,
                        text_encoder: TextEncoder | None = None, device: str = "cpu") -> "FocusPolicy":
        """``backend="onnx"`` exports the checkpoint on first use into ``onnx_dir``, by default
        the cache folder ``$CBF_CACHE/onnx/<checkpoint_id>/`` (see
        :func:`~cbfocus.policy.backends.checkpoint_onnx_dir`); the checkpoint folder is only read."""
        ck = load_checkpoint(path)
        check_graph_observation(ck.config)
        if backend == "torch":
            be = TorchBackend(build_net(ck), device)
        elif backend == "onnx":
            be = OnnxBackend(checkpoint_onnx_dir(ck, onnx_dir))
        else:
            raise ValueError(f"unknown backend {backend!r}; choose torch or onnx")
        if text_encoder is not None and text_encoder.dim != ck.config.text.embed_dim:
            raise ValueError(f"text encoder gives {text_encoder.dim}-d embeddings, "
                             f"the checkpoint expects {ck.config.text.embed_dim}")
        return cls(ck.config, ck.normalizer, be, text_encoder, ck.checkpoint_id,
                   skill_texts=skill_texts_of(ck.meta), masks=masks_of(ck.meta))

    @classmethod
    def fresh(cls, preset_name: str = "cpu", backend: str = "torch", seed: int = 0, work_dir: str | None = None,
              text_encoder: TextEncoder | None = None, device: str = "cpu") -> "FocusPolicy":
        """An untrained policy with seeded weights: every process that asks for the same preset
        and seed gets the same weights (so separate graph and policy services agree)."""
        import tempfile

        from cbfocus.config import preset
        from cbfocus.policy.normalizer import RangeNormalizer

        cfg = preset(preset_name)
        torch.manual_seed(seed)
        net = build_policy_net(cfg).eval()
        ones = lambda n: RangeNormalizer(-np.ones(n, np.float32), np.ones(n, np.float32))  # noqa: E731
        norm = PolicyNormalizer(ones(cfg.state_dim), ones(cfg.action_dim))
        cid = f"fresh-{preset_name}-seed{seed}"
        if backend == "onnx":
            d = export_onnx(net, cfg, work_dir or tempfile.mkdtemp(prefix="cbfocus-fresh-"))
            be = OnnxBackend(d)
        else:
            be = TorchBackend(net, device)
        return cls(cfg, norm, be, text_encoder, cid, untrained=True)

    def info(self) -> PolicyInfo:
        """The policy as the policy service's ``/metadata`` describes it; made once (the episode
        runner asks for it on every step)."""
        if self._info is None:
            self._info = PolicyInfo.of(self.cfg, self.checkpoint_id, self.skill_texts, backend=self.backend.name,
                                       fresh=self.untrained, masks=self.masks)
        return self._info

    # ---- graph features (the graph service caches these per frame) ---------------------
    def graph_features(self, graphs: Sequence[SceneGraph]) -> np.ndarray:
        """(len(graphs), G) GAT features; each graph's robot_state is part of its node features."""
        return self._features_and_hits(graphs)[0]

    def graph_feature(self, graph: SceneGraph) -> tuple[np.ndarray, bool]:
        """One graph's GAT feature, and whether the feature cache held it."""
        feats, hits = self._features_and_hits([graph])
        return feats[0], hits[0]

    def _features_and_hits(self, graphs: Sequence[SceneGraph]) -> tuple[np.ndarray, list[bool]]:
        if not graphs:
            raise PolicyInputError("no graphs given")
        for g in graphs:
            if g.robot_state is None or g.robot_state.shape != (self.cfg.state_dim,):
                raise PolicyInputError(f"graph robot_state must have shape ({self.cfg.state_dim},)")
        if not self.feature_cache:
            return self._encode(graphs), [False] * len(graphs)
        keys = [g.digest() for g in graphs]
        found = self._features.get_many(keys)
        hits = [k in found for k in keys]
        missing = list(dict.fromkeys(k for k in keys if k not in found))
        if missing:
            first = {k: i for i, k in reversed(list(enumerate(keys)))}
            new = dict(zip(missing, self._encode([graphs[first[k]] for k in missing])))
            self._features.put_many(new)
            found.update(new)
        return np.stack([found[k] for k in keys]), hits

    def _encode(self, graphs: Sequence[SceneGraph]) -> np.ndarray:
        try:
            b = stack_graphs(graphs, self.cfg)
        except ValueError as exc:
            raise PolicyInputError(str(exc)) from None
        states = self.normalizer.state.normalize(np.stack([g.robot_state for g in graphs]))
        return self.backend.encode_graphs(b["points"], b["node_mask"], b["roles"], b["edges"], states)

    # ---- action chunks ------------------------------------------------------------------
    def _pad_history(self, x: np.ndarray) -> np.ndarray:
        To = self.cfg.n_obs_steps
        if len(x) >= To:
            return x[-To:]
        return np.concatenate([np.repeat(x[:1], To - len(x), axis=0), x], axis=0)

    def predict_from_features(self, features: np.ndarray, states: np.ndarray, text: str,
                              sampler: str | None = None, steps: int | None = None,
                              seed: int | None = None) -> ActionChunk:
        """features (t, G) and robot states (t, S) for the last t <= T_o frames (oldest first;
        a shorter history is padded by repeating its first frame). With :meth:`serve_batched`
        on, the call joins other threads' calls in one pass of the networks."""
        req = ChunkRequest(features, states, text, sampler, steps, seed)
        if self.batcher is not None:
            return self.batcher(req)
        return self.predict_many([req])[0]

    def serve_batched(self, max_batch: int) -> None:
        """Gather concurrent :meth:`predict_from_features` calls (other episodes' threads) into
        batches of at most ``max_batch`` (:class:`~cbfocus.policy.batching.MicroBatcher`); 1: off."""
        from cbfocus.policy.batching import MicroBatcher

        self.batcher = MicroBatcher(self.predict_many, max_batch, name="policy") if max_batch > 1 else None

    def _checked(self, r: ChunkRequest) -> ChunkRequest:
        cfg = self.cfg
        features = np.asarray(r.features, np.float32)
        states = np.asarray(r.states, np.float32)
        if features.ndim != 2 or features.shape[1] != cfg.gat.out_dim or len(features) == 0:
            raise PolicyInputError(f"features must have shape (t, {cfg.gat.out_dim}), got {features.shape}")
        if states.shape != (len(features), cfg.state_dim):
            raise PolicyInputError(f"states must have shape ({len(features)}, {cfg.state_dim}), got {states.shape}")
        if not (np.isfinite(features).all() and np.isfinite(states).all()):
            raise PolicyInputError("features or states contain NaN or inf")
        if not isinstance(r.text, str) or not r.text.strip():
            raise PolicyInputError("the sub-goal text must be a non-empty string")
        sampler = r.sampler or cfg.diffusion.sampler
        steps = int(r.steps or cfg.diffusion.num_inference_steps)
        try:
            self.schedulers.get(sampler, steps)
        except ValueError as exc:
            raise PolicyInputError(str(exc)) from None
        return ChunkRequest(features, states, r.text, sampler, steps, r.seed)

    def predict_many(self, requests: Sequence[ChunkRequest]) -> list[ActionChunk]:
        """Each request's chunk, as :meth:`predict_from_features` gives it alone, for several
        episodes in one pass of the conditioning and the denoiser: each draws its own initial
        noise (from its seed), and the batched samplers add none after it (DDIM). Requests of
        another sampler or step count form their own batch; DDPM's run one at a time, since its
        steps draw noise for the whole batch. A bad request raises :class:`PolicyInputError`."""
        reqs = [self._checked(r) for r in requests]
        out: list[ActionChunk | None] = [None] * len(reqs)
        groups: dict[tuple, list[int]] = {}
        for i, r in enumerate(reqs):
            key = (r.sampler, r.steps) if r.sampler == "ddim" else (r.sampler, r.steps, i)
            groups.setdefault(key, []).append(i)
        for idx in groups.values():
            for i, chunk in zip(idx, self._predict_group([reqs[i] for i in idx])):
                out[i] = chunk
        return out

    def _predict_group(self, reqs: list[ChunkRequest]) -> list[ActionChunk]:
        cfg = self.cfg
        t0 = time.perf_counter()
        sched = self.schedulers.get(reqs[0].sampler, reqs[0].steps)
        feats = np.stack([self._pad_history(r.features) for r in reqs])
        st = np.stack([self.normalizer.state.normalize(self._pad_history(r.states)) for r in reqs])
        tpart = self.text_parts([r.text for r in reqs])
        t1 = time.perf_counter()
        cache = self.backend.cond_cache(feats, st, tpart)
        t2 = time.perf_counter()
        gens = [torch.Generator().manual_seed(int(r.seed)) if r.seed is not None else None for r in reqs]
        noise = torch.cat([torch.randn((1, cfg.horizon, cfg.action_dim), generator=g) for g in gens])
        x = self.sample(cache, sched, gens[0] if len(reqs) == 1 else None, noise=noise)
        t3 = time.perf_counter()
        timings = {"text_ms": (t1 - t0) * 1e3, "cond_ms": (t2 - t1) * 1e3, "denoise_ms": (t3 - t2) * 1e3,
                   "batch": float(len(reqs))}
        chunks = []
        start = cfg.n_obs_steps - 1
        for r, xi in zip(reqs, x.numpy()):
            absolute = cfg.action_space == "absolute" or r.text in self.absolute_texts
            actions = self.normalizer.unnormalize_chunk(xi, absolute)
            if not absolute:   # offsets from the newest frame's joints: add them back
                J = cfg.action_dim - 1
                actions[:, :J] += r.states[-1, :J]
            actions = smooth_joint_targets(actions, cfg.action_smoothing)
            chunks.append(ActionChunk(actions, actions[start:start + cfg.n_action_steps], r.sampler, r.steps,
                                      dict(timings)))
        return chunks

    def text_parts(self, texts: Sequence[str]) -> np.ndarray:
        """(len(texts), K): each text's share of the FiLM conditioning, computed once per text."""
        found = self._text_parts.get_many(list(texts))
        missing = [t for t in dict.fromkeys(texts) if t not in found]
        if missing:
            new = dict(zip(missing, np.asarray(self.backend.text_part(self.text_encoder.encode(missing)), np.float32)))
            self._text_parts.put_many(new)
            found.update(new)
        return np.stack([found[t] for t in texts])

    def sample(self, cache, sched, gen: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The reverse diffusion: (B, horizon, action_dim) normalized action chunks for the
        conditioning ``cache`` (B, K) from the backend's ``cond_cache``, from ``noise`` (drawn
        from ``gen`` when not given)."""
        B = len(cache)
        x = noise if noise is not None else torch.randn((B, self.cfg.horizon, self.cfg.action_dim), generator=gen)
        for t in sched.timesteps:
            out = self.backend.denoise(x, torch.full((B,), int(t), dtype=torch.long), cache)
            x = sched.step(out.cpu(), int(t), x, generator=gen).prev_sample
        return x

    def predict(self, history: Sequence[SceneGraph], text: str, sampler: str | None = None,
                steps: int | None = None, seed: int | None = None) -> ActionChunk:
        """Observation history (oldest first, robot_state set on each graph) + sub-goal text."""
        if not history:
            raise PolicyInputError("the observation history is empty")
        hist = list(history)[-self.cfg.n_obs_steps:]
        t0 = time.perf_counter()
        feats = self.graph_features(hist)
        t1 = time.perf_counter()
        chunk = self.predict_from_features(feats, np.stack([g.robot_state for g in hist]), text, sampler, steps, seed)
        chunk.timings_ms["graph_ms"] = (t1 - t0) * 1e3
        return chunk
