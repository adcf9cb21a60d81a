import numpy as np
import pytest

from cbfocus.graph.scene_graph import Edge, Node, Role, SceneGraph
from cbfocus.training.dataset import EpisodeInfo, EpisodeStore, Frame, SequenceSampler, sequence_indices


def frame(t, n_nodes=3, P=8):
    nodes = [Node("gripper", Role.GRIPPER, np.full((P, 3), t, np.float32))]
    nodes += [Node(f"o{i}", Role.OBJECT, np.full((P, 3), t + i, np.float32)) for i in range(1, n_nodes)]
    g = SceneGraph(nodes, [Edge("gripper", "o1", "grasping")], robot_state=np.full(2, t, np.float32))
    return Frame(g, np.full(3, t, np.float32), f"skill {n_nodes}")


def test_store_append_reopen_and_contents(tmp_path):
    s = EpisodeStore(tmp_path / "d", "a", max_nodes=4, points_per_node=8, state_dim=2, action_dim=3)
    s.add_episode([frame(t) for t in range(5)], EpisodeInfo("reach", seed=7))
    s.add_episode([frame(t, n_nodes=2) for t in range(3)], EpisodeInfo("push", seed=8))
    r = EpisodeStore(tmp_path / "d")
    assert r.n_episodes == 2 and r.episode_ends.tolist() == [5, 8]
    assert r.texts == ["skill 3", "skill 2"]
    assert r.episodes[1] == {"skill": "push", "seed": 8, "node_names": ["gripper", "o1"]}
    d = r.load()
    assert d["points"].shape == (8, 4, 8, 3) and d["node_mask"][5].tolist() == [True, True, False, False]
    assert d["edge_bits"][0, 0, 1] == 1 and d["text_id"].tolist() == [0] * 5 + [1] * 3
    with pytest.raises(ValueError, match="robot state"):
        bad = frame(0)
        bad.graph.robot_state = np.zeros(5, np.float32)
        s.add_episode([bad], EpisodeInfo("x"))
    assert EpisodeStore(tmp_path / "d").n_episodes == 2  # the failed append recorded nothing
    assert r.skill_texts() == {"reach": "skill 3", "push": "skill 2"}
    s.add_episode([frame(t, n_nodes=2) for t in range(2)], EpisodeInfo("reach"))   # a second text for reach
    assert EpisodeStore(tmp_path / "d").skill_texts() == {"push": "skill 2"}   # no one training text: left out
    assert EpisodeStore(tmp_path / "d").skill_texts([0, 1]) == {"reach": "skill 3", "push": "skill 2"}   # a subset
    assert EpisodeStore(tmp_path / "d").skill_texts([]) == {}
    with pytest.raises(FileNotFoundError):
        EpisodeStore(tmp_path / "nothing")


def test_sequence_padding_repeats_edge_frames():
    idx = sequence_indices(np.array([4, 7]), horizon=4, pad_before=1, pad_after=2)
    first = idx[0].tolist()
    assert first == [0, 0, 1, 2]
    assert idx[:, 0].min() == 0 and idx.max() == 6
    # no sequence crosses an episode boundary
    for row in idx:
        assert (row < 4).all() or (row >= 4).all()
    ep0 = idx[(idx < 4).all(1)]
    assert ep0[-1].tolist() == [2, 3, 3, 3]


def test_sampler_batches(tmp_path):
    s = EpisodeStore(tmp_path / "d", "a", max_nodes=4, points_per_node=8, state_dim=2, action_dim=3)
    s.add_episode([frame(t) for t in range(6)], EpisodeInfo("reach"))
    sp = SequenceSampler(s.load(), s.episode_ends, horizon=4, n_obs_steps=2, n_action_steps=2)
    b = sp.sample(np.random.default_rng(0), 5)
    assert b["points"].shape == (5, 2, 4, 8, 3) and b["edges"].shape == (5, 2, 4, 4, 6)
    assert b["action"].shape == (5, 4, 3) and b["state"].shape == (5, 2, 2)
    # the observation frames are the first frames of the action sequence
    np.testing.assert_array_equal(b["state"][:, :, 0], b["action"][:, :2, 0])


