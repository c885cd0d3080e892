"""Chunk-relative action representation on the 32-d container.

Each chunk is expressed relative to the pose at which it begins (the state pose sent with the
request), per arm slot, under a named convention stored with the checkpoint:

``world_delta`` (the reference N0-VTLA checkpoints' convention)
    training:   p_rel = p - p_ref,      R_rel = R · R_refᵀ
    inverse:    p = p_rel + p_ref,      R = R_rel · R_ref
``body``
    training:   T_rel = T_ref⁻¹ · T
    inverse:    T = T_ref · T_rel

The gripper channel stays absolute. Dims of inactive slots and the padding dims 20–31 are
passed through unchanged, so each function is the exact inverse of the other.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from kinematics.layout import (
    CONTAINER_DIM,
    POSITION,
    ROT6D,
    as_container,
    infer_num_arms,
    slot_slice,
)
from kinematics.se3 import matrix_from_rot6d, rot6d_from_matrix

Convention = Literal["world_delta", "body"]
CONVENTIONS: tuple[str, ...] = ("world_delta", "body")


def check_convention(convention: str) -> str:
    """Return ``convention`` if known, else raise ValueError listing the known ones."""
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: expected one of {list(CONVENTIONS)}, got {convention!r}")
    return convention


def _prepare(chunk: np.ndarray, state: np.ndarray, chunk_name: str, num_arms: int | None):
    x = as_container(chunk, chunk_name)
    if x.ndim != 2:
        raise ValueError(f"{chunk_name}: expected shape (H, {CONTAINER_DIM}), got {x.shape}")
    s = as_container(state, "state")
    if s.ndim != 1:
        raise ValueError(f"state: expected shape ({CONTAINER_DIM},), got {s.shape}")
    if num_arms is None:
        num_arms = infer_num_arms(s)
    elif num_arms not in (1, 2):
        raise ValueError(f"num_arms: expected 1 or 2, got {num_arms!r}")
    return x, s, num_arms


def _slot_rotations(values: np.ndarray, slot: int, what: str) -> np.ndarray:
    base = slot_slice(slot).start
    try:
        return matrix_from_rot6d(values[..., ROT6D])
    except ValueError as err:
        raise ValueError(f"{what} slot {slot} rot6d (dims {base + 3}–{base + 8}): {err}") from err


def to_relative(
    chunk_abs: np.ndarray,
    state: np.ndarray,
    convention: Convention | str,
    num_arms: int | None = None,
) -> np.ndarray:
    """Absolute chunk (H, 32) -> chunk relative to ``state`` (32,), the training transform.

    ``num_arms`` defaults to what the state holds (slot 1 active when it is not all zero).
    """
    check_convention(convention)
    x, s, num_arms = _prepare(chunk_abs, state, "chunk_abs", num_arms)
    out = x.copy()
    for slot in range(num_arms):
        dims = slot_slice(slot)
        ref, cur = s[dims], x[:, dims]
        R_ref = _slot_rotations(ref, slot, "state")
        R = _slot_rotations(cur, slot, "chunk_abs")
        dp = cur[:, POSITION] - ref[POSITION]
        if convention == "world_delta":
            p_rel = dp
            R_rel = R @ R_ref.T
        else:
            p_rel = dp @ R_ref  # R_refᵀ · (p - p_ref), row-vector form
            R_rel = R_ref.T @ R
        out[:, dims.start + POSITION.start : dims.start + POSITION.stop] = p_rel
        out[:, dims.start + ROT6D.start : dims.start + ROT6D.stop] = rot6d_from_matrix(R_rel)
    return out


def to_absolute(
    chunk_rel: np.ndarray,
    state: np.ndarray,
    convention: Convention | str,
    num_arms: int | None = None,
) -> np.ndarray:
    """Relative chunk (H, 32) -> absolute poses, the inverse of :func:`to_relative`.

    The relative rot6d (e.g. model output) is decoded by Gram–Schmidt before composing, so the
    result always holds proper rotations.
    """
    check_convention(convention)
    x, s, num_arms = _prepare(chunk_rel, state, "chunk_rel", num_arms)
    out = x.copy()
    for slot in range(num_arms):
        dims = slot_slice(slot)
        ref, rel = s[dims], x[:, dims]
        R_ref = _slot_rotations(ref, slot, "state")
        R_rel = _slot_rotations(rel, slot, "chunk_rel")
        if convention == "world_delta":
            p = rel[:, POSITION] + ref[POSITION]
            R = R_rel @ R_ref
        else:
            p = rel[:, POSITION] @ R_ref.T + ref[POSITION]  # p_ref + R_ref · p_rel
            R = R_ref @ R_rel
        out[:, dims.start + POSITION.start : dims.start + POSITION.stop] = p
        out[:, dims.start + ROT6D.start : dims.start + ROT6D.stop] = rot6d_from_matrix(R)
    return out
