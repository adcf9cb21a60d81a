"""The demonstration generator: parallel workers, successful demos only, seeds recorded,
ManiSkill h5 + json trajectories, and resumption."""

import json

import h5py

from cbfocus.sim.demos import generate, recorded_seeds


def test_generate_parallel_and_resume(tmp_path):
    assert generate("put_into_bin", tmp_path, 2, workers=2, progress=False) == 2
    first = recorded_seeds(tmp_path, "put_into_bin")
    assert len(first) == 2
    assert generate("put_into_bin", tmp_path, 3, workers=2, progress=False) == 3   # only one more is made
    seeds = recorded_seeds(tmp_path, "put_into_bin")
    assert first < seeds and len(seeds) == 3
    jsons = sorted(tmp_path.glob("*.json"))
    assert len(jsons) == 3  # two workers, then one
    for j in jsons:
        doc = json.loads(j.read_text())
        assert doc["env_info"]["env_id"] == "CBF-PutIntoBin-v1"
        assert doc["env_info"]["env_kwargs"]["control_mode"] == "pd_joint_pos"
        with h5py.File(j.with_suffix(".h5")) as h5:
            for ep in doc["episodes"]:
                actions = h5[f"traj_{ep['episode_id']}"]["actions"]
                assert actions.shape == (ep["elapsed_steps"], 8) and ep["success"]
    assert generate("put_into_bin", tmp_path, 3, progress=False) == 3  # nothing missing: nothing made
    assert len(sorted(tmp_path.glob("*.json"))) == 3


def test_env_kwargs_are_recorded_for_the_conversion(tmp_path):
    """A tool skill's demonstrations in the composition layout keep the keyword in their json,
    which the conversion replays the scenes with."""
    assert generate("push_cube_with_stick", tmp_path, 1, progress=False, first_seed=30000,
                    env_kwargs={"layout": "composition"}) == 1
    (j,) = tmp_path.glob("*.json")
    doc = json.loads(j.read_text())
    assert doc["env_info"]["env_kwargs"]["layout"] == "composition"
    assert all(e["episode_seed"] >= 30000 for e in doc["episodes"])
