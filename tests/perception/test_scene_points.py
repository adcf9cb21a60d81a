"""The whole scene's points (a ``points`` observation, DP3's): every camera's depth inside the
workspace box, the table left out, farthest-point sampled; deterministic, and a clear error when
nothing lies in the box."""

import numpy as np
import pytest

from cbfocus.graph.builder import SCENE, FocusError, ScenePointsBuilder
from cbfocus.perception.camera import depth_to_points
from cbfocus.perception.scene_points import FPS_POOL, EmptyWorkspace, crop, scene_points, workspace_cloud
from cbfocus.scenes import bin_scene, default_cameras

LO, HI = (-0.45, -0.5, 0.004), (0.45, 0.5, 0.6)


def _frames(size=64):
    scene, cams = bin_scene(), default_cameras(size)
    return [scene.render(c, size)[0] for c in cams], cams


def test_crop_keeps_the_box_and_leaves_the_table_out():
    depths, cams = _frames()
    every = np.concatenate([depth_to_points(d, c) for d, c in zip(depths, cams)])
    cloud = workspace_cloud(depths, cams, LO, HI)
    assert 0 < len(cloud) < len(every)
    assert (cloud[:, 2] >= LO[2]).all()                   # the table top (z = 0) is gone
    assert (np.abs(every[:, 2]) < 1e-3).sum() > len(every) // 4   # and it was most of what the cameras saw
    np.testing.assert_array_equal(crop(every, LO, HI), cloud)


def test_sampling_is_deterministic_and_spread():
    depths, cams = _frames()
    a = scene_points(depths, cams, LO, HI, 128, seed=0)
    b = scene_points(depths, cams, LO, HI, 128, seed=0)
    assert a.shape == (128, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    cloud = workspace_cloud(depths, cams, LO, HI)
    assert len(cloud) > FPS_POOL * 16                     # the thinned path is taken at 16 points
    few = scene_points(depths, cams, LO, HI, 16)
    # both cubes and the bin's walls are in the sample: it spans the scene's extent, not one object
    assert np.ptp(few[:, 0]) > 0.15 and np.ptp(few[:, 1]) > 0.15


def test_an_empty_box_is_a_clear_error():
    depths, cams = _frames()
    with pytest.raises(EmptyWorkspace, match="workspace"):
        scene_points(depths, cams, (2.0, 2.0, 2.0), (3.0, 3.0, 3.0), 32)
    builder = ScenePointsBuilder((2.0, 2.0, 2.0), (3.0, 3.0, 3.0), 32)
    from cbfocus.graph.builder import CameraFrame

    frames = [CameraFrame(d, c) for d, c in zip(depths, cams)]
    with pytest.raises(FocusError) as e:
        builder.node(frames)
    assert e.value.field == "frames"
    node = ScenePointsBuilder(LO, HI, 32).node(frames)
    assert node.name == SCENE and node.points.shape == (32, 3) and node.mask_area == len(workspace_cloud(depths, cams, LO, HI))
    graph = ScenePointsBuilder(LO, HI, 32).build(frames, [], robot_state=np.zeros(9, np.float32)).graph
    assert [n.name for n in graph.nodes] == [SCENE] and graph.edges == []
