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


def _reference_fps(points, n, seed=0):
    """The loop the stored data sets were sampled with (per coordinate, float32)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    chosen = np.empty(n, dtype=np.int64)
    c = chosen[0] = rng.integers(len(pts))
    x, y, z = (np.ascontiguousarray(pts[:, k]) for k in range(3))
    dist = (x - x[c]) ** 2 + (y - y[c]) ** 2 + (z - z[c]) ** 2
    for i in range(1, n):
        c = chosen[i] = int(dist.argmax())
        dist = np.minimum(dist, (x - x[c]) ** 2 + (y - y[c]) ** 2 + (z - z[c]) ** 2)
    return pts[chosen]


@pytest.mark.parametrize("m", [101, 150, 700, 3000])
def test_same_choice_as_the_data_sets_loop(rng, m):
    """Point for point the samples of the loop the training data went through, ties included
    (grid clouds and duplicated points have many equal distances)."""
    for trial in range(10):
        pts = (rng.normal(size=(m, 3)) * rng.uniform(0.005, 0.3)).astype(np.float32) + rng.uniform(-1, 1, 3)
        if trial % 3 == 1:   # a depth-image-like grid: many exactly equal distances
            g = np.stack(np.meshgrid(*[np.arange(12)] * 3, indexing="ij"), -1).reshape(-1, 3)[:m] * 0.004
            pts = g.astype(np.float32) + np.float32(0.5)
        if trial % 3 == 2:   # duplicated points
            pts = np.concatenate([pts[: m // 2], pts[: m - m // 2]])
        for n in (32, 100):
            np.testing.assert_array_equal(farthest_point_sample(pts, n, seed=trial), _reference_fps(pts, n, seed=trial))
