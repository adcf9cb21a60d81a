"""Episode store of scene-graph frames (zarr) and the sequence sampler.

Why zarr: it is what Diffusion Policy's replay buffer uses, it appends episode by episode
without rewriting, it is chunked and compressed, and any zarr reader can open the data
without this library. Layout of one store (a zarr v3 group)::

    points     (T, N, P, 3) float32   node points, zero padded to N nodes
    node_mask  (T, N)       bool
    roles      (T, N)       int8      index into cbfocus.graph.scene_graph.ROLES
    edge_bits  (T, N, N)    uint32    bit r of [s, d] set iff "node s <RELATIONS[r]> node d"
    state      (T, S)       float32   robot joint state
    action     (T, A)       float32   action taken at that frame
    text_id    (T,)         int32     index into attrs["texts"] (the skill description)
    observed   (T,)         bool      the frame was seen by the camera (its graph is stored)
    attrs: format, max_nodes, points_per_node, state_dim, action_dim, texts, frame_stride,
           episode_ends (cumulative frame counts), episodes (per-episode skill, seed, node names,
           and ``first_target`` where the episode's first frames are history only), segmenter
           (what made the masks; absent: the oracle), observation (focused graphs, or the whole
           scene's points in a workspace box; absent: graphs)

Every control step of a demonstration is a frame (its action and robot state), but only the
observed ones hold a graph: conversion may render every k-th step only (``frame_stride``), as
serving looks at the scene only when it asks for a new action chunk. The sampler then starts
sequences only at observed frames whose whole history is observed.

An expert correction (:mod:`cbfocus.sim.corrections`) begins with frames of the policy's own
driving, kept as the history of its first chunks: its episode's ``first_target`` is the frame the
expert's actions start at, and no training sequence's current frame lies before it (``load``
then adds a ``target`` field, (T,) bool, false on those frames).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import zarr

from cbfocus.graph.scene_graph import SceneGraph
from cbfocus.graph.tensors import NUM_RELATIONS, edge_bits, edges_from_bits, graph_arrays

if TYPE_CHECKING:
    from cbfocus.config import PolicyConfig

STORE_FORMAT = "cbfocus-episodes-v2"
OLD_FORMATS = ("cbfocus-episodes-v1",)   # read as every frame observed
FIELDS = ("points", "node_mask", "roles", "edge_bits", "state", "action", "text_id", "observed")


@dataclass
class Frame:
    graph: SceneGraph | None   # focused graph (its robot_state is the frame's state); None: not observed
    action: np.ndarray         # (A,)
    text: str                  # the sub-goal / atomic-skill description
    state: np.ndarray | None = None   # the robot state of an unobserved frame


@dataclass
class EpisodeInfo:
    skill: str
    seed: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class EpisodeStore:
    """Append-only episode store. Open an existing store or create one with the dims."""

    def __init__(self, path: str | os.PathLike, mode: str = "r", *, max_nodes: int | None = None,
                 points_per_node: int | None = None, state_dim: int | None = None, action_dim: int | None = None) -> None:
        self.path = Path(path)
        exists = (self.path / "zarr.json").exists()
        if mode == "r" and not exists:
            raise FileNotFoundError(f"no episode store at {str(self.path)!r}")
        self.root = zarr.open_group(str(self.path), mode="r" if mode == "r" else "a")
        if not exists:
            if None in (max_nodes, points_per_node, state_dim, action_dim):
                raise ValueError("a new store needs max_nodes, points_per_node, state_dim and action_dim")
            N, P, S, A = int(max_nodes), int(points_per_node), int(state_dim), int(action_dim)
            spec = {"points": ((0, N, P, 3), "float32", (256, N, P, 3)), "node_mask": ((0, N), "bool", (4096, N)),
                    "roles": ((0, N), "int8", (4096, N)), "edge_bits": ((0, N, N), "uint32", (4096, N, N)),
                    "state": ((0, S), "float32", (4096, S)), "action": ((0, A), "float32", (4096, A)),
                    "text_id": ((0,), "int32", (4096,)), "observed": ((0,), "bool", (4096,))}
            for name, (shape, dtype, chunks) in spec.items():
                self.root.create_array(name, shape=shape, dtype=dtype, chunks=chunks)
            self.root.attrs.update({"format": STORE_FORMAT, "max_nodes": N, "points_per_node": P, "state_dim": S,
                                    "action_dim": A, "texts": [], "episode_ends": [], "episodes": []})
        elif self.root.attrs.get("format") not in (STORE_FORMAT, *OLD_FORMATS):
            raise ValueError(f"{str(self.path)!r} is not a {STORE_FORMAT} store")
        elif self.root.attrs.get("format") != STORE_FORMAT and mode != "r":
            raise ValueError(f"{str(self.path)!r} is a {self.root.attrs['format']} store: open it read-only, or convert again")
        a = self.root.attrs
        self.max_nodes, self.points_per_node = int(a["max_nodes"]), int(a["points_per_node"])
        self.state_dim, self.action_dim = int(a["state_dim"]), int(a["action_dim"])

    @property
    def frame_stride(self) -> int:
        """Every how many steps a frame was observed (1: every step)."""
        return int(self.root.attrs.get("frame_stride", 1))

    def set_frame_stride(self, stride: int) -> None:
        have = self.root.attrs.get("frame_stride")
        if have is not None and int(have) != int(stride):
            raise ValueError(f"{str(self.path)!r} was observed every {have} steps, not {stride}")
        self.root.attrs["frame_stride"] = int(stride)

    @property
    def segmenter(self) -> dict[str, Any]:
        """What segmented the frames: ``{"name": "oracle"}`` (the simulator's ids, the default of a
        store that does not say), or the learned segmenter's ``name``, ``checkpoint`` and ``weights`` digest."""
        return dict(self.root.attrs.get("segmenter") or {"name": "oracle"})

    def check_segmenter(self, segmenter: dict[str, Any]) -> None:
        """Refuse ``segmenter`` (a record as :attr:`segmenter` gives it) where the store holds another one's frames."""
        key = lambda d: (d.get("name"), d.get("weights"))  # noqa: E731
        if self.n_episodes and key(self.segmenter) != key(segmenter):
            raise ValueError(f"{str(self.path)!r} holds frames segmented by {self.segmenter}, not by {dict(segmenter)}: "
                             "use another store")

    @property
    def observation(self) -> dict[str, Any]:
        """What the frames' graphs are: ``{"kind": "graph"}`` (focused scene graphs, the default of a
        store that does not say) or ``{"kind": "points", "lo": [...], "hi": [...]}`` (one node of the
        whole scene's points inside that workspace box: :class:`~cbfocus.graph.builder.ScenePointsBuilder`)."""
        return dict(self.root.attrs.get("observation") or {"kind": "graph"})

    def set_observation(self, observation: dict[str, Any]) -> None:
        """Record what the frames' graphs are; a store holds one observation's frames only."""
        if self.n_episodes and self.observation != dict(observation):
            raise ValueError(f"{str(self.path)!r} holds {self.observation} frames, not {dict(observation)}: "
                             "use another store")
        self.root.attrs["observation"] = dict(observation)

    def set_segmenter(self, segmenter: dict[str, Any]) -> None:
        """Record what segmented the frames; a store holds one segmenter's frames only."""
        self.check_segmenter(segmenter)
        self.root.attrs["segmenter"] = dict(segmenter)

    def _field(self, name: str, rows=None) -> np.ndarray:
        if name == "observed" and name not in self.root:   # an old store: every frame observed
            n = int(self.episode_ends[-1]) if self.n_episodes else 0
            return np.ones(n if rows is None else len(rows), bool)
        return np.asarray(self.root[name][:int(self.episode_ends[-1])] if rows is None else self.root[name].oindex[rows])

    @property
    def texts(self) -> list[str]:
        return list(self.root.attrs["texts"])

    @property
    def episode_ends(self) -> np.ndarray:
        return np.asarray(self.root.attrs["episode_ends"], np.int64)

    @property
    def episodes(self) -> list[dict[str, Any]]:
        return list(self.root.attrs["episodes"])

    def skill_texts(self, episodes: Sequence[int] | None = None) -> dict[str, str]:
        """``{atomic skill: the text its demonstrations carry}`` over ``episodes`` (default: all),
        for the skills whose episodes all carry one text (what a policy trained on them is
        conditioned on for that skill)."""
        return {k: next(iter(v)) for k, v in self.texts_by_skill(episodes).items() if len(v) == 1}

    def texts_by_skill(self, episodes: Sequence[int] | None = None) -> dict[str, set[str]]:
        """``{atomic skill: every text its demonstrations carry}`` over ``episodes`` (default: all)."""
        chosen = range(self.n_episodes) if episodes is None else [int(e) for e in episodes]
        if not len(chosen):
            return {}
        starts = np.r_[0, self.episode_ends[:-1]][list(chosen)]
        ids = np.asarray(self.root["text_id"].oindex[starts])
        eps, texts = self.episodes, self.texts
        seen: dict[str, set[str]] = {}
        for e, tid in zip(chosen, ids):
            seen.setdefault(eps[e]["skill"], set()).add(texts[int(tid)])
        return seen

    @property
    def n_episodes(self) -> int:
        return len(self.root.attrs["episode_ends"])

    def add_episode(self, frames: Sequence[Frame], info: EpisodeInfo) -> int:
        if not frames:
            raise ValueError("an episode needs at least one frame")
        texts = self.texts
        arrs = {k: [] for k in FIELDS}
        if frames[0].graph is None:
            raise ValueError("an episode's first frame must be observed")
        N, P = self.max_nodes, self.points_per_node
        for f in frames:
            state = f.graph.robot_state if f.graph is not None else f.state
            if state is None or np.shape(state) != (self.state_dim,):
                raise ValueError(f"every frame needs a robot state of shape ({self.state_dim},)")
            act = np.asarray(f.action, np.float32).reshape(-1)
            if act.shape != (self.action_dim,):
                raise ValueError(f"action must have shape ({self.action_dim},), got {act.shape}")
            if f.text not in texts:
                texts.append(f.text)
            if f.graph is not None:
                g = graph_arrays(f.graph, N, P)
                arrs["points"].append(g["points"])
                arrs["node_mask"].append(g["node_mask"])
                arrs["roles"].append(g["roles"].astype(np.int8))
                arrs["edge_bits"].append(edge_bits(g["edges"]))
            else:
                arrs["points"].append(np.zeros((N, P, 3), np.float32))
                arrs["node_mask"].append(np.zeros(N, bool))
                arrs["roles"].append(np.zeros(N, np.int8))
                arrs["edge_bits"].append(np.zeros((N, N), np.uint32))
            arrs["observed"].append(f.graph is not None)
            arrs["state"].append(np.asarray(state, np.float32))
            arrs["action"].append(act)
            arrs["text_id"].append(texts.index(f.text))
        for k, v in arrs.items():
            self.root[k].append(np.stack(v).astype(self.root[k].dtype), axis=0)
        ends = list(self.root.attrs["episode_ends"])
        ends.append((ends[-1] if ends else 0) + len(frames))
        eps = self.episodes
        eps.append({"skill": info.skill, "seed": info.seed, "node_names": frames[0].graph.names, **info.extra})
        # attrs last: a crash above leaves the episode out of episode_ends (readers use it)
        self.root.attrs.update({"texts": texts, "episode_ends": ends, "episodes": eps})
        return len(ends) - 1

    def load(self) -> dict[str, np.ndarray]:
        """All frames in memory, cut to the recorded episodes (with ``target`` where an episode's
        first frames are history only)."""
        if not self.n_episodes:
            return {k: np.asarray(self.root[k][:0]) if k in self.root else np.zeros(0, bool) for k in FIELDS}
        return self._with_targets({k: self._field(k) for k in FIELDS}, range(self.n_episodes))

    def _with_targets(self, data: dict[str, np.ndarray], episodes: Sequence[int]) -> dict[str, np.ndarray]:
        """``data`` (the frames of ``episodes``, in that order) with ``target``: false on the frames
        before each episode's ``first_target``; unchanged when no episode has one."""
        eps, ends = self.episodes, self.episode_ends
        first = [int(eps[e].get("first_target", 0)) for e in episodes]
        if not any(first):
            return data
        starts = np.r_[0, ends[:-1]]
        lengths = [int(ends[e] - starts[e]) for e in episodes]
        data["target"] = np.concatenate([np.arange(n) >= f for n, f in zip(lengths, first)])
        return data

    def load_episodes(self, episodes: Sequence[int]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The frames of the given episodes (in that order) and their cumulative ends, e.g. a
        training or a held-out split."""
        ends = self.episode_ends
        eps = [int(e) for e in episodes]
        bad = [e for e in eps if not 0 <= e < len(ends)]
        if bad or not eps:
            raise ValueError(f"episodes {bad or eps} not in the store's {len(ends)} episodes")
        starts = np.r_[0, ends[:-1]]
        rows = np.concatenate([np.arange(starts[e], ends[e]) for e in eps])
        # only the chunks that hold these rows are read
        return (self._with_targets({k: self._field(k, rows) for k in FIELDS}, eps),
                np.cumsum([ends[e] - starts[e] for e in eps]))

    def episodes_of(self, skills: Sequence[str]) -> list[int]:
        """The indices of the episodes of these skills."""
        want = set(skills)
        return [i for i, e in enumerate(self.episodes) if e["skill"] in want]


def sequence_indices(episode_ends: np.ndarray, horizon: int, pad_before: int, pad_after: int) -> np.ndarray:
    """(M, horizon) frame indices of every training sequence, padded at episode edges by
    repeating the first / last frame (Diffusion Policy's sampler)."""
    out = []
    start = 0
    for end in episode_ends:
        L = int(end) - start
        for s in range(-pad_before, L - horizon + pad_after + 1):
            idx = np.clip(np.arange(s, s + horizon), 0, L - 1) + start
            out.append(idx)
        start = int(end)
    return np.asarray(out, np.int64).reshape(-1, horizon)


def absolute_texts(cfg, skill_texts: dict[str, str], texts_by_skill: dict[str, set[str]] | None = None) -> set[str]:
    """The sub-goal texts whose chunks stay absolute in a per-skill action space
    (``cfg.absolute_skills``), from ``{atomic skill: its text}``. A named skill without a text of
    its own is an error (its chunks could not be told apart), and so, given every skill's texts
    (``texts_by_skill``), is another skill that carries one of those texts (its chunks would be
    trained as absolute unasked)."""
    names = list(getattr(cfg, "absolute_skills", None) or [])
    missing = [k for k in names if k not in skill_texts]
    if missing:
        raise ValueError(f"absolute_skills {missing} have no text of their own in the demonstrations "
                         f"(known: {sorted(skill_texts)})")
    keep = {skill_texts[k] for k in names}
    shared = sorted(k for k, v in (texts_by_skill or {}).items() if k not in names and v & keep)
    if shared:
        raise ValueError(f"skills {shared} carry the text of one of absolute_skills {names}: their chunks could "
                         "not be told apart")
    return keep


def with_joint_ref(data: dict[str, np.ndarray], cfg, texts: Sequence[str] = (),
                   skill_texts: dict[str, str] | None = None,
                   texts_by_skill: dict[str, set[str]] | None = None) -> dict[str, np.ndarray]:
    """``data`` with ``joint_ref``, the raw joint positions relative actions are offset from (the
    first ``action_dim - 1`` robot-state entries), for a policy with relative actions; call it
    before the states are normalized. With ``cfg.absolute_skills``, also ``absolute``: per frame,
    whether its text (``texts[text_id]``) is one of those skills' (``skill_texts``), whose chunks
    stay absolute (``texts_by_skill``, every skill's texts, also refuses another skill that carries
    one of them: :func:`absolute_texts`)."""
    if getattr(cfg, "action_space", "absolute") != "relative":
        return data
    out = {**data, "joint_ref": np.asarray(data["state"][:, :cfg.action_dim - 1], np.float32).copy()}
    if getattr(cfg, "absolute_skills", None):
        keep = absolute_texts(cfg, skill_texts or {}, texts_by_skill)
        by_id = np.array([t in keep for t in texts], bool)
        out["absolute"] = by_id[np.asarray(data["text_id"], np.int64)]
    return out


def store_observation(cfg: PolicyConfig) -> dict:
    """The store record (:attr:`EpisodeStore.observation`) of the frames ``cfg``'s policy type is served."""
    from cbfocus.policies.registry import get_policy_type

    kind = get_policy_type(cfg.type).observation
    if kind == "points":
        return {"kind": kind, "lo": list(cfg.workspace.lo), "hi": list(cfg.workspace.hi)}
    return {"kind": kind}


def check_store_observation(store: EpisodeStore, cfg: PolicyConfig) -> None:
    """Raise ValueError unless ``store``'s frames are the observation ``cfg``'s type is served (train as you serve)."""
    if store.observation != store_observation(cfg):
        raise ValueError(f"a {cfg.type!r} policy is served {store_observation(cfg)} observations; "
                         f"{str(store.path)!r} holds {store.observation} frames")


class SequenceSampler:
    """Random batches of (observation history, action chunk) from an in-memory store.

    The action chunk is the ``horizon`` frames from ``t - (n_obs_steps - 1)`` (Diffusion
    Policy's window); the observation history is the frames at ``t + offset`` for each of
    ``history_offsets`` (default: consecutive frames), clamped to the episode's first frame,
    as serving pads the history at a sub-goal's start. With an ``observed`` field in ``data``,
    only sequences whose current frame and history are all observed are kept; with a ``target``
    field, only those whose current frame is a target: an expert correction's frames before the
    hand-over are seen as history, and none of the policy's actions is in the part of a chunk that
    serving executes (the ``n_obs_steps - 1`` steps of the past a chunk begins with may hold the
    last of them)."""

    def __init__(self, data: dict[str, np.ndarray], episode_ends: np.ndarray, horizon: int,
                 n_obs_steps: int, n_action_steps: int, history_offsets: Sequence[int] | None = None,
                 relative_joints: int = 0) -> None:
        self.data = data
        self.n_obs_steps = n_obs_steps
        # relative actions: the first ``relative_joints`` targets of every chunk minus the joints of its
        # newest observed frame, ``data["joint_ref"]`` (the raw joint positions: :func:`with_joint_ref`)
        self.relative_joints = int(relative_joints)
        if self.relative_joints and "joint_ref" not in data:
            raise ValueError("relative actions need data['joint_ref'], the raw joint positions (with_joint_ref)")
        self.indices = sequence_indices(episode_ends, horizon, n_obs_steps - 1, n_action_steps - 1)
        if len(self.indices) == 0:
            raise ValueError("the store has no frames")
        offsets = np.asarray(history_offsets if history_offsets is not None else range(1 - n_obs_steps, 1), np.int64)
        if offsets.shape != (n_obs_steps,) or offsets[-1] != 0:
            raise ValueError(f"history_offsets must be {n_obs_steps} offsets ending at 0, got {list(offsets)}")
        ends = np.asarray(episode_ends, np.int64)
        current = self.indices[:, n_obs_steps - 1]
        start = np.r_[0, ends[:-1]][np.searchsorted(ends, current, side="right")]
        self.obs_indices = np.maximum(current[:, None] + offsets[None], start[:, None])   # (M, To)
        if "observed" in data:
            keep = np.asarray(data["observed"], bool)[self.obs_indices].all(axis=1)
            self.indices, self.obs_indices = self.indices[keep], self.obs_indices[keep]
            if len(self.indices) == 0:
                raise ValueError("no sequence has its whole observation history observed (frame stride vs obs_stride?)")
        if "target" in data:   # the chunk's executed part, from its current frame on
            keep = np.asarray(data["target"], bool)[self.indices[:, n_obs_steps - 1]]
            self.indices, self.obs_indices = self.indices[keep], self.obs_indices[keep]
            if len(self.indices) == 0:
                raise ValueError("no sequence's chunk starts at a target frame")

    @classmethod
    def for_policy(cls, data: dict[str, np.ndarray], episode_ends: np.ndarray, cfg) -> "SequenceSampler":
        """The sampler of a :class:`~cbfocus.config.PolicyConfig`: its horizon, chunk, history
        spacing and action space (relative actions need ``data["joint_ref"]``)."""
        relative = cfg.action_dim - 1 if getattr(cfg, "action_space", "absolute") == "relative" else 0
        return cls(data, episode_ends, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps, cfg.history_offsets(),
                   relative_joints=relative)

    def chunks(self, rows: np.ndarray) -> np.ndarray:
        """(B, horizon, A) action chunks of the sequences ``rows`` (relative ones offset from the
        newest observed frame's joints, as the policy is trained on them and serving adds back)."""
        action = self.data["action"][self.indices[rows]]
        J = self.relative_joints
        if J:
            action = action.copy()
            offset = self.data["joint_ref"][self.obs_indices[rows, -1]][:, None, :J]
            if "absolute" in self.data:   # a per-skill action space: these skills' chunks stay as they are
                offset = offset * ~self.absolute_rows(rows)[:, None, None]
            action[..., :J] -= offset
        return action

    def absolute_rows(self, rows: np.ndarray) -> np.ndarray:
        """(B,) whether each sequence's chunk is absolute: all of them in an absolute action space,
        none in a relative one, those of ``data["absolute"]``'s skills in a per-skill one."""
        if not self.relative_joints:
            return np.ones(len(rows), bool)
        if "absolute" not in self.data:
            return np.zeros(len(rows), bool)
        return np.asarray(self.data["absolute"], bool)[self.indices[rows, 0]]

    def __len__(self) -> int:
        return len(self.indices)

    def batch(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The sequences ``rows``: their observation histories (the graphs' arrays, or the graph
        features where ``data`` holds a ``feature`` field (T, G) in their place: training on a
        frozen graph encoder), robot states, action chunks and text ids."""
        idx = self.indices[rows]                    # (B, H)
        obs = self.obs_indices[rows]                # (B, To)
        d = self.data
        action = self.chunks(rows)
        if "feature" in d:
            return {"feature": d["feature"][obs], "state": d["state"][obs], "action": action,
                    "text_id": d["text_id"][idx[:, 0]]}
        return {
            "points": d["points"][obs], "node_mask": d["node_mask"][obs], "roles": d["roles"][obs].astype(np.int64),
            "edges": edges_from_bits(d["edge_bits"][obs], NUM_RELATIONS), "state": d["state"][obs],
            "action": action, "text_id": d["text_id"][idx[:, 0]],
        }

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        return self.batch(rng.integers(0, len(self.indices), size=batch_size))
