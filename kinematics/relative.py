"""Chunk-relative action conventions on the 32-d container: the one definition, used everywhere a
chunk is transformed (statistics, training samples, dataset checks, replay, clients, the server's
reference adapter, Rerun paths).

Each chunk is expressed relative to the state at which it begins (the state sent with the
request) under a convention stored with the checkpoint, written as a spec string:

``elementwise:MASK`` (openpi's ``DeltaActions`` / ``AbsoluteActions``: most pi0.5 fine-tunes and
the reference N0-VTLA training configs)
    MASK is openpi's ``make_bool_mask`` notation: a positive n is n delta dims, a negative n is n
    absolute dims, from dim 0 on; e.g. ``9,-1`` (one arm: xyz and the six rot6d numbers as
    deltas, the gripper absolute), ``9,-1,9,-1`` (two arms), ``6,-1,6,-1`` (two 6-joint arms and
    their grippers, joint space). Dims after the mask are left as they are.
    training:   a_rel[d] = a[d] - s[d] on the delta dims
    inverse:    a[d] = a_rel[d] + s[d]
    The rot6d numbers are differenced element-wise (not composed as rotations); the inverse's
    rot6d is a proper rotation's only up to the model's error and is decoded by Gram–Schmidt
    wherever a pose is made from it.
``absolute``
    no transform (policies trained on absolute targets, e.g. LeRobot's pi05).
``world_delta`` (pose space)
    training:   p_rel = p - p_ref,      R_rel = R · R_refᵀ
    inverse:    p = p_rel + p_ref,      R = R_rel · R_ref
``body`` (pose space)
    training:   T_rel = T_ref⁻¹ · T
    inverse:    T = T_ref · T_rel

For the pose conventions the gripper channel stays absolute and the dims of inactive slots and
the padding dims 20–31 are passed through, so each function is the exact inverse of the other.
"""

from __future__ import annotations

from dataclasses import dataclass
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

Convention = Literal["world_delta", "body", "elementwise", "absolute"]
# The kinds of convention; "elementwise" takes a mask ("elementwise:9,-1").
CONVENTIONS: tuple[str, ...] = ("world_delta", "body", "elementwise", "absolute")
POSE_CONVENTIONS: tuple[str, ...] = ("world_delta", "body")  # compose SE(3) poses per arm slot
# What this project trains with when nothing else is said, and what a consumer assumes of a
# server or dataset that names no convention (model.config's default is the same string).
DEFAULT_CONVENTION = "world_delta"


def make_bool_mask(*dims: int) -> np.ndarray:
    """openpi's ``make_bool_mask``: (9, -1) -> nine True then one False."""
    out: list[bool] = []
    for n in dims:
        out.extend([n > 0] * abs(n))
    return np.array(out, dtype=bool)


@dataclass(frozen=True)
class ActionConvention:
    """A parsed convention: its kind and, for ``elementwise``, the mask in openpi's notation."""

    kind: str
    mask: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in CONVENTIONS:
            raise ValueError(f"convention: expected one of {list(CONVENTIONS)} (elementwise with a mask, "
                             f"e.g. 'elementwise:9,-1'), got {self.kind!r}")
        if self.kind == "elementwise":
            if not self.mask:
                raise ValueError("convention 'elementwise': needs a mask in openpi's make_bool_mask "
                                 "notation, e.g. 'elementwise:9,-1' (9 delta dims, then 1 absolute)")
            if any(not isinstance(n, int) or isinstance(n, bool) or n == 0 for n in self.mask):
                raise ValueError(f"convention mask: expected nonzero integers, got {list(self.mask)}")
            width = sum(abs(n) for n in self.mask)
            if width > CONTAINER_DIM:
                raise ValueError(f"convention mask {','.join(map(str, self.mask))}: covers {width} dims, "
                                 f"more than the container's {CONTAINER_DIM}")
        elif self.mask:
            raise ValueError(f"convention {self.kind!r}: takes no mask, got {list(self.mask)}")

    @property
    def delta_dims(self) -> np.ndarray:
        """(len(mask),) bool: which leading dims are deltas (elementwise only)."""
        return make_bool_mask(*self.mask)

    def __str__(self) -> str:
        return f"{self.kind}:{','.join(map(str, self.mask))}" if self.mask else self.kind


def parse_convention(spec: str | ActionConvention) -> ActionConvention:
    """'world_delta' | 'body' | 'absolute' | 'elementwise:9,-1' -> ActionConvention (ValueError
    saying what is expected otherwise)."""
    if isinstance(spec, ActionConvention):
        return spec
    if not isinstance(spec, str):
        raise ValueError(f"convention: expected a string such as 'elementwise:9,-1', got {spec!r}")
    kind, sep, mask_text = spec.strip().partition(":")
    mask: tuple[int, ...] = ()
    if sep:
        try:
            mask = tuple(int(part) for part in mask_text.split(","))
        except ValueError:
            raise ValueError(f"convention {spec!r}: the mask must be comma-separated integers, e.g. "
                             "'elementwise:9,-1'") from None
    return ActionConvention(kind, mask)


def check_convention(spec: str | ActionConvention) -> str:
    """The canonical spec string of ``spec``; ValueError listing the known conventions otherwise."""
    return str(parse_convention(spec))


def _elementwise(chunk: np.ndarray, state: np.ndarray, conv: ActionConvention, sign: float,
                 chunk_name: str) -> np.ndarray:
    x, s = _arrays(chunk, state, chunk_name)
    out = x.copy()
    mask = conv.delta_dims
    out[:, : mask.size] += sign * np.where(mask, s[: mask.size], 0.0)
    return out


def _arrays(chunk: np.ndarray, state: np.ndarray, chunk_name: str) -> tuple[np.ndarray, np.ndarray]:
    x = as_container(chunk, chunk_name)
    if x.ndim != 2:
        raise ValueError(f"{chunk_name}: expected shape (H, {CONTAINER_DIM}), got {x.shape}")
    s = as_container(state, "state")
    if s.ndim != 1:
        raise ValueError(f"state: expected shape ({CONTAINER_DIM},), got {s.shape}")
    return x, s


def _prepare(chunk: np.ndarray, state: np.ndarray, chunk_name: str, num_arms: int | None):
    x, s = _arrays(chunk, state, chunk_name)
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

    ``num_arms`` (pose conventions only) defaults to what the state holds (slot 1 active when it
    is not all zero); the element-wise mask says itself which dims it covers.
    """
    conv = parse_convention(convention)
    if conv.kind == "absolute":
        return _arrays(chunk_abs, state, "chunk_abs")[0].copy()
    if conv.kind == "elementwise":
        return _elementwise(chunk_abs, state, conv, -1.0, "chunk_abs")
    convention = conv.kind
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

    Pose conventions decode the relative rot6d (e.g. model output) by Gram–Schmidt before
    composing, so the result holds proper rotations; ``elementwise`` adds the state back number
    by number, exactly as openpi's ``AbsoluteActions`` does.
    """
    conv = parse_convention(convention)
    if conv.kind == "absolute":
        return _arrays(chunk_rel, state, "chunk_rel")[0].copy()
    if conv.kind == "elementwise":
        return _elementwise(chunk_rel, state, conv, 1.0, "chunk_rel")
    convention = conv.kind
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
