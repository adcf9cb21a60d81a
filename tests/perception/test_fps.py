import numpy as np
import pytest

from cbfocus.perception.fps import farthest_point_sample


def test_deterministic_and_spread(rng):
    pts = rng.normal(size=(2000, 3)).astype(np.float32)
    a = farthest_point_sample(pts, 64, seed=3)
    b = farthest_point_sample(pts, 64, seed=3)
    c = farthest_point_sample(pts, 64, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (64, 3) and a.dtype == np.float32
    # FPS covers the cloud better than random picks: larger minimum pairwise distance
    def min_gap(x):
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        return d[~np.eye(len(x), dtype=bool)].min()
    rand = pts[rng.choice(len(pts), 64, replace=False)]
    assert min_gap(a) > 2 * min_gap(rand)
    # every sample is a point of the input
    assert all(np.any(np.all(pts == p, axis=1)) for p in a)


def test_padding_by_repetition():
    pts = np.arange(9, dtype=np.float32).reshape(3, 3)
    out = farthest_point_sample(pts, 7)
    np.testing.assert_array_equal(out, pts[[0, 1, 2, 0, 1, 2, 0]])


def test_errors():
    with pytest.raises(ValueError):
        farthest_point_sample(np.zeros((0, 3)), 4)
    with pytest.raises(ValueError):
        farthest_point_sample(np.zeros((5, 3)), 0)
