"""Scene helpers for tests (the library's synthetic box scenes)."""

from cbfocus.scenes import look_at_camera, render_boxes  # noqa: F401


def put(actor, xyz, yaw: float = 0.0) -> None:
    """Place a ManiSkill actor (one env) at ``xyz`` with ``yaw`` about the vertical."""
    import numpy as np
    import torch
    from mani_skill.utils.structs import Pose

    q = [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]
    actor.set_pose(Pose.create_from_pq(p=torch.tensor([xyz], dtype=torch.float32), q=q))


def shift(actor, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> None:
    """Move a ManiSkill actor (one env) by (dx, dy, dz), keeping its orientation."""
    from mani_skill.utils.structs import Pose

    p = actor.pose.p.clone()
    p[:, 0] += dx
    p[:, 1] += dy
    p[:, 2] += dz
    actor.set_pose(Pose.create_from_pq(p=p, q=actor.pose.q))
