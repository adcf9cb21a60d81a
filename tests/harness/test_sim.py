"""The simulated robot client drives a real ManiSkill scene through a real stack on loopback:
the planner decomposes the scene's instruction, chunks come back over /act, the simulator
steps, and the record holds the scene's score and the planner's view of the same episode."""

import json

from clients import FocusClient
from harness.sim import main as sim_main
from harness.sim import observation, run_episode


def test_observation_is_what_act_takes():
    import gymnasium as gym

    import cbfocus.sim.tasks  # noqa: F401

    env = gym.make("CBF-PutIntoBin-v1", obs_mode="rgb+depth+segmentation")
    try:
        obs, _ = env.reset(seed=0)
        o = observation(env, obs)
    finally:
        env.close()
    f = o["frames"][0]
    assert f["depth"].shape == (128, 128) and f["rgb"].shape == (128, 128, 3) and f["extrinsics"].shape == (4, 4)
    assert "blue_cube" in f["id_to_name"].values() and o["robot_state"].shape == (9,)
    assert o["gripper"]["tcp_pose"].shape == (4, 4) and not o["gripper"]["closing"]


def test_episode_over_http(stack, tmp_path, capsys):
    with FocusClient(stack.s.url("planner"), timeout=120) as c:
        rec = run_episode(c, "CBF-CubeOutAndIn-v1", seed=1, max_steps=20, video=tmp_path, env_kwargs={"variation": {}})
    assert rec["plan"] == rec["expected_plan"] == [["take_out_of_bin", ["red cube", "bin"]],
                                                   ["put_into_bin", ["blue cube", "bin"]]]   # planned from the scene
    # chunks at steps 0, 8, 16, then one last look at the final state
    assert rec["steps"] == 20 and rec["requests"] == 4 and rec["ended"] == "step limit"
    assert rec["sub_skills"] == {"take_out_of_bin": False, "put_into_bin": False} and rec["score"] == 0.0
    assert rec["video"].endswith(".mp4") and (tmp_path / "CBF-CubeOutAndIn-v1.seed1.mp4").stat().st_size > 1000
    with FocusClient(stack.s.url("planner"), timeout=120) as c:   # half of each chunk executed: asked twice as often
        half = run_episode(c, "CBF-CubeOutAndIn-v1", seed=1, max_steps=20, env_kwargs={"variation": {}}, execute=4)
    assert half["steps"] == 20 and half["requests"] == 6          # steps 0, 4, 8, 12, 16 and the last look
    assert sim_main(["--url", stack.s.url("planner"), "--env", "CBF-PutIntoBin-v1", "--seeds", "0",
                     "--max-steps", "8"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert json.loads(lines[0])["requests"] == 2 and lines[-1].startswith("mean_score: ")
