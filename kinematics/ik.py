"""Inverse kinematics for action chunks with PlaCo.

One :class:`ArmIK` per arm wraps a PlaCo ``RobotWrapper`` built from the packaged mesh-free URDF
and a ``KinematicsSolver`` with the floating base masked, one frame task on the end-effector
frame, a small regularisation task, hard joint limits, and (with a control period) joint
velocity limits.

``solve_chunk`` solves the H poses of a chunk in order, each warm-started from the previous
step's solution, iterating PlaCo's QP step until the residual is below the stop tolerance or
the per-step iteration cap is reached; a step whose final residual exceeds the acceptance
tolerance (default 1 mm / 0.5 degree) is flagged as not converged.

Velocity limits: PlaCo bounds each ``solve()`` call's joint step by ``dt * v_max``
(``solver.dt`` = control period). Several calls per control step could add up to more than
that, so for the duration of each step the joint position bounds are also narrowed to
``[q_prev - v_max*dt, q_prev + v_max*dt]`` intersected with the hard limits. The motion between
two consecutive steps therefore never exceeds what the joints can do in one control period;
a target that needs more is flagged (not converged, ``velocity_limited``) and the following
steps continue from where the arm got to.

Poses are expressed in the arm's base frame (the URDF root link). Not thread-safe: use one
solver per thread.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kinematics.layout import slot_poses
from kinematics.robots import ArmSpec, arm_spec
from kinematics.se3 import is_rotation

DEFAULT_CONTROL_PERIOD = 1.0 / 30.0  # NeoData / deployment rate: 30 Hz
# Floating-base coordinates at the front of PlaCo's configuration vector (xyz + quaternion).
_FBASE_NQ = 7
# Slack for "on a limit" flags and for accepting a start configuration marginally outside.
_LIMIT_SLACK = 1e-6


class IKError(RuntimeError):
    """The QP solver failed (not a mere non-convergence, which is reported in IKResult)."""


@dataclass(frozen=True)
class IKResult:
    """Per-step IK outcome for one arm and one chunk of H target poses.

    ``pos_err`` (m) and ``rot_err`` (rad) are the final residuals of each step; a step is
    ``converged`` when both are within tolerance. ``velocity_limited`` marks steps where some
    joint ended on its per-step velocity bound, ``at_joint_limit`` steps where some joint ended
    on a position limit; these explain most non-converged steps.
    """

    arm: str
    joint_names: tuple[str, ...]
    q: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    velocity_limited: np.ndarray
    at_joint_limit: np.ndarray
    pos_tol: float
    rot_tol: float
    control_period: float | None = field(default=None)

    @property
    def ok(self) -> bool:
        """True when every step converged."""
        return bool(np.all(self.converged))

    @property
    def failed_steps(self) -> np.ndarray:
        """Indices of the steps that did not converge."""
        return np.flatnonzero(~self.converged)

    def summary(self) -> str:
        """One readable paragraph: counts, worst residuals, iterations, failing steps."""
        horizon = len(self.converged)
        lines = [
            f"{self.arm}: {int(self.converged.sum())}/{horizon} steps converged "
            f"(tol {self.pos_tol * 1e3:.3g} mm, {np.degrees(self.rot_tol):.3g} deg); "
            f"max error {self.pos_err.max() * 1e3:.3g} mm, {np.degrees(self.rot_err.max()):.3g} deg; "
            f"iterations/step mean {self.iterations.mean():.2f}, max {int(self.iterations.max())}"
        ]
        failed = self.failed_steps
        if failed.size:
            details = []
            for k in failed[:5]:
                reasons = []
                if self.velocity_limited[k]:
                    reasons.append("velocity limit")
                if self.at_joint_limit[k]:
                    reasons.append("joint limit")
                why = ", ".join(reasons) if reasons else "unreachable or iteration cap"
                details.append(
                    f"step {k}: {self.pos_err[k] * 1e3:.3g} mm, {np.degrees(self.rot_err[k]):.3g} deg ({why})"
                )
            more = f"; {failed.size - 5} more" if failed.size > 5 else ""
            lines.append("  not converged: " + "; ".join(details) + more)
        return "\n".join(lines)


@dataclass(frozen=True)
class DualIKResult:
    """IK outcome for a two-arm chunk: one :class:`IKResult` per slot, slot 0 first."""

    arms: tuple[IKResult, IKResult]

    @property
    def converged(self) -> np.ndarray:
        """(H,) True where both arms converged."""
        return self.arms[0].converged & self.arms[1].converged

    @property
    def ok(self) -> bool:
        return self.arms[0].ok and self.arms[1].ok

    @property
    def q(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arms[0].q, self.arms[1].q

    def summary(self) -> str:
        return "\n".join(f"slot {i} {r.summary()}" for i, r in enumerate(self.arms))


def _check_poses(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] == 0:
        raise ValueError(f"{name}: expected shape (H, 4, 4) with H >= 1, got {np.shape(poses)}")
    if not np.all(np.isfinite(T)):
        k = int(np.argwhere(~np.isfinite(T))[0, 0])
        raise ValueError(f"{name}[{k}]: contains non-finite values")
    bottom_ok = np.all(np.abs(T[:, 3, :] - [0.0, 0.0, 0.0, 1.0]) <= 1e-9, axis=1)
    if not np.all(bottom_ok):
        k = int(np.flatnonzero(~bottom_ok)[0])
        raise ValueError(f"{name}[{k}]: bottom row must be [0, 0, 0, 1], got {T[k, 3].tolist()}")
    rot_ok = is_rotation(T[:, :3, :3], tol=1e-6)
    if not np.all(rot_ok):
        k = int(np.flatnonzero(~rot_ok)[0])
        raise ValueError(f"{name}[{k}]: rotation block is not a proper rotation (orthonormal, det +1)")
    return T


class ArmIK:
    """PlaCo IK for one arm.

    Parameters:
        arm: registered arm name (see :func:`kinematics.robots.arm_names`) or an ArmSpec.
        control_period: seconds between chunk steps; sets ``solver.dt`` and enables velocity
            limits. ``None`` disables velocity limits (pure pose IK).
        pos_tol, rot_tol: a step counts as converged when its final residuals are within these
            (m, rad); defaults 1 mm and 0.5 degree.
        pos_stop, rot_stop: iteration stops once the residuals are within these (m, rad); at most
            ``pos_tol`` / ``rot_tol``. Defaults 0.1 mm and 1 mrad.
        max_iterations: cap on PlaCo solve steps per chunk step.
        orientation_weight: weight of the orientation part of the frame task (position is 1).
        regularization: magnitude of PlaCo's joint-velocity regularisation task (damping).
    """

    def __init__(
        self,
        arm: str | ArmSpec,
        control_period: float | None = DEFAULT_CONTROL_PERIOD,
        pos_tol: float = 1e-3,
        rot_tol: float = float(np.radians(0.5)),
        pos_stop: float = 1e-4,
        rot_stop: float = 1e-3,
        max_iterations: int = 10,
        orientation_weight: float = 1.0,
        regularization: float = 1e-6,
    ) -> None:
        import placo  # lazy: only IK needs the native library

        self.spec = arm if isinstance(arm, ArmSpec) else arm_spec(arm)
        if control_period is not None and not control_period > 0:
            raise ValueError(
                f"control_period: expected a positive number of seconds or None, got {control_period}"
            )
        if not (0 < pos_stop <= pos_tol and 0 < rot_stop <= rot_tol):
            raise ValueError(
                "pos_stop, rot_stop, pos_tol, rot_tol: expected 0 < pos_stop <= pos_tol and "
                f"0 < rot_stop <= rot_tol, got {pos_stop}, {rot_stop}, {pos_tol}, {rot_tol}"
            )
        if not (isinstance(max_iterations, int) and max_iterations >= 1):
            raise ValueError(f"max_iterations: expected an integer >= 1, got {max_iterations!r}")
        self.control_period = control_period
        self.pos_tol = float(pos_tol)
        self.rot_tol = float(rot_tol)
        self.pos_stop = float(pos_stop)
        self.rot_stop = float(rot_stop)
        self.max_iterations = max_iterations

        self.robot = placo.RobotWrapper(str(self.spec.urdf_path), int(placo.Flags.ignore_collisions))
        names = tuple(self.robot.joint_names())
        if set(names) != set(self.spec.joint_names):
            raise ValueError(
                f"{self.spec.urdf_file}: joints {names} differ from registry {self.spec.joint_names}"
            )
        offsets = [self.robot.get_joint_offset(n) for n in self.spec.joint_names]
        if offsets != list(range(_FBASE_NQ, _FBASE_NQ + self.spec.dof)):
            raise ValueError(f"{self.spec.urdf_file}: expected a serial chain in registry joint order")

        self.solver = placo.KinematicsSolver(self.robot)
        self.solver.mask_fbase(True)
        self.solver.enable_joint_limits(True)
        self._task = self.solver.add_frame_task(self.spec.ee_frame, np.eye(4))
        self._task.configure("end_effector", "soft", 1.0, float(orientation_weight))
        self._position_task = self._task.position()
        self._orientation_task = self._task.orientation()
        self.solver.add_regularization_task(float(regularization))
        if control_period is not None:
            self.solver.dt = float(control_period)
            self.solver.enable_velocity_limits(True)

        n = self.spec.dof
        model = self.robot.model
        self.lower_limits = np.array(model.lowerPositionLimit[_FBASE_NQ:], dtype=np.float64)
        self.upper_limits = np.array(model.upperPositionLimit[_FBASE_NQ:], dtype=np.float64)
        self.velocity_limits = np.array(model.velocityLimit[6:], dtype=np.float64)
        if self.lower_limits.shape != (n,) or not np.all(np.isfinite(self.velocity_limits)):
            raise ValueError(f"{self.spec.urdf_file}: every joint needs finite position and velocity limits")
        # Views into the model's limit vectors: writing them changes what the QP enforces.
        self._lower_view = model.lowerPositionLimit[_FBASE_NQ:]
        self._upper_view = model.upperPositionLimit[_FBASE_NQ:]
        self._reset_base()

    # -- properties -------------------------------------------------------------------------
    @property
    def arm(self) -> str:
        return self.spec.name

    @property
    def dof(self) -> int:
        return self.spec.dof

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.spec.joint_names

    # -- helpers ----------------------------------------------------------------------------
    def _reset_base(self) -> None:
        q = self.robot.state.q
        q[:_FBASE_NQ] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # identity base (quaternion xyzw)

    def _set_q(self, q: np.ndarray) -> None:
        self.robot.state.q[_FBASE_NQ:] = q
        self.robot.update_kinematics()

    def _check_q(self, q: np.ndarray, name: str) -> np.ndarray:
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (self.dof,):
            raise ValueError(f"{name}: expected shape ({self.dof},) for {self.arm}, got {np.shape(q)}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: contains non-finite values")
        outside = (arr < self.lower_limits - _LIMIT_SLACK) | (arr > self.upper_limits + _LIMIT_SLACK)
        if np.any(outside):
            i = int(np.flatnonzero(outside)[0])
            raise ValueError(
                f"{name}: joint {self.joint_names[i]} = {arr[i]:.6g} rad is outside its limits "
                f"[{self.lower_limits[i]:.6g}, {self.upper_limits[i]:.6g}]"
            )
        return np.clip(arr, self.lower_limits, self.upper_limits)

    # -- public API -------------------------------------------------------------------------
    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """End-effector pose(s) in the base frame: q (dof,) -> (4, 4), or (N, dof) -> (N, 4, 4)."""
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape[-1:] != (self.dof,) or arr.ndim not in (1, 2):
            raise ValueError(
                f"q: expected shape ({self.dof},) or (N, {self.dof}) for {self.arm}, got {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError("q: contains non-finite values")
        self._reset_base()
        out = np.empty((*arr.shape[:-1], 4, 4))
        for idx, qi in zip(np.ndindex(arr.shape[:-1]), arr.reshape(-1, self.dof), strict=True):
            self._set_q(qi)
            out[idx] = self.robot.get_T_world_frame(self.spec.ee_frame)
        return out

    def solve_chunk(self, poses: np.ndarray, q_start: np.ndarray) -> IKResult:
        """Solve (H, 4, 4) end-effector poses in order, starting from joint positions ``q_start``.

        Step k is warm-started from step k-1's solution (step 0 from ``q_start``); with a control
        period, step k moves each joint by at most ``v_max * control_period`` from step k-1
        (step 0 from ``q_start``).
        """
        targets = _check_poses(poses)
        q_prev = self._check_q(q_start, "q_start")
        windowed = self.control_period is not None
        step_limit = self.velocity_limits * self.control_period if windowed else None
        try:
            return self._solve(targets, q_prev, step_limit, self.max_iterations)
        finally:
            self._lower_view[:] = self.lower_limits
            self._upper_view[:] = self.upper_limits

    def solve_pose(self, pose: np.ndarray, q_seed: np.ndarray, max_iterations: int = 200) -> IKResult:
        """Solve one (4, 4) pose from ``q_seed`` without velocity limits (e.g. to plan a move to a start).

        Returns an IKResult with H = 1.
        """
        targets = _check_poses(np.asarray(pose, dtype=np.float64)[None], "pose")
        q_seed = self._check_q(q_seed, "q_seed")
        if self.control_period is not None:
            self.solver.enable_velocity_limits(False)
        try:
            return self._solve(targets, q_seed, None, max_iterations)
        finally:
            if self.control_period is not None:
                self.solver.enable_velocity_limits(True)

    def solve_container_chunk(self, chunk_abs: np.ndarray, q_start: np.ndarray, slot: int = 0) -> IKResult:
        """Solve the poses of one slot of an absolute (H, 32) container chunk."""
        return self.solve_chunk(slot_poses(chunk_abs, slot), q_start)

    # -- the loop ---------------------------------------------------------------------------
    def _solve(
        self, targets: np.ndarray, q_prev: np.ndarray, step_limit: np.ndarray | None, max_iterations: int
    ) -> IKResult:
        horizon, n = targets.shape[0], self.dof
        q_out = np.empty((horizon, n))
        pos_err = np.empty(horizon)
        rot_err = np.empty(horizon)
        iterations = np.zeros(horizon, dtype=np.int64)
        lower, upper = self.lower_limits, self.upper_limits
        lower_view, upper_view = self._lower_view, self._upper_view
        pos_task, ori_task = self._position_task, self._orientation_task
        solver, robot, task = self.solver, self.robot, self._task
        pos_tol, rot_tol = self.pos_tol, self.rot_tol
        pos_stop, rot_stop = self.pos_stop, self.rot_stop

        self._reset_base()
        self._set_q(q_prev)
        q_start = q_prev
        for k in range(horizon):
            task.T_world_frame = targets[k]
            if step_limit is not None:
                np.maximum(lower, q_prev - step_limit, out=lower_view)
                np.minimum(upper, q_prev + step_limit, out=upper_view)
            # A new target is (almost) never already met, so take one step before the first check.
            it = 0
            while True:
                try:
                    solver.solve(True)
                except RuntimeError as err:
                    raise IKError(f"{self.arm}: PlaCo QP failed at step {k}, iteration {it}: {err}") from err
                robot.update_kinematics()
                it += 1
                # Task residuals at the new configuration (PlaCo computes them in update()).
                pos_task.update()
                ori_task.update()
                pe = pos_task.error_norm()
                re = ori_task.error_norm()
                if (pe <= pos_stop and re <= rot_stop) or it >= max_iterations:
                    break
            q_prev = robot.state.q[_FBASE_NQ:].copy()
            q_out[k] = q_prev
            pos_err[k], rot_err[k], iterations[k] = pe, re, it
        # The QP may overshoot a bound by rounding error; report joints inside the hard limits.
        np.clip(q_out, lower, upper, out=q_out)
        if step_limit is not None:
            step = np.abs(np.diff(np.vstack([q_start, q_out]), axis=0))
            velocity_limited = np.any(step >= step_limit - 1e-9, axis=1)
        else:
            velocity_limited = np.zeros(horizon, dtype=bool)
        at_joint_limit = np.any((q_out <= lower + _LIMIT_SLACK) | (q_out >= upper - _LIMIT_SLACK), axis=1)
        return IKResult(
            arm=self.arm,
            joint_names=self.joint_names,
            q=q_out,
            pos_err=pos_err,
            rot_err=rot_err,
            converged=(pos_err <= pos_tol) & (rot_err <= rot_tol),
            iterations=iterations,
            velocity_limited=velocity_limited,
            at_joint_limit=at_joint_limit,
            pos_tol=pos_tol,
            rot_tol=rot_tol,
            control_period=self.control_period if step_limit is not None else None,
        )


class DualArmIK:
    """Two independent arm solvers (possibly different arms), each in its own base frame.

    Slot 0 is ``arms[0]``, slot 1 is ``arms[1]``; keyword arguments go to both :class:`ArmIK`.
    """

    def __init__(self, arms: Sequence[str | ArmSpec], **kwargs) -> None:
        if len(arms) != 2:
            raise ValueError(f"arms: expected two arm names (slot 0, slot 1), got {len(arms)}")
        self.solvers: tuple[ArmIK, ArmIK] = (ArmIK(arms[0], **kwargs), ArmIK(arms[1], **kwargs))

    def forward_kinematics(self, q: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Per-slot end-effector poses, each in its arm's base frame."""
        if len(q) != 2:
            raise ValueError(f"q: expected joint positions for two arms, got {len(q)}")
        return self.solvers[0].forward_kinematics(q[0]), self.solvers[1].forward_kinematics(q[1])

    def solve_chunk(self, poses: Sequence[np.ndarray], q_start: Sequence[np.ndarray]) -> DualIKResult:
        """``poses[i]`` (H, 4, 4) in arm i's base frame, ``q_start[i]`` its start joints."""
        if len(poses) != 2 or len(q_start) != 2:
            raise ValueError(
                f"poses, q_start: expected two of each (slot 0, slot 1), got {len(poses)} and {len(q_start)}"
            )
        if np.shape(poses[0])[:1] != np.shape(poses[1])[:1]:
            raise ValueError(
                f"poses: both arms need the same horizon, got {np.shape(poses[0])} and {np.shape(poses[1])}"
            )
        slot0 = self.solvers[0].solve_chunk(poses[0], q_start[0])
        slot1 = self.solvers[1].solve_chunk(poses[1], q_start[1])
        return DualIKResult((slot0, slot1))

    def solve_container_chunk(self, chunk_abs: np.ndarray, q_start: Sequence[np.ndarray]) -> DualIKResult:
        """Solve both slots of an absolute (H, 32) container chunk."""
        return self.solve_chunk((slot_poses(chunk_abs, 0), slot_poses(chunk_abs, 1)), q_start)
