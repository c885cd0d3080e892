"""The canonical 32-d state/action container.

Layout (one 10-d slot per arm, slot 0 first; single-arm platforms fill slot 0 only):

    dims  0– 9  slot 0: x, y, z (metres, arm base frame), rot6d (6), gripper (1)
    dims 10–19  slot 1: same layout for the second arm (zero for a single arm)
    dims 20–31  unused, always zero

rot6d is ``[R00, R10, R20, R01, R11, R21]`` (first two columns of R, column-major).
All functions accept leading batch dimensions: ``(..., 32)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kinematics.se3 import matrix_from_rot6d, pose_matrix, rot6d_from_matrix

CONTAINER_DIM = 32
SLOT_DIM = 10
MAX_ARMS = 2
USED_DIMS = MAX_ARMS * SLOT_DIM  # 20: dims 20–31 are padding
# Offsets inside a slot.
POSITION = slice(0, 3)
ROT6D = slice(3, 9)
GRIPPER = 9


def slot_slice(slot: int) -> slice:
    """Container dims of one arm's slot: slot 0 -> 0:10, slot 1 -> 10:20."""
    if slot not in (0, 1):
        raise ValueError(f"slot: expected 0 or 1, got {slot!r}")
    return slice(slot * SLOT_DIM, (slot + 1) * SLOT_DIM)


def _dims(slot: int, part: slice | int) -> str:
    """Human-readable container dims of a slot part, for error messages."""
    base = slot * SLOT_DIM
    if isinstance(part, int):
        return f"dim {base + part}"
    return f"dims {base + part.start}–{base + part.stop - 1}"


def _check_num_arms(num_arms: int) -> None:
    if num_arms not in (1, 2):
        raise ValueError(f"num_arms: expected 1 or 2, got {num_arms!r}")


def as_container(x: np.ndarray, name: str = "container") -> np.ndarray:
    """Float64 view of a (..., 32) array; raises ValueError naming ``name`` on bad shape or values."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != CONTAINER_DIM:
        raise ValueError(f"{name}: expected shape (..., {CONTAINER_DIM}), got {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        bad = sorted(set(np.argwhere(~np.isfinite(arr))[:, -1].tolist()))
        raise ValueError(f"{name}: non-finite values in dims {bad}")
    return arr


def slot_vector(pose: np.ndarray, gripper: np.ndarray | float) -> np.ndarray:
    """(..., 4, 4) pose and (...) gripper -> (..., 10) slot ``[x, y, z, rot6d, gripper]``."""
    T = np.asarray(pose, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"pose: expected shape (..., 4, 4), got {T.shape}")
    g = np.broadcast_to(np.asarray(gripper, dtype=np.float64), T.shape[:-2])
    return np.concatenate([T[..., :3, 3], rot6d_from_matrix(T[..., :3, :3]), g[..., None]], axis=-1)


def pack(
    poses: Sequence[np.ndarray], grippers: Sequence[np.ndarray | float]
) -> np.ndarray:
    """Pack one or two arms into the container.

    ``poses[i]`` is arm i's (..., 4, 4) end-effector pose in its own base frame and
    ``grippers[i]`` its (...) gripper value; arm 0 goes to slot 0. Unused dims are zero.
    """
    if len(poses) not in (1, 2) or len(grippers) != len(poses):
        raise ValueError(
            f"pack: expected 1 or 2 poses with as many grippers, got {len(poses)} poses and "
            f"{len(grippers)} grippers"
        )
    slots = [slot_vector(T, g) for T, g in zip(poses, grippers, strict=True)]
    batch = np.broadcast_shapes(*(s.shape[:-1] for s in slots))
    out = np.zeros((*batch, CONTAINER_DIM))
    for i, s in enumerate(slots):
        out[..., slot_slice(i)] = s
    return out


def unpack(container: np.ndarray, num_arms: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Container (..., 32) -> ``[(pose (..., 4, 4), gripper (...)), ...]`` for ``num_arms`` arms.

    Rotations are decoded by Gram–Schmidt, so slightly non-orthonormal rot6d (model output)
    yields proper rotations. Dims beyond the requested arms are not read.
    """
    _check_num_arms(num_arms)
    x = as_container(container)
    return [(slot_poses(x, slot), slot_gripper(x, slot)) for slot in range(num_arms)]


def slot_poses(container: np.ndarray, slot: int) -> np.ndarray:
    """(..., 4, 4) end-effector poses of one slot (rotation by Gram–Schmidt)."""
    x = as_container(container)
    s = x[..., slot_slice(slot)]
    try:
        R = matrix_from_rot6d(s[..., ROT6D])
    except ValueError as err:
        raise ValueError(f"slot {slot} rot6d ({_dims(slot, ROT6D)}): {err}") from err
    return pose_matrix(s[..., POSITION], R)


def slot_gripper(container: np.ndarray, slot: int) -> np.ndarray:
    """(...) gripper channel of one slot (dim 9 or 19)."""
    return as_container(container)[..., slot_slice(slot).start + GRIPPER].copy()


