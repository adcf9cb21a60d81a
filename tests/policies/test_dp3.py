"""DP3, the point-cloud baseline, as a policy type: a store of the whole scene's points (no
segmentation) converted from real ManiSkill demonstrations, a few training steps with
``--policy-type dp3``, the served observation identical to the stored one (train as you serve),
and one ``/act`` through every service of a real stack."""

import numpy as np
import pytest

from cbfocus.config import WorkspaceConfig
from cbfocus.sim.convert import convert_demos, load_trajectories
from cbfocus.sim.demos import generate
from cbfocus.training.dataset import EpisodeStore

POINTS = 64


@pytest.fixture(scope="module")
def points_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("dp3")
    assert generate("put_into_bin", root / "demos", 2, workers=1, progress=False) == 2
    stats = convert_demos(root / "demos", root / "points.zarr", "put_into_bin", points_per_node=POINTS,
                          progress=False, frame_stride=8, observation="points")
    assert stats["converted"] == 2, stats
    return root


def test_the_store_holds_the_whole_scenes_points(points_store, tmp_path):
    store = EpisodeStore(points_store / "points.zarr")
    ws = WorkspaceConfig()
    assert store.observation == {"kind": "points", "lo": list(ws.lo), "hi": list(ws.hi)}
    assert store.segmenter == {"name": "none"} and store.max_nodes == 1
    assert all(e["node_names"] == ["scene"] for e in store.episodes)
    pts = np.asarray(store.root["points"][:])[np.asarray(store.root["observed"][:])][:, 0]   # (frames, P, 3)
    assert pts.shape[1:] == (POINTS, 3)
    assert (pts >= np.asarray(ws.lo) - 1e-6).all() and (pts <= np.asarray(ws.hi) + 1e-6).all()
    assert not np.allclose(pts[0], pts[-1])            # the arm and the cube move: the cloud does too
    with pytest.raises(ValueError, match="holds"):     # one observation's frames a store
        convert_demos(points_store / "demos", points_store / "points.zarr", "put_into_bin",
                      points_per_node=POINTS, progress=False, frame_stride=8)


def test_dp3_trains_serves_and_sees_what_it_was_trained_on(points_store, tmp_path):
    from cbfocus.graph.builder import FocusObject, NodeMemory
    from cbfocus.planner.decompose import RuleBasedDecomposer
    from cbfocus.planner.skills import SKILLS
    from cbfocus.policy.checkpoint import load_checkpoint
    from cbfocus.policy.policy import FocusPolicy
    from cbfocus.runner.episode import EpisodeRunner
    from cbfocus.runner.stages import LocalStages
    from cbfocus.sim.convert import convert_env, default_builder, recorded_states
    from cbfocus.sim.env import observation
    from cbfocus.training.__main__ import main

    from cbfocus.training.release import model_card, training_command

    store = points_store / "points.zarr"
    base = ["--store", str(store), "--preset", "tiny", "--steps", "2", "--batch-size", "4"]
    with pytest.raises(SystemExit):   # a scene-graph policy is not trained on points
        main([*base, "--out", str(tmp_path / "sg")])
    with pytest.raises(SystemExit):   # DP3 sets its own graph encoder
        main([*base, "--out", str(tmp_path / "gat"), "--policy-type", "dp3", "--graph-encoder", "gat"])
    assert main([*base, "--out", str(tmp_path / "run"), "--policy-type", "dp3"]) == 0
    with pytest.raises(SystemExit):   # a state of one type is resumed as that type only
        main([*base, "--steps", "3", "--out", str(tmp_path / "run"), "--policy-type", "scene_graph"])
    ck = load_checkpoint(tmp_path / "run" / "checkpoint")
    cfg = ck.config
    assert (cfg.type, cfg.gat.max_nodes, cfg.gat.encoder, cfg.gat.relations) == ("dp3", 1, "concat", False)
    assert list(cfg.workspace.lo) == EpisodeStore(store).observation["lo"] and cfg.points_per_node == POINTS
    assert ck.meta["observation"]["kind"] == "points"
    policy = FocusPolicy.from_checkpoint(tmp_path / "run" / "checkpoint")
    info = policy.info()
    assert (info.type, info.observation, info.workspace) == ("dp3", "points", cfg.workspace)
    assert info.segmenter_mismatch("learned") == info.segmenter_mismatch("oracle") == ""   # no masks to mismatch
    command = training_command(ck.meta, cfg, "runs/dp3")     # the card's command trains the same type
    assert "--policy-type dp3" in command and "--graph-encoder" not in command and "--no-relations" not in command
    card = model_card(ck, tmp_path / "run", None, None, None)
    assert "DP3" in card and "no segmentation" in card and "CBF_SEGMENTER=none" not in card

    # the first stored frame, and what the stack's loop serves the policy for that observation
    first = EpisodeStore(store).episodes[0]
    h5 = points_store / "demos" / first["source"]
    env_info, episodes = load_trajectories(h5)
    episode = next(e for e in episodes if e["episode_id"] == first["episode_id"])
    env = convert_env(env_info)
    try:
        env.reset(seed=episode["episode_seed"])
        u = env.unwrapped
        names = u.episode_bindings()["put_into_bin"]
        u.set_state_dict(recorded_states(h5, int(episode["episode_id"]))[1][0])
        obs = observation(env, u.get_obs())
        runner = EpisodeRunner(LocalStages(default_builder(POINTS), policy), RuleBasedDecomposer())
        st = runner.start(SKILLS["put_into_bin"].text(**names), obs)
        objects = [FocusObject(o.name, o.role) for o in st.plan.sub_goals[0].objects]
        focus = runner.observe(st, 0, obs, objects, NodeMemory.from_dict(st.memory), {})
        served = runner.policy_input(obs, focus, info, {})
        out = runner.act(st, 0, obs)
    finally:
        env.close()
    stored = np.asarray(EpisodeStore(store).root["points"][0, 0])
    assert [n.name for n in served.nodes] == ["scene"] and not served.edges
    np.testing.assert_array_equal(served.nodes[0].points, stored)
    np.testing.assert_array_equal(served.robot_state, np.asarray(EpisodeStore(store).root["state"][0]))
    assert out.actions.shape == (cfg.n_action_steps, cfg.action_dim)
    assert [n.name for n in focus.nodes] == ["gripper", "blue cube", "bin"]   # completion still sees the focus


