"""ManiSkill observations -> the library's camera frames, gripper state and robot state, so
demonstrations become scene graphs through the one focus path (:class:`GraphBuilder`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cbfocus.config import WorkspaceConfig
from cbfocus.graph.builder import FocusObject, GraphBuilder, NodeMemory, ScenePointsBuilder, describe
from cbfocus.graph.scene_graph import FrameMeta, Role, SceneGraph
from cbfocus.perception.segment import OracleSegmenter
from cbfocus.planner.skills import SKILLS
from cbfocus.relations.geometric import GeometricRelations
from cbfocus.sim.env import camera_frames, gripper_state, make_env, robot_state


def default_builder(points_per_node: int = 100, segmenter_checkpoint: str | Path | None = None,
                    observation: str = "graph") -> GraphBuilder | ScenePointsBuilder:
    """The data set's focus path: the oracle's masks, or with ``segmenter_checkpoint`` the learned
    segmenter's (``CBF_SEGMENTER=learned`` at serving), so that a policy trains on the masks it is
    served. ``observation="points"``: the whole scene's points in the default workspace box
    (:class:`~cbfocus.config.WorkspaceConfig`), no segmentation, for a ``points`` policy type (DP3)."""
    if observation == "points":
        if segmenter_checkpoint is not None:
            raise ValueError("a points observation is not segmented: give no segmenter checkpoint")
        ws = WorkspaceConfig()
        return ScenePointsBuilder(ws.lo, ws.hi, points_per_node)
    if observation != "graph":
        raise ValueError(f"the data set's observation is graph or points, not {observation!r}")
    if segmenter_checkpoint is None:
        seg = OracleSegmenter()
    else:
        from cbfocus.perception.learned import LearnedSegmenter

        seg = LearnedSegmenter(segmenter_checkpoint)
    return GraphBuilder(seg, GeometricRelations(), points_per_node=points_per_node)


def segmenter_record(builder: GraphBuilder | ScenePointsBuilder) -> dict:
    """What segments ``builder``'s frames, as an episode store records it."""
    record = getattr(builder.segmenter, "record", None)
    return record() if record is not None else {"name": builder.segmenter.name}


def observation_record(builder: GraphBuilder | ScenePointsBuilder) -> dict:
    """What ``builder``'s graphs are, as an episode store records it (:attr:`EpisodeStore.observation`)."""
    if isinstance(builder, ScenePointsBuilder):
        return {"kind": "points", "lo": list(builder.lo), "hi": list(builder.hi)}
    return {"kind": "graph"}


def skill_scene(skill: str, names: dict[str, str]) -> list[str]:
    """The segmenter's prompt for ``skill`` in its training scene: the objects the stack names
    when its plan is that one sub-goal (:func:`~cbfocus.runner.episode.plan_objects`)."""
    from cbfocus.planner.decompose import make_sub_goal
    from cbfocus.planner.plan import Plan
    from cbfocus.runner.episode import plan_objects

    sub_goal = make_sub_goal(skill, **names)
    return plan_objects(Plan(instruction=sub_goal.text, sub_goals=[sub_goal]))


def skill_graph(env, obs: dict, skill: str, names: dict[str, str], builder: GraphBuilder | None = None,
                frame: int = 0, memory: NodeMemory | None = None, scene: list[str] | None = None) -> SceneGraph:
    """The focused graph of ``skill`` (its slots bound by ``names``) for one observation, the
    segmenter prompted with ``scene`` (default: the objects the stack names for that sub-goal,
    :func:`skill_scene`)."""
    s = SKILLS[skill]
    objects = [FocusObject(names[slot], role) for slot, role in s.roles]
    gripper, tcp = gripper_state(env)
    b = builder or default_builder()
    return b.build(camera_frames(env, obs), objects, gripper=gripper, tcp_pose=tcp, robot_state=robot_state(env),
                   meta=FrameMeta("", frame, s.text(**names)), memory=memory,
                   scene=skill_scene(skill, names) if scene is None else scene).graph


