import numpy as np
import pytest

from cbfocus.perception.camera import Camera, depth_to_points, fuse_points, project_points
from tests.helpers import look_at_camera, render_boxes


def test_lift_recovers_known_points(rng):
    cam = look_at_camera([0.5, 0.3, 0.6], size=48)
    pts_world = rng.uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.1], size=(50, 3))
    uv = project_points(pts_world, cam)
    ok = (uv >= 0).all(1) & (uv < 47.5).all(1)
    pts_world, uv = pts_world[ok], uv[ok]
    # place each point exactly on a pixel centre by re-deriving its world point from rounded pixels
    u, v = np.round(uv).astype(int).T
    w2c = np.linalg.inv(cam.cam2world)
    z = (np.c_[pts_world, np.ones(len(pts_world))] @ w2c.T)[:, 2]
    depth = np.zeros((48, 48), np.float32)
    depth[v, u] = z
    got = depth_to_points(depth, cam)
    K = cam.intrinsics
    expect_cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z, np.ones_like(z)], 1)
    expect = (expect_cam @ cam.cam2world.T)[:, :3]
    uniq = {(a, b) for a, b in zip(v, u)}
    assert len(got) == len(uniq)
    d = np.linalg.norm(got[:, None] - expect[None], axis=-1).min(1)
    assert d.max() < 1e-5


def test_millimetres_and_invalid_depth():
    cam = Camera(np.array([[10, 0, 1.5], [0, 10, 1.5], [0, 0, 1]]), np.eye(4), far=2.0)
    d_m = np.array([[0.5, 0.0, np.nan, np.inf], [3.0, 1.0, -1.0, 2.0], [1, 1, 1, 1], [1, 1, 1, 1]], np.float32)
    pts = depth_to_points(d_m, cam)
    assert len(pts) == 1 + 2 + 8  # 0.5; 1.0 and 2.0 (== far, kept); the two rows of ones
    assert np.isfinite(pts).all()
    d_mm = np.full((4, 4), 1000, np.uint16)
    d_mm[0, 0] = 0
    pts_mm = depth_to_points(d_mm, cam)
    assert len(pts_mm) == 15
    np.testing.assert_allclose(pts_mm[:, 2], 1.0)
    # pixel (u=1.5, v=1.5) is the principal point -> x = y = 0
    c = depth_to_points(np.ones((4, 4), np.float32), cam)
    np.testing.assert_allclose(c[:, :2].mean(0), 0.0, atol=1e-6)


def test_fuse_two_cameras_sees_both_sides():
    box = (2, [-0.02, -0.02, 0.0], [0.02, 0.02, 0.04], (255, 0, 0))
    cams = [look_at_camera([0.4, 0.0, 0.3]), look_at_camera([-0.4, 0.0, 0.3])]
    depths, masks = [], []
    for c in cams:
        d, seg, _ = render_boxes(c, [box])
        depths.append(d)
        masks.append(seg == 2)
    fused = fuse_points(depths, cams, masks)
    single = depth_to_points(depths[0], cams[0], masks[0])
    assert fused[:, 0].min() < -0.019 and fused[:, 0].max() > 0.019
    assert single[:, 0].min() > -0.019  # one camera does not see the far face
    assert np.all(np.abs(fused[:, :2]) < 0.0201) and fused[:, 2].max() < 0.0401


def test_bad_inputs():
    cam = Camera(np.eye(3) * 10, np.eye(4))
    with pytest.raises(ValueError):
        depth_to_points(np.zeros((2, 2, 2)), cam)
    with pytest.raises(ValueError):
        depth_to_points(np.zeros((2, 2), np.float32), cam, mask=np.zeros((3, 3), bool))
    with pytest.raises(ValueError):
        Camera(np.full((3, 3), np.nan), np.eye(4))
    with pytest.raises(ValueError):
        fuse_points([np.zeros((2, 2))], [cam, cam])


def test_masked_lift_is_the_masked_subset_of_the_whole_lift(rng):
    """Lifting only a mask's pixels gives the same points, in the same order, as lifting the
    whole image and keeping the mask's valid pixels (float metres and integer millimetres)."""
    cam = look_at_camera([0.5, 0.3, 0.6], size=48)
    depth = rng.uniform(0.2, 1.5, (48, 48)).astype(np.float32)
    depth[rng.random((48, 48)) < 0.2] = 0.0
    depth[rng.random((48, 48)) < 0.05] = np.nan
    mask = rng.random((48, 48)) < 0.3
    for d in (depth, np.nan_to_num(depth * 1000).astype(np.uint16)):
        whole = depth_to_points(d, cam)
        keep = np.isfinite(depth) & (depth > 0)
        if d.dtype == np.uint16:
            keep = d > 0
        order = np.flatnonzero(keep)
        sel = np.isin(order, np.flatnonzero(mask & keep))
        np.testing.assert_array_equal(depth_to_points(d, cam, mask), whole[sel])
