import numpy as np

from cbfocus.perception.gripper import gripper_model_points


def test_model_points_follow_pose_and_width():
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    p = gripper_model_points(T, 0.06, n=120, seed=1)
    assert p.shape == (120, 3)
    local = p - T[:3, 3]
    assert np.abs(local[:, 1]).max() <= 0.1 + 1e-6
    fingers = local[local[:, 2] > -0.044]
    assert np.abs(fingers[:, 1]).min() >= 0.03 - 1e-6  # fingers sit outside the opening
    closed = gripper_model_points(T, 0.0, n=120, seed=1) - T[:3, 3]
    assert np.abs(closed[closed[:, 2] > -0.044][:, 1]).max() < np.abs(fingers[:, 1]).max()
    R = np.eye(4)
    R[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    pr = gripper_model_points(R, 0.06, n=120, seed=1)
    np.testing.assert_allclose(pr[:, 0], -gripper_model_points(np.eye(4), 0.06, 120, 1)[:, 1], atol=1e-6)


def _reference_model_points(tcp_pose, width, n, seed):
    """The sampler the stored data sets were made with: one generator, drawn box by box."""
    rng = np.random.default_rng(seed)

    def box(lo, hi, k):
        p = rng.uniform(lo, hi, size=(k, 3))
        axis, side = rng.integers(0, 3, size=k), rng.integers(0, 2, size=k)
        p[np.arange(k), axis] = np.where(side == 1, hi[axis], lo[axis])
        return p

    n_palm = n // 3
    n_f = (n - n_palm) // 2
    half = max(float(width), 0.0) / 2.0
    parts = [box(np.array([-0.01, -0.10, -0.065]), np.array([0.01, 0.10, -0.045]), n_palm)]
    for sign, k in ((1.0, n_f), (-1.0, n - n_palm - n_f)):
        lo, hi = np.array([-0.01, -0.0105, -0.045]), np.array([0.01, 0.0105, 0.0])
        lo[1] += sign * (half + 0.0105)
        hi[1] += sign * (half + 0.0105)
        parts.append(box(lo, hi, k))
    p = np.concatenate(parts)
    return (np.c_[p, np.ones(len(p))] @ np.asarray(tcp_pose, np.float64).T)[:, :3].astype(np.float32)


def test_model_points_are_the_data_sets_points(rng):
    """The draws are made once per (n, seed); the points stay bit for bit those of one
    generator drawn at every call, for any pose and width."""
    for _ in range(20):
        T = np.eye(4)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
        T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
        width, n, seed = float(rng.uniform(0, 0.08)), int(rng.choice([32, 100, 121])), int(rng.integers(3))
        np.testing.assert_array_equal(gripper_model_points(T, width, n, seed), _reference_model_points(T, width, n, seed))
