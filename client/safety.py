"""Safety checks run on a whole chunk before any of its commands reaches the robot.

Every check raises `SafetyViolation`, whose message names the step, the joint (by name) or the
quantity, the value and the limit. Checks are pure functions of numbers: the platform client
runs all of them on the full chunk and only then hands steps to the executor, so a violating
chunk sends nothing at all.

Classes of violation (`SafetyViolation.kind`):
  non_finite        NaN or inf in the actions, joint targets or poses
  joint_limit       a joint target outside [q_min, q_max]
  joint_velocity    a per-tick joint step above v_max x control period (step 0 against the
                    current joint position)
  workspace         an end-effector position outside the platform's workspace box (world frame)
  gripper           a gripper command outside the device range
  ik                inverse kinematics did not reach a target pose within tolerance
  stale_observation the observation a chunk was computed from is older than allowed
  invalid_action    a chunk that has no pose to execute (e.g. a degenerate rot6d)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# Tolerance on limit comparisons: a target exactly on a limit is legal.
_EPS = 1e-9
_FIELD_NAMES = ("x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "gripper")


class SafetyViolation(RuntimeError):
    """A chunk (or observation) failed a safety check; nothing of it was sent to the robot."""

    def __init__(self, kind: str, message: str, *, step: int | None = None, joint: str | None = None,
                 limit: float | None = None, value: float | None = None, arm: str | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.step = step
        self.joint = joint
        self.limit = limit
        self.value = value
        self.arm = arm


def _vector(name: str, value: object, size: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        want = f"({size},)" if size is not None else "a 1-d vector"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


@dataclass(frozen=True)
class ArmLimits:
    """Limits of one arm. Joint arrays follow `joint_names`; workspace box is in the world frame."""

    arm: str
    joint_names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray  # rad/s
    workspace_min: np.ndarray  # (3,) metres, world frame
    workspace_max: np.ndarray
    gripper_min: float  # device units
    gripper_max: float
    gripper_unit: str = ""

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        if n == 0:
            raise ValueError(f"arm {self.arm!r}: joint_names must not be empty")
        for field_name in ("q_min", "q_max", "v_max"):
            object.__setattr__(self, field_name, _vector(f"arm {self.arm!r} {field_name}",
                                                         getattr(self, field_name), n))
        for field_name in ("workspace_min", "workspace_max"):
            object.__setattr__(self, field_name, _vector(f"arm {self.arm!r} {field_name}",
                                                         getattr(self, field_name), 3))
        if np.any(self.q_min > self.q_max):
            raise ValueError(f"arm {self.arm!r}: q_min must not exceed q_max")
        if np.any(self.v_max <= 0) or not np.all(np.isfinite(self.v_max)):
            raise ValueError(f"arm {self.arm!r}: v_max must be positive and finite, got {self.v_max}")
        if np.any(self.workspace_min >= self.workspace_max):
            raise ValueError(f"arm {self.arm!r}: workspace_min must be below workspace_max on every axis")
        if not self.gripper_min < self.gripper_max:
            raise ValueError(f"arm {self.arm!r}: gripper_min must be below gripper_max")


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of a platform: one `ArmLimits` per arm, in platform arm order."""

    arms: tuple[ArmLimits, ...]
    control_period_s: float
    max_observation_age_s: float = 0.5
    velocity_fraction: float = 1.0  # share of v_max a single tick may use
    ik_position_tolerance_m: float = 2e-3
    ik_rotation_tolerance_rad: float = 2e-2

    def __post_init__(self) -> None:
        if not self.arms:
            raise ValueError("arms: expected at least one ArmLimits")
        if not self.control_period_s > 0:
            raise ValueError(f"control_period_s: expected > 0, got {self.control_period_s}")
        if not self.max_observation_age_s > 0:
            raise ValueError(f"max_observation_age_s: expected > 0, got {self.max_observation_age_s}")
        if not 0 < self.velocity_fraction <= 1:
            raise ValueError(f"velocity_fraction: expected in (0, 1], got {self.velocity_fraction}")

    def max_step(self, arm_index: int) -> np.ndarray:
        """Largest joint change allowed in one control tick, per joint (rad)."""
        return self.arms[arm_index].v_max * self.control_period_s * self.velocity_fraction


def check_actions_finite(actions: np.ndarray) -> None:
    """Reject a chunk of raw container actions (H, D) holding NaN or inf."""
    bad = np.argwhere(~np.isfinite(actions))
    if bad.size:
        step, dim = (int(v) for v in bad[0])
        slot, field = divmod(dim, 10)
        what = f"slot {slot} {_FIELD_NAMES[field]}" if dim < 20 else "unused dimension"
        raise SafetyViolation(
            "non_finite",
            f"step {step}: action dim {dim} ({what}) is {actions[step, dim]}; expected a finite number",
            step=step, value=float(actions[step, dim]))


