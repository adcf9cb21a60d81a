"""The decimated Panda: a tenth of the triangles, the same physics, and a camera picture whose
focused objects are what the original meshes give (a real expert demonstration restored in both)."""

import gymnasium as gym
import numpy as np
import pytest
import trimesh

import cbfocus.sim.tasks  # noqa: F401  (registers the scenes)
from cbfocus.sim.convert import default_builder, load_trajectories, recorded_states, skill_graph
from cbfocus.sim.demos import generate
from cbfocus.sim.robot import decimated_urdf, source_urdf


def _triangles(folder):
    return sum(len(g.faces) for f in sorted(folder.rglob("*.glb")) for g in trimesh.load(f, force="scene").geometry.values())


def test_decimated_copy_keeps_the_urdf_and_collision_meshes(tmp_path):
    made = decimated_urdf(tmp_path)
    src = source_urdf()
    assert made.read_text() == src.read_text()                       # same relative paths, same joints
    assert made.with_suffix(".srdf").read_bytes() == src.with_suffix(".srdf").read_bytes()
    collision = sorted((src.parent / "franka_description/meshes/collision").iterdir())
    assert collision and all((made.parent / p.relative_to(src.parent)).read_bytes() == p.read_bytes() for p in collision)
    before = _triangles(src.parent / "franka_description/meshes/visual")
    after = _triangles(made.parent / "franka_description/meshes/visual")
    assert before > 100_000 and after < 0.15 * before
    assert decimated_urdf(tmp_path) == made and len(list(tmp_path.iterdir())) == 1   # made once


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    assert generate("stack_cube", out, 1, workers=1, progress=False) == 1
    h5 = next(out.glob("*.h5"))
    info, episodes = load_trajectories(h5)
    return h5, info, episodes[0]


def _env(info, visuals):
    return gym.make(info["env_id"], **{**info["env_kwargs"], "obs_mode": "rgb+depth+segmentation", "robot_visuals": visuals})


def test_same_physics_and_the_same_focused_objects(demo):
    h5, info, episode = demo
    actions, states = recorded_states(h5, int(episode["episode_id"]))
    envs = {v: _env(info, v) for v in ("original", "decimated")}
    try:
        skill = "stack_cube"
        for env in envs.values():
            env.reset(seed=episode["episode_seed"])
        names = envs["original"].unwrapped.episode_bindings()[skill]
        # the recorded actions replayed in both: the same states, step for step
        for a in actions[:60]:
            for env in envs.values():
                env.step(a)
        s = {v: e.unwrapped.get_state_dict() for v, e in envs.items()}
        for k, per in s["original"].items():
            for name, x in per.items():
                assert np.array_equal(np.asarray(x), np.asarray(s["decimated"][k][name])), (k, name)
        # the recorded states restored in both: the focused objects as the original meshes show them
        differing, compared = [], 0
        for t in range(0, len(actions), 16):
            graphs, segs = {}, {}
            for v, env in envs.items():
                u = env.unwrapped
                u.set_state_dict(states[t])
                obs = u.get_obs()
                segs[v] = np.asarray(obs["sensor_data"]["base_camera"]["segmentation"][0, ..., 0])
                graphs[v] = skill_graph(env, obs, skill, names, default_builder(64), frame=t)
            differing.append(float((segs["original"] != segs["decimated"]).mean()))
            for a, b in zip(graphs["original"].nodes, graphs["decimated"].nodes):
                assert a.name == b.name
                if a.mask_area == 0:
                    continue
                compared += 1
                assert abs(int(a.mask_area) - int(b.mask_area)) <= max(2, 0.05 * a.mask_area), (t, a.name)
                assert np.linalg.norm(a.points.mean(0) - b.points.mean(0)) < 0.004, (t, a.name)
        assert compared >= 8
        # a reconfiguring reset builds the robot again: still the decimated one, still uid "panda"
        u = envs["decimated"].unwrapped
        u.reset(seed=1, options={"reconfigure": True})
        assert type(u.agent).__name__ == "FocusPanda" and u.robot_uids == "panda"
        assert type(envs["original"].unwrapped.agent).__name__ == "Panda"
        assert u.agent.urdf_path != envs["original"].unwrapped.agent.urdf_path
        assert max(differing) < 0.01        # the arm's outline moves by a pixel here and there
        assert max(differing) > 0           # and the two renders are not the same meshes
    finally:
        for env in envs.values():
            env.close()
