"""SE(3)/SO(3) helpers on scipy.spatial.transform: relative poses, composition, interpolation.

Poses are 4x4 homogeneous matrices (or stacks of them, shape (N, 4, 4)); `T_a_b` maps points from
frame b into frame a. Units: metres and radians.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def make_pose(R: np.ndarray | Rotation, t: np.ndarray) -> np.ndarray:
    """A 4x4 pose (or a stack) from rotations (matrices or a Rotation) and translations."""
    Rm = R.as_matrix() if isinstance(R, Rotation) else np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(Rm.shape[:-2] + (4, 4))
    T[..., :3, :3] = Rm
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a pose or a stack of poses, using R^T."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Compose poses left to right: compose(A, B, C) = A @ B @ C (broadcasts over stacks)."""
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


def relative(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """The pose of b in a's frame: inv(T_a) @ T_b (broadcasts over stacks)."""
    return invert(T_a) @ T_b


def consecutive_relative(poses: np.ndarray) -> np.ndarray:
    """Relative poses between consecutive frames: out[k] = inv(poses[k]) @ poses[k+1], shape (N-1, 4, 4)."""
    return relative(poses[:-1], poses[1:])


def integrate_relative(rel: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """Chain relative poses into absolute ones: out[0] = start, out[k+1] = out[k] @ rel[k]."""
    out = np.empty((rel.shape[0] + 1, 4, 4))
    out[0] = np.eye(4) if start is None else start
    for k in range(rel.shape[0]):
        out[k + 1] = out[k] @ rel[k]
    return out


def pose_to_vec(T: np.ndarray) -> np.ndarray:
    """Translation plus rotation vector, shape (..., 6), from a pose or a stack."""
    rv = Rotation.from_matrix(T[..., :3, :3]).as_rotvec()
    return np.concatenate([T[..., :3, 3], rv], axis=-1)


def vec_to_pose(v: np.ndarray) -> np.ndarray:
    """A pose (or a stack) from translation plus rotation vector, shape (..., 6)."""
    v = np.asarray(v, dtype=float)
    return make_pose(Rotation.from_rotvec(v[..., 3:6]), v[..., :3])


def rotation_angle(T_or_R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of poses or rotation matrices (the geodesic distance to identity)."""
    R = T_or_R[..., :3, :3]
    return np.linalg.norm(Rotation.from_matrix(R).as_rotvec(), axis=-1)


def kitti_rows_to_poses(rows: np.ndarray) -> np.ndarray:
    """KITTI pose-file rows (N, 12), a row-major 3x4 [R|t], to (N, 4, 4) poses."""
    rows = np.asarray(rows, dtype=float).reshape(-1, 12)
    T = np.zeros((rows.shape[0], 4, 4))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    return T


def poses_to_kitti_rows(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses to KITTI pose-file rows (N, 12)."""
    return np.asarray(poses)[:, :3, :].reshape(-1, 12)


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses at query times: linear in translation, SLERP in rotation; queries must lie in [times[0], times[-1]]."""
    times = np.asarray(times, dtype=float)
    query = np.asarray(query, dtype=float)
    if query.size and (query.min() < times[0] or query.max() > times[-1]):
        raise ValueError(f"query times {query.min():.6f}..{query.max():.6f} s lie outside "
                         f"{times[0]:.6f}..{times[-1]:.6f} s; no extrapolation")
    slerp = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))
    t = np.stack([np.interp(query, times, poses[:, i, 3]) for i in range(3)], axis=-1)
    return make_pose(slerp(query), t)