def remember_scene(env, obs: dict, builder: GraphBuilder, memory: NodeMemory) -> None:
    """How a served episode's node memory starts: with the scene its plan was made from (every
    object the segmenter finds in the first frame, :func:`~cbfocus.graph.builder.describe`), so
    that an object its focused masks miss there is carried from that scene. A segmenter that
    cannot list a scene (one given the names) leaves the memory empty."""
    if getattr(builder.segmenter, "discover", None) is None:
        return
    gripper, tcp = gripper_state(env)
    memory.remember(describe(builder, camera_frames(env, obs), gripper=gripper, tcp_pose=tcp,
                             robot_state=robot_state(env)), tcp)


# ---- demonstrations -> scene-graph episodes -------------------------------------------------

def load_trajectories(h5_path: str | Path) -> tuple[dict, list[dict]]:
    """The json of a ManiSkill trajectory file: its env info and its episodes."""
    doc = json.loads(Path(h5_path).with_suffix(".json").read_text())
    return doc["env_info"], doc["episodes"]


def replay_episode(h5_path: str | Path, episode: dict, skill: str | None = None,
                   builder: GraphBuilder | None = None, on_step=None, render: bool = False,
                   env_info: dict | None = None):
    """Replay one recorded episode with the camera on and build ``skill``'s focused graph at
    every step (default skill: the env's first sub-skill, its objects bound as in that
    episode). Hidden objects are carried by a :class:`NodeMemory`. ``on_step(env, obs, graph)``
    sees every step. Returns ``(graphs, actions, success)``, success being the skill's
    predicate after the last action (a replay can diverge from the recording). ``env_info``:
    the file's, when the caller has read it already."""
    import h5py

    env_info = env_info if env_info is not None else load_trajectories(h5_path)[0]
    env = convert_env(env_info, render)
    b = builder or default_builder()
    memory = NodeMemory()
    graphs: list[SceneGraph] = []
    try:
        with h5py.File(h5_path, "r") as f:
            actions = np.asarray(f[f"traj_{episode['episode_id']}"]["actions"], np.float32)
        obs, _ = env.reset(**episode.get("reset_kwargs", {"seed": episode["episode_seed"]}))
        u = env.unwrapped
        skill = skill or u.episode_skills()[0]
        names = u.episode_bindings()[skill]
        for t, a in enumerate(actions):
            g = skill_graph(env, obs, skill, names, b, frame=t, memory=memory)
            graphs.append(g)
            if on_step is not None:
                on_step(env, obs, g)
            obs, *_ = env.step(a)
        if on_step is not None:
            on_step(env, obs, None)
        success = bool(u.sub_skill_success()[skill][0])
    finally:
        env.close()
    return graphs, actions, success


# ---- recorded states -> scene-graph episodes (the data set's path) ----------------------------

def recorded_states(h5_path: str | Path, episode_id: int) -> tuple[np.ndarray, list[dict]]:
    """The actions of one recorded episode and its env state before every action (and after
    the last), as :meth:`set_state_dict` takes them."""
    import h5py
    from mani_skill.trajectory.dataset import load_h5_data
    from mani_skill.trajectory.utils import dict_to_list_of_dicts

    with h5py.File(h5_path, "r") as f:
        traj = f[f"traj_{episode_id}"]
        actions = np.asarray(traj["actions"], np.float32)
        states = dict_to_list_of_dicts(load_h5_data(traj["env_states"]))
    return actions, states