def check_observation_age(captured_at: float, now: float, max_age_s: float) -> None:
    """Reject an observation older than `max_age_s` (both times from the same monotonic clock)."""
    age = now - captured_at
    if not np.isfinite(age) or age > max_age_s:
        raise SafetyViolation(
            "stale_observation",
            f"observation age {age * 1e3:.1f} ms exceeds the limit {max_age_s * 1e3:.1f} ms; "
            "the chunk was computed from an outdated view of the robot",
            limit=max_age_s, value=float(age))


def check_ik(limits: SafetyLimits, arm_index: int, pos_err: np.ndarray, rot_err: np.ndarray,
             velocity_limited: np.ndarray | None = None, at_joint_limit: np.ndarray | None = None) -> None:
    """Reject a chunk whose IK solution misses a target pose by more than the tolerance.

    `velocity_limited` / `at_joint_limit` (per step, optional) explain a miss in the message.
    """
    arm = limits.arms[arm_index].arm
    for errors, tol, unit, label in ((pos_err, limits.ik_position_tolerance_m, "m", "position"),
                                     (rot_err, limits.ik_rotation_tolerance_rad, "rad", "rotation")):
        errors = np.asarray(errors, dtype=np.float64)
        over = np.flatnonzero(~(errors <= tol))
        if over.size:
            k = int(over[0])
            if velocity_limited is not None and bool(np.asarray(velocity_limited)[k]):
                why = "reaching it needs a joint faster than its velocity limit"
            elif at_joint_limit is not None and bool(np.asarray(at_joint_limit)[k]):
                why = "a joint is held at its position limit"
            else:
                why = "the target pose is unreachable from the current configuration"
            raise SafetyViolation(
                "ik",
                f"step {k}: arm {arm!r} IK {label} error {errors[k]:.4g} {unit} exceeds the tolerance "
                f"{tol:.4g} {unit}; {why}",
                step=k, limit=tol, value=float(errors[k]), arm=arm)


def check_arm_targets(limits: SafetyLimits, arm_index: int, ee_positions_world: np.ndarray,
                      gripper: np.ndarray) -> None:
    """Check one arm's targets before IK: EE positions (H, 3) in the world frame, gripper (H,)."""
    arm = limits.arms[arm_index]
    ee = np.asarray(ee_positions_world, dtype=np.float64)
    gripper = np.asarray(gripper, dtype=np.float64)
    if ee.ndim != 2 or ee.shape[1] != 3:
        raise ValueError(f"ee_positions_world: expected (H, 3) for arm {arm.arm!r}, got {ee.shape}")
    if gripper.shape != (ee.shape[0],):
        raise ValueError(f"gripper: expected ({ee.shape[0]},) for arm {arm.arm!r}, got {gripper.shape}")
    for name, values in (("end-effector position", ee), ("gripper command", gripper)):
        bad = np.argwhere(~np.isfinite(values))
        if bad.size:
            k = int(bad[0][0])
            raise SafetyViolation("non_finite", f"step {k}: arm {arm.arm!r} {name} is not finite "
                                  f"({values[tuple(bad[0])]}); expected a finite number", step=k, arm=arm.arm)

    below = ee < arm.workspace_min - _EPS
    above = ee > arm.workspace_max + _EPS
    if below.any() or above.any():
        k, axis = (int(v) for v in np.argwhere(below | above)[0])
        bound = arm.workspace_min[axis] if below[k, axis] else arm.workspace_max[axis]
        side = "below the minimum" if below[k, axis] else "above the maximum"
        raise SafetyViolation(
            "workspace",
            f"step {k}: arm {arm.arm!r} end-effector {'xyz'[axis]} = {ee[k, axis]:.4f} m is {side} "
            f"{bound:.4f} m of the workspace box",
            step=k, limit=float(bound), value=float(ee[k, axis]), arm=arm.arm)

    bad_grip = np.flatnonzero((gripper < arm.gripper_min - _EPS) | (gripper > arm.gripper_max + _EPS))
    if bad_grip.size:
        k = int(bad_grip[0])
        raise SafetyViolation(
            "gripper",
            f"step {k}: arm {arm.arm!r} gripper command {gripper[k]:.4g} {arm.gripper_unit} is outside "
            f"the range [{arm.gripper_min:.4g}, {arm.gripper_max:.4g}] {arm.gripper_unit}",
            step=k, limit=float(arm.gripper_max if gripper[k] > arm.gripper_max else arm.gripper_min),
            value=float(gripper[k]), arm=arm.arm)


