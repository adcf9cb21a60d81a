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