def restore_episode(env, h5_path: str | Path, episode: dict, skill: str, builder: GraphBuilder,
                    frame_stride: int = 1, timings: dict | None = None) -> list:
    """One recorded demonstration as store frames, by restoring its recorded states, not by
    replaying its physics: the scene is reset with the episode's seed (its objects, colours and
    the env's own start poses), then every ``frame_stride``-th step's state is set and the
    camera renders it, and that frame goes through the focus path; the other steps keep their
    action and robot state only. Restoring is exact where a physics replay may diverge.
    Hidden objects are carried by a :class:`NodeMemory` updated at the observed frames.
    ``timings``: seconds spent restoring + rendering and in the focus path are added to its
    ``"restore"`` and ``"focus"`` entries. An expert correction is restored whole, the policy's
    driving before the hand-over included: those frames are the history (and the node memory)
    serving had when the expert took over."""
    import time

    from cbfocus.training.dataset import Frame

    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    actions, states = recorded_states(h5_path, int(episode["episode_id"]))
    env.reset(**episode.get("reset_kwargs", {"seed": episode["episode_seed"]}))
    u = env.unwrapped
    names = u.episode_bindings()[skill]
    text = SKILLS[skill].text(**names)
    scene = skill_scene(skill, names)
    memory = NodeMemory()
    robot = u.agent.robot.name
    dof = (states[0]["articulations"][robot].shape[-1] - 13) // 2   # root pose (13), then qpos, qvel
    clock = timings if timings is not None else {}
    frames = []
    for t, a in enumerate(actions):
        if t % frame_stride:
            qpos = np.asarray(states[t]["articulations"][robot][13:13 + dof], np.float32)
            frames.append(Frame(None, a, text, state=qpos))
            continue
        t0 = time.perf_counter()
        u.set_state_dict(states[t])
        obs = u.get_obs()
        t1 = time.perf_counter()
        if t == 0:
            remember_scene(env, obs, builder, memory)
        frames.append(Frame(skill_graph(env, obs, skill, names, builder, frame=t, memory=memory, scene=scene), a, text))
        clock["restore"] = clock.get("restore", 0.0) + t1 - t0
        clock["focus"] = clock.get("focus", 0.0) + time.perf_counter() - t1
    return frames


def convert_env(env_info: dict, render: bool = False):
    """The env a recorded file's episodes are converted (or replayed) in: its own kwargs, with the camera on."""
    return make_env(env_info["env_id"], {**env_info.get("env_kwargs", {}), "obs_mode": "rgb+depth+segmentation"}, render)


_WORKER_ENVS: dict = {}
_WORKER_BUILDERS: dict = {}


