"""The observation a robot sends, as two services read it: the perception service's camera frames
and gripper, and the same inside the planner's ``/act``. Validated here once (shapes, dtypes,
finite values, real camera matrices and rigid poses), every fault a 422 naming its field."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from cbfocus.graph.builder import CameraFrame
from cbfocus.perception.camera import Camera
from services.common.protocol import NDArray, ServiceError, StrictModel, check_array

MAX_SIDE = 2048
K_TOL = 1e-5      # intrinsics' fixed entries (K[1, 0] and the last row [0, 0, 1])
RIGID_TOL = 1e-3  # extrinsics: max |R^T R - I|, |det R - 1|, and the last row [0, 0, 0, 1]


class CameraFrameIn(StrictModel):
    depth: NDArray = Field(description="(H, W) float metres or integer millimetres; 0 = invalid")
    intrinsics: NDArray = Field(description="(3, 3) float OpenCV camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "
                                            "fx, fy > 0")
    extrinsics: NDArray = Field(description="(4, 4) float camera-to-world pose of the OpenCV camera frame: a rigid "
                                            "transform (orthonormal rotation, det +1, last row [0, 0, 0, 1])")
    rgb: NDArray | None = Field(None, description="(H, W, 3) uint8")
    segmentation: NDArray | None = Field(None, description="(H, W) integer simulator ids")
    id_to_name: dict[int, str] | None = None
    boxes: dict[str, list[float]] | None = Field(None, description="box prompts (x0, y0, x1, y1) for the onnx segmenter")
    far: float = Field(10.0, gt=0)


class GripperIn(StrictModel):
    tcp_pose: NDArray | None = Field(None, description="(4, 4) TCP-to-world pose")
    position: list[float] | None = Field(None, min_length=3, max_length=3, description="TCP position (from tcp_pose if unset)")
    width: float = Field(0.08, ge=0, le=0.2)
    closing: bool = False


_K_ROW, _T_ROW, _I3 = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]), np.eye(3)


def _off(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| (the inputs are finite, checked before)."""
    return float(np.abs(a - b).max())


def _row(a: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in a) + "]"


def check_intrinsics(K: np.ndarray, field: str) -> np.ndarray:
    """A real OpenCV camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (finite, checked
    before): positive focal lengths; any skew ``s``; anything else is a 422 naming ``field``."""
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not (fx > 0 and fy > 0):
        raise ServiceError(422, f"focal lengths must be positive, got fx={fx:.6g}, fy={fy:.6g}", field)
    if not (_off(K[2], _K_ROW) <= K_TOL and abs(float(K[1, 0])) <= K_TOL):   # NaN fails too
        raise ServiceError(422, "not an OpenCV camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: "
                                f"row 1 is {_row(K[1])}, row 2 is {_row(K[2])}", field)
    return K


def check_rigid(T: np.ndarray, field: str) -> np.ndarray:
    """A rigid transform (finite, checked before): last row ``[0, 0, 0, 1]`` and a rotation
    block with ``R^T R = I`` and ``det R = +1`` within :data:`RIGID_TOL`; anything else (a
    scale, a shear, a reflection, a projective row) is a 422 naming ``field``."""
    T = np.asarray(T, np.float64)
    if not _off(T[3], _T_ROW) <= RIGID_TOL:   # NaN fails too
        raise ServiceError(422, f"not a rigid transform: the last row is {_row(T[3])}, expected [0, 0, 0, 1]", field)
    R = T[:3, :3]
    ortho = _off(R.T @ R, _I3)
    det = float(np.linalg.det(R))
    if not (ortho <= RIGID_TOL and abs(det - 1.0) <= RIGID_TOL):
        raise ServiceError(422, "not a rigid transform: the rotation block must be orthonormal with determinant +1 "
                                f"(max |R^T R - I| = {ortho:.3g}, det R = {det:.6g}); no scale, shear or reflection",
                           field)
    return T


def to_camera_frames(frames: list[CameraFrameIn], field: str = "frames") -> list[CameraFrame]:
    out = []
    for i, f in enumerate(frames):
        p = f"{field}.{i}"
        d = check_array(f.depth, f"{p}.depth", dtypes=("float", "uint", "int"), ndim=2)
        h, w = d.shape
        if not (1 <= h <= MAX_SIDE and 1 <= w <= MAX_SIDE):
            raise ServiceError(422, f"image size {h}x{w} outside 1..{MAX_SIDE}", f"{p}.depth")
        if np.issubdtype(d.dtype, np.floating) and not np.isfinite(d).all():
            raise ServiceError(422, "depth contains NaN or inf; send 0 for invalid pixels", f"{p}.depth")
        K = check_intrinsics(check_array(f.intrinsics, f"{p}.intrinsics", dtypes=("float",), shape=(3, 3),
                                         finite=True), f"{p}.intrinsics")
        T = check_rigid(check_array(f.extrinsics, f"{p}.extrinsics", dtypes=("float",), shape=(4, 4), finite=True),
                        f"{p}.extrinsics")
        if f.rgb is not None:
            check_array(f.rgb, f"{p}.rgb", dtypes=("uint8",), shape=(h, w, 3))
        extras: dict = {}
        if f.segmentation is not None:
            extras["segmentation"] = check_array(f.segmentation, f"{p}.segmentation", dtypes=("int", "uint"), shape=(h, w))
            if f.id_to_name is None:
                raise ServiceError(422, "segmentation needs id_to_name", f"{p}.id_to_name")
        if f.id_to_name is not None:
            extras["id_to_name"] = f.id_to_name
        if f.boxes is not None:
            extras["boxes"] = f.boxes
        try:
            cam = Camera(K, T, far=f.far, name=p)
        except ValueError as exc:
            raise ServiceError(422, str(exc), f"{p}.intrinsics") from None
        out.append(CameraFrame(d, cam, f.rgb, extras))
    return out


def tcp_of(g: GripperIn | None, field: str = "gripper") -> tuple[np.ndarray | None, np.ndarray | None]:
    """(tcp_pose 4x4 or None, position 3 or None)."""
    if g is None:
        return None, None
    pose = None
    if g.tcp_pose is not None:
        pose = check_array(g.tcp_pose, f"{field}.tcp_pose", dtypes=("float",), shape=(4, 4), finite=True).astype(np.float64)
    pos = np.asarray(g.position, np.float64) if g.position is not None else (pose[:3, 3] if pose is not None else None)
    if pos is not None and not np.isfinite(pos).all():
        raise ServiceError(422, "contains NaN or inf", f"{field}.position")
    return pose, pos