def infer_num_arms(state: np.ndarray) -> int:
    """1 or 2 from a (32,) state: slot 1 is active when it is not all zero.

    A valid slot always has a non-zero rot6d (unit columns), so an all-zero slot 1 means one arm.
    """
    x = as_container(state, "state")
    if x.ndim != 1:
        raise ValueError(f"state: expected shape ({CONTAINER_DIM},), got {x.shape}")
    return 2 if np.any(x[slot_slice(1)] != 0.0) else 1


def validate_container(
    x: np.ndarray,
    num_arms: int,
    name: str = "state",
    rot6d_tol: float = 1e-3,
) -> np.ndarray:
    """Check a (..., 32) container for ``num_arms`` arms and return it as float64.

    Checks: shape and finiteness; dims 20–31 zero; for one arm, dims 10–19 zero; each active
    slot's rot6d columns have unit norm and are orthogonal within ``rot6d_tol``. Errors name
    the offending dims and what was expected.
    """
    _check_num_arms(num_arms)
    arr = as_container(x, name)
    padding = arr[..., USED_DIMS:]
    if np.any(padding != 0.0):
        bad = sorted(set((np.argwhere(padding != 0.0)[:, -1] + USED_DIMS).tolist()))
        raise ValueError(f"{name}: dims 20–31 must be zero (unused), got non-zero values in dims {bad}")
    if num_arms == 1:
        slot1 = arr[..., slot_slice(1)]
        if np.any(slot1 != 0.0):
            bad = sorted(set((np.argwhere(slot1 != 0.0)[:, -1] + SLOT_DIM).tolist()))
            raise ValueError(
                f"{name}: single-arm container must have dims 10–19 zero (slot 1 unused), got non-zero "
                f"values in dims {bad}"
            )
    for slot in range(num_arms):
        r6 = arr[..., slot_slice(slot)][..., ROT6D]
        c1, c2 = r6[..., 0:3], r6[..., 3:6]
        n1 = np.linalg.norm(c1, axis=-1)
        n2 = np.linalg.norm(c2, axis=-1)
        dot = np.sum(c1 * c2, axis=-1)
        base = slot * SLOT_DIM
        if np.any(np.abs(n1 - 1.0) > rot6d_tol):
            raise ValueError(
                f"{name}: slot {slot} rot6d first column (dims {base + 3}–{base + 5}) must have unit "
                f"norm, got norm {float(n1.flat[np.argmax(np.abs(n1 - 1.0))]):.6g}"
            )
        if np.any(np.abs(n2 - 1.0) > rot6d_tol):
            raise ValueError(
                f"{name}: slot {slot} rot6d second column (dims {base + 6}–{base + 8}) must have unit "
                f"norm, got norm {float(n2.flat[np.argmax(np.abs(n2 - 1.0))]):.6g}"
            )
        if np.any(np.abs(dot) > rot6d_tol):
            raise ValueError(
                f"{name}: slot {slot} rot6d columns (dims {base + 3}–{base + 5} and {base + 6}–{base + 8}) "
                f"must be orthogonal, got dot product {float(dot.flat[np.argmax(np.abs(dot))]):.6g}"
            )
    return arr


# ---------------------------------------------------------------------------------- joint space
# A joint-space policy's container holds, per arm in order, its joint targets then its gripper
# (openpi's ALOHA: 6 joints + gripper, twice = 14 dims); the rest is zero.


def joint_slices(joint_counts: Sequence[int]) -> list[tuple[slice, int]]:
    """(joints slice, gripper dim) per arm for arms of `joint_counts` joints, packed from dim 0."""
    out, start = [], 0
    for n in joint_counts:
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"joint_counts: expected positive integers, got {list(joint_counts)}")
        out.append((slice(start, start + n), start + n))
        start += n + 1
    if start > CONTAINER_DIM:
        raise ValueError(f"joint_counts {list(joint_counts)}: {start} dims (joints + grippers) exceed the "
                         f"container's {CONTAINER_DIM}")
    return out


def pack_joints(joints: Sequence[np.ndarray], grippers: Sequence[np.ndarray | float]) -> np.ndarray:
    """Per-arm joint vectors (..., n_i) and grippers (...) -> (..., 32) joint-space container."""
    if len(joints) != len(grippers) or not joints:
        raise ValueError("pack_joints: expected one gripper per arm and at least one arm")
    qs = [np.asarray(q, dtype=np.float64) for q in joints]
    lead = qs[0].shape[:-1]
    out = np.zeros((*lead, CONTAINER_DIM))
    for (dims, grip), q, g in zip(joint_slices([q.shape[-1] for q in qs]), qs, grippers, strict=True):
        out[..., dims] = q
        out[..., grip] = g
    return out


def unpack_joints(container: np.ndarray,
                  joint_counts: Sequence[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(..., 32) joint-space container -> per-arm joints (..., n_i) and grippers (...)."""
    x = as_container(container)
    slices = joint_slices(joint_counts)
    return [x[..., dims] for dims, _ in slices], [x[..., grip] for _, grip in slices]