def _restore_job(job) -> tuple:
    """One demonstration in a worker process (one SAPIEN scene per env id, kept for the next
    job); frames travel as msgpack bytes. A demonstration that cannot be converted (e.g. an
    object the camera never sees) comes back as its error, to be counted and skipped."""
    h5, ep, skill, points, stride, env_info, seg_ckpt, observation = job
    key = (env_info["env_id"], json.dumps(env_info.get("env_kwargs", {}), sort_keys=True))
    try:
        if key not in _WORKER_ENVS:
            for old in _WORKER_ENVS.values():
                old.close()
            _WORKER_ENVS.clear()
            _WORKER_ENVS[key] = convert_env(env_info)
        bkey = (points, seg_ckpt, observation)
        if bkey not in _WORKER_BUILDERS:   # a learned segmenter's session, loaded once a worker
            _WORKER_BUILDERS.clear()
            _WORKER_BUILDERS[bkey] = default_builder(points, seg_ckpt, observation)
        frames = restore_episode(_WORKER_ENVS[key], h5, ep, skill, _WORKER_BUILDERS[bkey], stride)
    except ValueError as exc:   # FocusError, SegmentationError: this demonstration's data
        return str(h5), ep, None, f"{type(exc).__name__}: {exc}"
    packed = [(f.graph.to_msgpack() if f.graph is not None else None, f.action, f.text, f.state) for f in frames]
    return str(h5), ep, packed, None


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def convert_demos(demo_dir: str | Path, store_path: str | Path, skill: str, points_per_node: int = 100,
                  max_nodes: int = 4, limit: int | None = None, workers: int = 1, progress: bool = True,
                  frame_stride: int = 1, max_episodes: int | None = None,
                  segmenter_checkpoint: str | Path | None = None, observation: str = "graph") -> dict:
    """The successful demonstrations of ``skill`` in ``demo_dir`` into an
    :class:`~cbfocus.training.dataset.EpisodeStore` of focused scene-graph frames, through
    :func:`restore_episode` (every ``frame_stride``-th step observed), segmented by the oracle or,
    with ``segmenter_checkpoint``, by the learned segmenter (the store records which, and holds
    one segmenter's frames only). ``observation="points"``: each observed frame is the whole
    scene's points instead (:func:`default_builder`; a store of one node). The node memory starts as a served episode's does
    (:func:`remember_scene`); a demonstration with an object that neither its first frame's
    focused masks nor that scene hold is counted as failed (``stats["errors"]``) and left out.

    ``workers`` processes render in parallel (one SAPIEN scene each); this process alone writes
    the store. Resumable: episodes whose (file, episode id) the store already holds are skipped.
    ``limit``: at most this many episodes in the store; ``max_episodes``: at most this many of
    this skill's episodes.
    """
    import multiprocessing as mp

    from tqdm.auto import tqdm

    from cbfocus.training.dataset import EpisodeInfo, EpisodeStore, Frame

    builder = default_builder(points_per_node, segmenter_checkpoint, observation)   # a bad checkpoint fails first
    seg = None if segmenter_checkpoint is None else str(segmenter_checkpoint)
    _WORKER_BUILDERS.clear()
    _WORKER_BUILDERS[(points_per_node, seg, observation)] = builder   # in this process (one worker): loaded once
    if observation == "points":
        max_nodes = 1
    store = EpisodeStore(store_path, "a", max_nodes=max_nodes, points_per_node=points_per_node, state_dim=9, action_dim=8)
    store.set_segmenter(segmenter_record(builder))
    store.set_observation(observation_record(builder))
    have = {(e.get("source"), e.get("episode_id")) for e in store.episodes}
    mine = sum(1 for e in store.episodes if e["skill"] == skill)
    todo = []
    for h5 in sorted(Path(demo_dir).glob(f"*.{skill}.w*.h5")):
        env_info, episodes = load_trajectories(h5)
        todo += [(h5, ep, env_info) for ep in episodes
                 if ep.get("success", True) and (h5.name, ep["episode_id"]) not in have]
    todo.sort(key=lambda j: (int(j[1]["episode_seed"]), j[0].name))
    if limit is not None:
        todo = todo[:max(0, limit - len(have))]
    if max_episodes is not None:
        todo = todo[:max(0, max_episodes - mine)]
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    stats = {"converted": 0, "failed": 0, "frames": 0, "observed_frames": 0, "carried_nodes": 0}
    jobs = [(str(h5), ep, skill, points_per_node, frame_stride, env_info, seg, observation) for h5, ep, env_info in todo]
    if workers > 1 and len(jobs) > 1:
        pool = mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=_worker_init)
        results = pool.imap(_restore_job, jobs)   # in order: the store's episode order does not depend on timing
    else:
        pool, results = None, map(_restore_job, jobs)
    ok = False
    try:
        for h5, ep, packed, error in tqdm(results, total=len(jobs), desc=f"{skill} -> graphs", disable=not progress):
            if error is not None:
                stats["failed"] += 1
                stats.setdefault("errors", []).append(f"{Path(h5).name} episode {ep['episode_id']}: {error}")
                continue
            frames = [Frame(SceneGraph.from_msgpack(g) if g is not None else None, a, text, state)
                      for g, a, text, state in packed]
            seen = [f.graph for f in frames if f.graph is not None]
            stats["carried_nodes"] += sum(1 for g in seen for n in g.nodes if n.role != Role.GRIPPER and n.mask_area == 0)
            extra = {"source": Path(h5).name, "episode_id": int(ep["episode_id"]), "frame_stride": frame_stride}
            if "handover_step" in ep:   # an expert correction: the frames before the hand-over are history only
                extra["first_target"] = int(ep["handover_step"])
            store.add_episode(frames, EpisodeInfo(skill, int(ep["episode_seed"]), extra))
            store.set_frame_stride(frame_stride)
            stats["converted"] += 1
            stats["frames"] += len(frames)
            stats["observed_frames"] += len(seen)
        ok = True
    finally:
        if pool:
            if ok:
                pool.close()
            else:   # interrupted: the queued renders are not waited for
                pool.terminate()
            pool.join()
        for env in _WORKER_ENVS.values():
            env.close()
        _WORKER_ENVS.clear()
        _WORKER_BUILDERS.clear()
    stats["episodes_in_store"] = store.n_episodes
    return stats
