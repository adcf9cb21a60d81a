"""Demonstrations -> scene-graph episodes, through the one focus path: a recorded expert run's
states are restored with the camera on (exactly what a physics replay sees), every frame keeps
only its skill's objects, the store resumes; the replay renders to an mp4 with the graph overlay."""

import numpy as np
import pytest

from cbfocus.sim.convert import convert_demos, default_builder, load_trajectories, replay_episode, restore_episode
from cbfocus.sim.demos import generate
from cbfocus.training.dataset import EpisodeStore


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    assert generate("put_into_bin", out, 2, workers=1, progress=False) == 2
    return out


def test_demo_converts_to_focused_frames(demos, tmp_path):
    store_path = tmp_path / "put_into_bin.zarr"
    stats = convert_demos(demos, store_path, "put_into_bin", points_per_node=32, limit=1, progress=False)
    assert stats["converted"] == 1 and stats["episodes_in_store"] == 1
    h5 = next(demos.glob("*.h5"))
    _, episodes = load_trajectories(h5)
    store = EpisodeStore(store_path)
    assert stats["frames"] == episodes[0]["elapsed_steps"] == int(store.episode_ends[-1])
    ep = store.episodes[0]
    assert ep["node_names"] == ["gripper", "blue cube", "bin"] and ep["skill"] == "put_into_bin"
    assert store.texts == ["put the blue cube into the bin"]
    mask = np.asarray(store.root["node_mask"][:])
    assert mask[:, :3].all() and not mask[:, 3:].any()          # exactly the skill's three nodes, every frame
    import h5py
    with h5py.File(h5) as f:
        recorded = np.asarray(f["traj_0"]["actions"])
    assert np.allclose(np.asarray(store.root["action"][:]), recorded)
    again = convert_demos(demos, store_path, "put_into_bin", points_per_node=32, limit=1, progress=False)
    assert again["converted"] == 0 and again["episodes_in_store"] == 1   # resumed: nothing twice
    more = convert_demos(demos, store_path, "put_into_bin", points_per_node=32, workers=2, progress=False)
    assert more["converted"] == 1 and more["episodes_in_store"] == 2     # the other one, in a worker process
    assert len({(e["source"], e["episode_id"]) for e in EpisodeStore(store_path).episodes}) == 2


def test_restored_states_are_what_a_replay_sees(demos, tmp_path):
    import gymnasium as gym

    h5 = next(demos.glob("*.h5"))
    info, episodes = load_trajectories(h5)
    replayed, actions, ok = replay_episode(h5, episodes[0], "put_into_bin", default_builder(32), env_info=info)
    env = gym.make(info["env_id"], **{**info["env_kwargs"], "obs_mode": "rgb+depth+segmentation"})
    try:
        frames = restore_episode(env, h5, episodes[0], "put_into_bin", default_builder(32), frame_stride=4)
    finally:
        env.close()
    assert ok and len(frames) == len(replayed) == len(actions)
    seen = [t for t, f in enumerate(frames) if f.graph is not None]
    assert seen == list(range(0, len(frames), 4))
    for t in seen:
        a, b = frames[t].graph, replayed[t]
        assert a.names == b.names and np.array_equal(a.robot_state, b.robot_state)
        for na, nb in zip(a.nodes, b.nodes):
            assert na.mask_area == nb.mask_area and np.allclose(na.points, nb.points, atol=1e-5), (t, na.name)
    for t, f in enumerate(frames):
        assert np.array_equal(f.action, actions[t])
        if f.graph is None:   # unobserved steps keep the recorded joint state
            assert np.allclose(f.state, replayed[t].robot_state, atol=1e-6)
    store_path = tmp_path / "strided.zarr"
    stats = convert_demos(demos, store_path, "put_into_bin", points_per_node=32, limit=1, progress=False, frame_stride=4)
    d = EpisodeStore(store_path).load()
    assert stats["observed_frames"] == len(seen) == int(d["observed"].sum())
    assert not d["node_mask"][~d["observed"]].any() and d["node_mask"][d["observed"]][:, :3].all()


def test_replay_to_mp4(demos, tmp_path):
    import imageio.v2 as imageio

    from cbfocus.sim.pictures import replay_video

    h5 = next(demos.glob("*.h5"))
    res = replay_video(h5, tmp_path / "replay.mp4")
    assert res["success"] and res["frames"] == load_trajectories(h5)[1][0]["elapsed_steps"] + 1
    r = imageio.get_reader(tmp_path / "replay.mp4")
    frame = r.get_data(0)
    assert frame.shape[1] == 2 * frame.shape[0] and frame.std() > 10