def test_dp3_acts_through_every_service(points_store, tmp_path):
    """The planner asks the perception service for the whole scene's points (``/scene_points``)
    and the graph and policy services run the dp3 checkpoint: one ``/act`` of a real scene."""
    from cbfocus.sim.env import make_env
    from cbfocus.training.__main__ import main
    from clients.client import FocusClient
    from harness.sim import observation
    from tests.stack import running_stack

    assert main(["--store", str(points_store / "points.zarr"), "--preset", "tiny", "--steps", "2",
                 "--batch-size", "4", "--out", str(tmp_path / "run"), "--policy-type", "dp3"]) == 0
    env = make_env("CBF-PutIntoBin-v1")
    try:
        obs, _ = env.reset(seed=20000)
        with running_stack(tmp_path, {"CBF_CHECKPOINT": str(tmp_path / "run" / "checkpoint"),
                                      "CBF_POINTS_PER_NODE": str(POINTS), "CBF_TORCH_THREADS": "1"}) as st:
            with FocusClient(st.s.url("planner"), timeout=120) as c:
                meta = c.metadata()
                ep = c.new_episode(env.unwrapped.instruction, observation=observation(env, obs))
                r = c.act(ep["episode_id"], 0, observation(env, obs))
    finally:
        env.close()
    assert r.actions.shape == (8, 8) and np.isfinite(r.actions).all()
    assert (meta["type"], meta["observation"], meta["points_per_node"]) == ("dp3", "points", POINTS)


def test_dp3_refuses_a_store_of_focused_graphs(tmp_path, minilm):
    """Train as you serve: a points policy on a store of focused graphs is refused by what differs
    (the observation), before any shape check."""
    from cbfocus.config import TrainConfig, preset
    from cbfocus.policies import get_policy_type
    from cbfocus.training.synthetic import make_dataset, task_config
    from cbfocus.training.trainer import Trainer

    make_dataset(str(tmp_path / "data"), 2, True, task_config())
    store = EpisodeStore(tmp_path / "data")
    cfg = get_policy_type("dp3").configured(preset("tiny", state_dim=store.state_dim, action_dim=store.action_dim,
                                                   points_per_node=store.points_per_node))
    with pytest.raises(ValueError, match="'dp3' policy is served .*points.* holds .*'graph'"):
        Trainer(store, cfg, TrainConfig(num_steps=1, batch_size=2), tmp_path / "run", minilm)
