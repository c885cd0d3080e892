"""Rotations and rigid transforms with numpy, batched over leading dimensions.

Conventions:
- rot6d is the first two columns of a rotation matrix, column-major:
  ``[R00, R10, R20, R01, R11, R21]``. It is decoded by Gram–Schmidt, so any input whose two
  3-vectors are non-zero and not parallel maps to a proper rotation (det = +1).
- A pose is a 4x4 homogeneous transform ``T = [[R, p], [0, 0, 0, 1]]``; ``compose(A, B) = A @ B``.
"""

from __future__ import annotations

import numpy as np

# Below this norm a rot6d column (or its orthogonalised second column) carries no direction.
DEGENERATE_EPS = 1e-9


def _as_float_array(x: np.ndarray, name: str, trailing: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim < len(trailing) or arr.shape[-len(trailing):] != trailing:
        expected = "(..., " + ", ".join(str(t) for t in trailing) + ")"
        raise ValueError(f"{name}: expected shape {expected}, got {np.shape(x)}")
    return arr


def rot6d_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 6) rot6d ``[R00, R10, R20, R01, R11, R21]``."""
    R = _as_float_array(rotation, "rotation", (3, 3))
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(rot6d: np.ndarray) -> np.ndarray:
    """(..., 6) rot6d -> (..., 3, 3) proper rotations by Gram–Schmidt.

    The first column is normalised; the second is made orthogonal to it and normalised; the
    third is their cross product. Raises ValueError when a column is (near) zero or the two
    columns are (near) parallel, since no rotation is defined then.
    """
    r = _as_float_array(rot6d, "rot6d", (6,))
    a1 = r[..., 0:3]
    a2 = r[..., 3:6]
    if not np.all(np.isfinite(r)):
        raise ValueError("rot6d: contains non-finite values")
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    zero_first = n1[..., 0] < DEGENERATE_EPS
    if np.any(zero_first):
        where = tuple(np.argwhere(zero_first)[0].tolist())
        raise ValueError(f"rot6d: first column [R00, R10, R20] is zero at index {where}")
    b1 = a1 / n1
    a2_orth = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(a2_orth, axis=-1, keepdims=True)
    # Relative threshold: a long second column nearly parallel to the first is still degenerate.
    degenerate_second = n2[..., 0] < DEGENERATE_EPS * np.maximum(1.0, np.linalg.norm(a2, axis=-1))
    if np.any(degenerate_second):
        where = tuple(np.argwhere(degenerate_second)[0].tolist())
        raise ValueError(
            f"rot6d: second column [R01, R11, R21] is zero or parallel to the first at index {where}"
        )
    b2 = a2_orth / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def exp_so3(axis_angle: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis * angle, radians) -> (..., 3, 3) rotations (Rodrigues)."""
    w = _as_float_array(axis_angle, "axis_angle", (3,))
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    # Series expansions near zero keep the result exact to double precision.
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def rotation_angle(rotation: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians, in [0, pi]) of (..., 3, 3) rotations, accurate for small angles too."""
    R = _as_float_array(rotation, "rotation", (3, 3))
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    sin = np.linalg.norm(vee, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def rotation_error(rotation_a: np.ndarray, rotation_b: np.ndarray) -> np.ndarray:
    """Angle (radians) of the rotation taking ``rotation_a`` to ``rotation_b``."""
    Ra = _as_float_array(rotation_a, "rotation_a", (3, 3))
    Rb = _as_float_array(rotation_b, "rotation_b", (3, 3))
    return rotation_angle(np.swapaxes(Ra, -1, -2) @ Rb)


def is_rotation(rotation: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """True where (..., 3, 3) is orthonormal with determinant +1 (within ``tol``)."""
    R = _as_float_array(rotation, "rotation", (3, 3))
    orth = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1)) <= tol
    return orth & (np.abs(np.linalg.det(R) - 1.0) <= tol)


def pose_matrix(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(..., 3) positions and (..., 3, 3) rotations -> (..., 4, 4) homogeneous transforms."""
    p = _as_float_array(position, "position", (3,))
    R = _as_float_array(rotation, "rotation", (3, 3))
    batch = np.broadcast_shapes(p.shape[:-1], R.shape[:-2])
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def pose_from_pos_rot6d(position: np.ndarray, rot6d: np.ndarray) -> np.ndarray:
    """(..., 3) positions and (..., 6) rot6d -> (..., 4, 4) transforms (rotation by Gram–Schmidt)."""
    return pose_matrix(position, matrix_from_rot6d(rot6d))


def split_pose(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) transforms -> ((..., 3) positions, (..., 3, 3) rotations)."""
    T = _as_float_array(pose, "pose", (4, 4))
    return T[..., :3, 3].copy(), T[..., :3, :3].copy()


def pose_to_pos_rot6d(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) transforms -> ((..., 3) positions, (..., 6) rot6d)."""
    p, R = split_pose(pose)
    return p, rot6d_from_matrix(R)


def compose(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """``pose_a @ pose_b`` for (..., 4, 4) transforms (broadcasting over leading dimensions)."""
    A = _as_float_array(pose_a, "pose_a", (4, 4))
    B = _as_float_array(pose_b, "pose_b", (4, 4))
    return A @ B


def invert(pose: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms: ``[[Rᵀ, -Rᵀ p], [0, 1]]``."""
    p, R = split_pose(pose)
    Rt = np.swapaxes(R, -1, -2)
    return pose_matrix(-(Rt @ p[..., None])[..., 0], Rt)