def test_cli_list_and_render(tmp_path, capsys):
    from cbfocus.sim.__main__ import main

    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "place_banana_on_ellipse" in out and "CBF-ToolsUsage-v1" in out
    png = tmp_path / "scene.png"
    assert main(["render", "CBF-StackingGame-v1", "--seed", "1", "--out", str(png)]) == 0
    import cv2
    img = cv2.imread(str(png))
    assert img.shape == (512, 512, 3) and img.std() > 10


def test_learned_masks_are_the_ones_the_stack_serves(demos, tmp_path):
    """Train as the stack serves: a store converted through the learned segmenter (the shipped
    checkpoint) says so, and its first frame holds the nodes the stack's own loop (an
    :class:`EpisodeRunner` over :class:`LocalStages`) gives the same observation: the skill's
    instruction planned from that frame, the segmenter prompted with the plan's objects, the node
    memory started from the scene the plan was made from."""
    from pathlib import Path

    from cbfocus.graph.builder import FocusObject, NodeMemory
    from cbfocus.planner.decompose import RuleBasedDecomposer
    from cbfocus.planner.skills import SKILLS
    from cbfocus.policy.policy import FocusPolicy
    from cbfocus.runner.episode import EpisodeRunner, plan_objects
    from cbfocus.runner.stages import LocalStages
    from cbfocus.sim.convert import convert_env, recorded_states, skill_scene
    from cbfocus.sim.env import observation

    ckpt = Path(__file__).resolve().parents[2] / "checkpoints" / "segmenter"
    policy = FocusPolicy.fresh("tiny")
    points = policy.cfg.points_per_node
    store_path = tmp_path / "learned.zarr"
    stats = convert_demos(demos, store_path, "put_into_bin", points_per_node=points, limit=1, progress=False,
                          frame_stride=8, segmenter_checkpoint=ckpt)
    assert stats["converted"] == 1, stats
    store = EpisodeStore(store_path)
    record = default_builder(points, ckpt).segmenter.record()
    assert store.segmenter == record and record["name"] == "learned" and len(record["weights"]) == 16
    with pytest.raises(ValueError, match="segmented by"):   # one segmenter's frames a store
        convert_demos(demos, store_path, "put_into_bin", points_per_node=points, progress=False, frame_stride=8)
    oracle_store = tmp_path / "oracle.zarr"
    convert_demos(demos, oracle_store, "put_into_bin", points_per_node=points, limit=1, progress=False, frame_stride=8)
    assert EpisodeStore(oracle_store).segmenter == {"name": "oracle"}
    with pytest.raises(ValueError, match="segmented by"):
        convert_demos(demos, oracle_store, "put_into_bin", points_per_node=points, progress=False, frame_stride=8,
                      segmenter_checkpoint=ckpt)
    with pytest.raises(ValueError, match="no learned segmenter checkpoint"):   # before any store is made
        convert_demos(demos, tmp_path / "none.zarr", "put_into_bin", points_per_node=points, progress=False,
                      segmenter_checkpoint=tmp_path / "missing")
    assert not (tmp_path / "none.zarr").exists()

    # the first frame as the stack's loop perceives it
    h5 = min(demos.glob("*.h5"), key=lambda p: min(int(e["episode_seed"]) for e in load_trajectories(p)[1]))
    info, episodes = load_trajectories(h5)
    episode = min(episodes, key=lambda e: int(e["episode_seed"]))
    assert (h5.name, episode["episode_id"]) == (store.episodes[0]["source"], store.episodes[0]["episode_id"])
    env = convert_env(info)
    try:
        env.reset(seed=episode["episode_seed"])
        u = env.unwrapped
        names = u.episode_bindings()["put_into_bin"]
        u.set_state_dict(recorded_states(h5, int(episode["episode_id"]))[1][0])
        obs = observation(env, u.get_obs())
        runs = {}
        for key, builder in (("learned", default_builder(points, ckpt)), ("oracle", default_builder(points))):
            runner = EpisodeRunner(LocalStages(builder, policy), RuleBasedDecomposer())
            st = runner.start(SKILLS["put_into_bin"].text(**names), obs)
            assert len(st.plan.sub_goals) == 1 and skill_scene("put_into_bin", names) == plan_objects(st.plan)
            objects = [FocusObject(o.name, o.role) for o in st.plan.sub_goals[0].objects]
            runs[key] = runner.observe(st, 0, obs, objects, NodeMemory.from_dict(st.memory), {})
    finally:
        env.close()
    served, d = runs["learned"], store.load()
    assert served.names == store.episodes[0]["node_names"]
    for i, node in enumerate(served.nodes):
        assert node.mask_area > 0 or node.name == "gripper"
        assert np.allclose(d["points"][0, i], node.points, atol=1e-5), node.name
    # the learned masks are not the oracle's (else this would test nothing)
    assert any(a.mask_area != b.mask_area for a, b in zip(served.nodes[1:], runs["oracle"].nodes[1:]))