def test_load_episodes_picks_whole_episodes_in_order(tmp_path):
    s = EpisodeStore(tmp_path / "d", "a", max_nodes=4, points_per_node=8, state_dim=2, action_dim=3)
    for n in (5, 3, 4):
        s.add_episode([frame(10 * n + t) for t in range(n)], EpisodeInfo("reach"))
    d, ends = s.load_episodes([2, 0])
    assert ends.tolist() == [4, 9]
    assert d["state"][:, 0].tolist() == [40, 41, 42, 43, 50, 51, 52, 53, 54]
    assert d["points"].shape == (9, 4, 8, 3)
    with pytest.raises(ValueError, match="not in the store"):
        s.load_episodes([3])


def test_strided_frames_serve_the_policy_cadence(tmp_path):
    """Frames rendered every 4th step: the sampler starts only where the frame and its whole
    history (8 steps apart, the serving spacing) were observed, and serving's chunk requests
    (every n_action_steps from a sub-goal's start) all land on observed frames."""
    from cbfocus.config import preset

    cfg = preset("tiny", state_dim=2, action_dim=3, points_per_node=8)
    s = EpisodeStore(tmp_path / "d", "a", max_nodes=4, points_per_node=8, state_dim=2, action_dim=3)
    for n in (37, 21):
        frames = [frame(t) if t % 4 == 0 else Frame(None, np.full(3, t, np.float32), "skill 3",
                                                    state=np.full(2, t, np.float32)) for t in range(n)]
        s.add_episode(frames, EpisodeInfo("reach"))
    d = s.load()
    assert d["observed"].tolist()[:9] == [True, False, False, False, True, False, False, False, True]
    assert d["state"][5].tolist() == [5, 5] and not d["node_mask"][5].any()
    sp = SequenceSampler.for_policy(d, s.episode_ends, cfg)
    starts = np.r_[0, s.episode_ends[:-1]]
    current = sp.indices[:, cfg.n_obs_steps - 1]
    local = current - starts[np.searchsorted(s.episode_ends, current, side="right")]
    last = 37 - cfg.horizon + cfg.n_action_steps          # the last frame with a whole chunk after it
    first_ep = local[current < s.episode_ends[0]]
    assert set(first_ep.tolist()) == set(range(0, last + 1, 4))   # every observed frame, and only those
    assert d["observed"][sp.obs_indices].all()
    assert set(range(0, last + 1, cfg.n_action_steps)) <= set(first_ep.tolist())
    assert (np.diff(sp.obs_indices, axis=1)[local >= cfg.obs_stride] == cfg.obs_stride).all()
    unseen = d.copy()
    unseen["observed"] = np.zeros_like(d["observed"])
    with pytest.raises(ValueError, match="history"):
        SequenceSampler(unseen, s.episode_ends, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps, (-8, 0))
    with pytest.raises(ValueError, match="first frame"):
        s.add_episode([Frame(None, np.zeros(3, np.float32), "x", state=np.zeros(2, np.float32))], EpisodeInfo("x"))


def test_an_expert_corrections_history_frames_are_seen_not_imitated(tmp_path):
    """A correction episode's ``first_target`` (the hand-over): ``load`` and ``load_episodes`` (in
    any order, beside demonstrations) mark the frames before it, and the sampler starts no
    sequence whose current frame lies there, while histories reach back into them."""
    s = EpisodeStore(tmp_path / "d", "a", max_nodes=4, points_per_node=8, state_dim=2, action_dim=3)
    s.add_episode([frame(t) for t in range(6)], EpisodeInfo("reach"))                          # a demonstration
    s.add_episode([frame(100 + t) for t in range(9)], EpisodeInfo("reach", extra={"first_target": 4}))
    s.add_episode([frame(200 + t) for t in range(5)], EpisodeInfo("reach"))
    d = s.load()
    assert d["target"].tolist() == [True] * 6 + [False] * 4 + [True] * 5 + [True] * 5
    sub, ends = s.load_episodes([1, 2])
    assert sub["target"].tolist() == [False] * 4 + [True] * 10 and ends.tolist() == [9, 14]
    assert "target" not in s.load_episodes([0, 2])[0]          # no correction among them: as before
    sp = SequenceSampler(d, s.episode_ends, horizon=4, n_obs_steps=2, n_action_steps=2)
    current = d["state"][sp.indices[:, 1], 0]
    assert set(current[(current >= 100) & (current < 200)].tolist()) == {104, 105, 106, 107}
    assert {0, 200} <= set(current.tolist())                    # the demonstrations' first frames still train
    assert (d["state"][sp.obs_indices[:, 0], 0] == 103).any()   # the hand-over's history is the policy's frame
    everything = SequenceSampler({k: v for k, v in d.items() if k != "target"}, s.episode_ends, 4, 2, 2)
    assert len(everything) == len(sp) + 4
