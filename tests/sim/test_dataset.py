"""The data set in one command: demonstrations, then one store through the focus path, a
manifest with every skill's seeds; a second run finds everything there and does nothing."""

import json

import numpy as np
import pytest

from cbfocus.sim.__main__ import main
from cbfocus.sim.dataset import build_dataset, demo_seeds
from cbfocus.training.dataset import EpisodeStore


def test_dataset_command_builds_and_resumes(tmp_path, capsys):
    out = tmp_path / "data"
    assert main(["dataset", "--out", str(out), "-n", "1", "--workers", "1", "--points", "32",
                 "--skills", "put_into_bin", "take_out_of_bin"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["episodes"] == 2 and printed["frame_stride"] == 4
    store = EpisodeStore(out / "skills.zarr")
    assert [e["skill"] for e in store.episodes] == ["put_into_bin", "take_out_of_bin"] and store.frame_stride == 4
    d = store.load()
    assert d["observed"].sum() == sum(len(range(0, n, 4)) for n in np.diff(np.r_[0, store.episode_ends]))
    seeds = demo_seeds(out / "dataset.json")
    assert set(seeds) == {"put_into_bin", "take_out_of_bin"} and all(len(v) == 1 for v in seeds.values())
    again = build_dataset(out, 1, workers=1, points_per_node=32, skills=["put_into_bin", "take_out_of_bin"], progress=False)
    assert again["episodes"] == 2 and all(v["converted"] == 0 for v in again["last_run"].values())
    with pytest.raises(ValueError, match="points per node"):
        build_dataset(out, 1, workers=1, points_per_node=100, skills=["put_into_bin"], progress=False)


def test_composition_layout_demonstrations_join_the_store(tmp_path):
    """``composition_layouts``: a tool skill gets demonstrations in the composition layout too,
    from their own seeds, converted into the same store with the layout replayed (the pushed
    cube's node starts left of the middle, where the composition scene puts it)."""
    from cbfocus.sim.dataset import LAYOUT_SEED_BASE

    out = tmp_path / "data"
    m = build_dataset(out, 1, workers=1, points_per_node=32, skills=["push_cube_with_stick"], progress=False,
                      composition_layouts=1)
    store = EpisodeStore(out / "skills.zarr")
    seeds = [int(e["seed"]) for e in store.episodes]
    assert len(seeds) == 2 and seeds[0] < LAYOUT_SEED_BASE <= seeds[1]
    assert sorted(m["seeds"]["push_cube_with_stick"]) == sorted(seeds) and m["composition_layouts"] == 1
    assert sorted(demo_seeds(out / "dataset.json")["push_cube_with_stick"]) == sorted(seeds)
    d, _ = store.load_episodes([1])
    node = store.episodes[1]["node_names"].index("green cube")
    y = float(d["points"][0, node, :, 1].mean())
    assert 0.05 <= y <= 0.15, y      # the composition draws the pushed cube at y in [0.06, 0.14]