def check_arm_joints(limits: SafetyLimits, arm_index: int, q: np.ndarray, q_start: np.ndarray) -> None:
    """Check one arm's joint targets q (H, n) against limits and per-tick steps from q_start (n,)."""
    arm = limits.arms[arm_index]
    q = np.asarray(q, dtype=np.float64)
    q_start = np.asarray(q_start, dtype=np.float64)
    n = len(arm.joint_names)
    if q.ndim != 2 or q.shape[1] != n:
        raise ValueError(f"q: expected (H, {n}) for arm {arm.arm!r}, got {q.shape}")
    if q_start.shape != (n,):
        raise ValueError(f"q_start: expected ({n},) for arm {arm.arm!r}, got {q_start.shape}")
    bad = np.argwhere(~np.isfinite(q))
    if bad.size:
        k, j = (int(v) for v in bad[0])
        joint = arm.joint_names[j]
        raise SafetyViolation("non_finite", f"step {k}: arm {arm.arm!r} joint {joint!r} is not finite "
                              f"({q[k, j]}); expected a finite number", step=k, joint=joint, arm=arm.arm)
    if not np.all(np.isfinite(q_start)):
        raise SafetyViolation("non_finite", f"arm {arm.arm!r}: current joint position is not finite "
                              f"({q_start})", arm=arm.arm)

    low = q < arm.q_min - _EPS
    high = q > arm.q_max + _EPS
    if low.any() or high.any():
        k, j = (int(v) for v in np.argwhere(low | high)[0])
        bound = arm.q_min[j] if low[k, j] else arm.q_max[j]
        side = "below its lower limit" if low[k, j] else "above its upper limit"
        raise SafetyViolation(
            "joint_limit",
            f"step {k}: arm {arm.arm!r} joint {arm.joint_names[j]!r} target {q[k, j]:.4f} rad is {side} "
            f"{bound:.4f} rad",
            step=k, joint=arm.joint_names[j], limit=float(bound), value=float(q[k, j]), arm=arm.arm)

    max_step = limits.max_step(arm_index)
    deltas = np.abs(np.diff(np.vstack([q_start[None], q]), axis=0))
    fast = deltas > max_step + _EPS
    if fast.any():
        k, j = (int(v) for v in np.argwhere(fast)[0])
        frm = "the current position" if k == 0 else f"step {k - 1}"
        raise SafetyViolation(
            "joint_velocity",
            f"step {k}: arm {arm.arm!r} joint {arm.joint_names[j]!r} moves {deltas[k, j]:.4f} rad from "
            f"{frm} in one tick, above its limit {max_step[j]:.4f} rad "
            f"({arm.v_max[j]:.3f} rad/s x {limits.control_period_s:.4f} s x {limits.velocity_fraction:g})",
            step=k, joint=arm.joint_names[j], limit=float(max_step[j]), value=float(deltas[k, j]),
            arm=arm.arm)


def check_arm_chunk(limits: SafetyLimits, arm_index: int, q: np.ndarray, q_start: np.ndarray,
                    ee_positions_world: np.ndarray, gripper: np.ndarray) -> None:
    """Check one arm's chunk: joint targets q (H, n), start q (n,), EE positions (H, 3), gripper (H,).

    Runs every check class (targets first, then joints) and raises on the first violation.
    """
    q = np.asarray(q, dtype=np.float64)
    ee = np.asarray(ee_positions_world, dtype=np.float64)
    if ee.shape[:1] != q.shape[:1]:
        raise ValueError(f"ee_positions_world: expected {q.shape[0]} steps like q, got {ee.shape}")
    check_arm_targets(limits, arm_index, ee, gripper)
    check_arm_joints(limits, arm_index, q, q_start)


def check_chunk(limits: SafetyLimits, q: Sequence[np.ndarray], q_start: Sequence[np.ndarray],
                ee_positions_world: Sequence[np.ndarray], gripper: Sequence[np.ndarray]) -> None:
    """Check every arm of a platform chunk (one array per arm, in platform arm order)."""
    if not len(q) == len(q_start) == len(ee_positions_world) == len(gripper) == len(limits.arms):
        raise ValueError(f"check_chunk: expected one array per arm ({len(limits.arms)} arms), got "
                         f"{len(q)}, {len(q_start)}, {len(ee_positions_world)}, {len(gripper)}")
    for i in range(len(limits.arms)):
        check_arm_chunk(limits, i, q[i], q_start[i], ee_positions_world[i], gripper[i])
