"""Demonstrations -> scene-graph episodes, through the one focus path: a recorded expert run
replays with the camera on, every frame keeps only its skill's objects, the store resumes; the
replay renders to an mp4 with the graph overlay."""

import numpy as np
import pytest

from cbfocus.sim.convert import convert_demos, load_trajectories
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
    assert stats["converted"] == 1 and stats["diverged"] == 0 and stats["episodes_in_store"] == 1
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
