"""Packaged URDFs (FK against published references and independent chains) and PlaCo IK."""

from __future__ import annotations

from math import pi

import numpy as np
import pytest

from kinematics import layout, relative, robots
from kinematics.ik import ArmIK, DualArmIK
from kinematics.se3 import exp_so3, pose_matrix, rotation_error

PERIOD = 1.0 / 30.0
MM = 1e-3
HALF_DEGREE = np.radians(0.5)


# -- independent forward kinematics, written from the published tables ---------------------------


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def standard_dh_fk(q, d, a, alpha) -> np.ndarray:
    """T = prod Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
    T = np.eye(4)
    for qi, di, ai, al in zip(q, d, a, alpha, strict=True):
        T = T @ rot_z(qi) @ trans(0, 0, di) @ trans(ai, 0, 0) @ rot_x(al)
    return T


def craig_dh_fk(q, a, d, alpha, offset, tool_d=0.0) -> np.ndarray:
    """T = prod Rx(alpha_i) Tx(a_i) Rz(theta_i + offset_i) Tz(d_i), then Tz(tool_d)."""
    T = np.eye(4)
    for qi, ai, di, al, off in zip(q, a, d, alpha, offset, strict=True):
        T = T @ rot_x(al) @ trans(ai, 0, 0) @ rot_z(qi + off) @ trans(0, 0, di)
    return T @ trans(0, 0, tool_d)


def rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = exp_so3([0, 0, y]) @ exp_so3([0, p, 0]) @ exp_so3([r, 0, 0])
    return T


def joint_origin_chain_fk(q, joints, flange) -> np.ndarray:
    """URDF semantics: each joint = Trans(xyz) RPY(rpy) then rotation q about its axis."""
    T = np.eye(4)
    for qi, (xyz, rpy, axis) in zip(q, joints, strict=True):
        R = np.eye(4)
        R[:3, :3] = exp_so3(np.asarray(axis, dtype=float) * qi)
        T = T @ trans(*xyz) @ rpy_matrix(*rpy) @ R
    return T @ trans(*flange[0]) @ rpy_matrix(*flange[1])


UR5E = dict(
    d=[0.1625, 0, 0, 0.1333, 0.0997, 0.0996],
    a=[0, -0.425, -0.3922, 0, 0, 0],
    alpha=[pi / 2, 0, 0, pi / 2, -pi / 2, 0],
)
# Craig DH rows (a, d, alpha), frankaemika/docs; flange d = 0.107.
FRANKA_ROWS = [
    (0, 0.333, 0),
    (0, 0, -pi / 2),
    (0, 0.316, pi / 2),
    (0.0825, 0, pi / 2),
    (-0.0825, 0.384, -pi / 2),
    (0, 0, pi / 2),
    (0.088, 0, pi / 2),
]
PIPER_MM = dict(
    a=[0, 0, 285.03, -21.98, 0, 0],
    d=[123, 0, 0, 250.75, 0, 91],
    alpha=[0, -pi / 2, 0, pi / 2, -pi / 2, pi / 2],
    offset=np.radians([0, -172.22, -102.78, 0, 0, 0]),
)
RIZON4_JOINTS = [
    ((0, 0, 0.155), (0, 0, -pi), (0, 0, 1)),
    ((0, 0.03, 0.21), (0, 0, 0), (0, 1, 0)),
    ((0, 0.035, 0.205), (0, 0, 0), (0, 0, 1)),
    ((-0.02, -0.03, 0.19), (0, 0, -pi), (0, 1, 0)),
    ((-0.02, 0.025, 0.195), (0, 0, -pi), (0, 0, 1)),
    ((0, 0.03, 0.19), (0, 0, 0), (0, 1, 0)),
    ((-0.015, 0.073, 0.11), (0, -pi / 2, 0), (0, 0, 1)),
]
RIZON4_FLANGE = ((0, 0, 0.081), (0, 0, -pi))
X5_JOINTS = [
    ((0, 0, 0.0603), (0, 0, 0), (0, 0, 1)),
    ((0.02, 0, 0.0402), (0, 0, 0), (0, 1, 0)),
    ((-0.264, 0, 0), (-pi, 0, 0), (0, 1, 0)),
    ((0.245, 0, -0.056), (0, 0, 0), (0, 1, 0)),
    ((0.06575, -0.001, -0.0825), (0, 0, 0), (0, 0, 1)),
    ((0.02845, 0, 0.0825), (-pi, 0, 0), (1, 0, 0)),
]
X5_FLANGE = ((0, 0, 0), (0, 0, 0))


def reference_fk(arm: str, q: np.ndarray) -> np.ndarray:
    if arm == "ur5e":
        return standard_dh_fk(q, **UR5E)
    if arm in ("fr3", "panda"):
        a, d, alpha = zip(*FRANKA_ROWS, strict=True)
        return craig_dh_fk(q, a, d, alpha, np.zeros(7), tool_d=0.107)
    if arm == "piper":
        T = craig_dh_fk(q, **PIPER_MM)
        T[:3, 3] *= 1e-3  # table in mm
        return T
    if arm == "rizon4":
        return joint_origin_chain_fk(q, RIZON4_JOINTS, RIZON4_FLANGE)
    if arm == "x5":
        return joint_origin_chain_fk(q, X5_JOINTS, X5_FLANGE)
    raise AssertionError(arm)


@pytest.fixture(scope="module")
def solvers() -> dict[str, ArmIK]:
    return {name: ArmIK(name) for name in robots.arm_names()}


def random_q(ik: ArmIK, rng: np.random.Generator, margin: float = 0.2, size=None) -> np.ndarray:
    lo, hi = ik.lower_limits + margin, ik.upper_limits - margin
    return rng.uniform(lo, hi, size=(size, ik.dof) if size else ik.dof)


def smooth_joint_path(ik: ArmIK, rng: np.random.Generator, horizon: int = 50) -> np.ndarray:
    """Sinusoidal joint path inside the limits, at most ~1.1 rad/s per joint."""
    amplitude = 0.3
    q_center = random_q(ik, rng, margin=amplitude + 0.1)
    freq = rng.uniform(0.2, 0.6, ik.dof)
    phase = rng.uniform(0, 2 * pi, ik.dof)
    t = np.arange(horizon)[:, None] * PERIOD
    return q_center + amplitude * np.sin(2 * pi * freq * t + phase)


# -- FK -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("arm", "flange_xyz"),
    [
        ("ur5e", (-0.8172, -0.2329, 0.0628)),  # standard-DH base frame (the controller's base)
        ("fr3", (0.088, 0.0, 0.926)),
        ("panda", (0.088, 0.0, 0.926)),
        ("piper", (0.056128, 0.0, 0.213266)),  # SDK init pose 56.128, 0, 213.266 mm
    ],
)
def test_fk_at_zero_matches_published_reference(solvers, arm, flange_xyz):
    T = solvers[arm].forward_kinematics(np.zeros(solvers[arm].dof))
    np.testing.assert_allclose(T[:3, 3], flange_xyz, atol=5e-7)


@pytest.mark.parametrize("arm", ["ur5e", "fr3", "panda", "piper", "rizon4", "x5"])
def test_fk_matches_independent_chain(solvers, arm):
    ik = solvers[arm]
    rng = np.random.default_rng(11)
    qs = random_q(ik, rng, margin=0.0, size=25)
    T = ik.forward_kinematics(qs)
    for qi, Ti in zip(qs, T, strict=True):
        np.testing.assert_allclose(Ti, reference_fk(arm, qi), atol=1e-9)


def test_solver_limits_match_registry(solvers):
    for name, ik in solvers.items():
        spec = robots.arm_spec(name)
        np.testing.assert_array_equal(ik.lower_limits, spec.lower_limits)
        np.testing.assert_array_equal(ik.upper_limits, spec.upper_limits)
        np.testing.assert_array_equal(ik.velocity_limits, spec.velocity_limits)
        assert ik.joint_names == spec.joint_names
    np.testing.assert_allclose(solvers["ur5e"].upper_limits, [2 * pi, 2 * pi, pi, 2 * pi, 2 * pi, 2 * pi])
    np.testing.assert_allclose(solvers["ur5e"].velocity_limits, np.full(6, pi))


# -- IK -------------------------------------------------------------------------------------------


def assert_reaches(ik: ArmIK, q: np.ndarray, targets: np.ndarray) -> None:
    """Independent check of an IK answer: FK of the joints lands on the targets."""
    T = ik.forward_kinematics(q)
    assert np.linalg.norm(T[..., :3, 3] - targets[..., :3, 3], axis=-1).max() < MM
    assert rotation_error(T[..., :3, :3], targets[..., :3, :3]).max() < HALF_DEGREE
    assert np.all(q >= ik.lower_limits) and np.all(q <= ik.upper_limits)


@pytest.mark.parametrize("arm", ["ur5e", "fr3", "panda", "piper", "rizon4", "x5"])
def test_ik_recovers_random_reachable_targets(solvers, arm):
    ik = solvers[arm]
    rng = np.random.default_rng(3)
    for _ in range(8):
        q_true = random_q(ik, rng)
        target = ik.forward_kinematics(q_true)
        seed = np.clip(q_true + rng.uniform(-0.25, 0.25, ik.dof), ik.lower_limits, ik.upper_limits)
        result = ik.solve_pose(target, seed)
        assert result.ok, result.summary()
        assert result.pos_err[0] < MM and result.rot_err[0] < HALF_DEGREE
        assert_reaches(ik, result.q[0], target)


@pytest.mark.parametrize("arm", ["ur5e", "fr3", "piper", "rizon4", "x5"])
def test_smooth_chunk_solved_within_velocity_limits(solvers, arm):
    ik = solvers[arm]
    rng = np.random.default_rng(5)
    q_path = smooth_joint_path(ik, rng)
    targets = ik.forward_kinematics(q_path)
    result = ik.solve_chunk(targets, q_path[0])
    assert result.ok, result.summary()
    assert result.q.shape == (50, ik.dof) and result.iterations.max() <= ik.max_iterations
    assert_reaches(ik, result.q, targets)
    steps = np.abs(np.diff(np.vstack([q_path[0], result.q]), axis=0))
    assert np.all(steps <= ik.velocity_limits * PERIOD + 1e-9)


def test_velocity_limit_respected_per_step_and_flagged(solvers):
    ik = solvers["ur5e"]
    rng = np.random.default_rng(8)
    q_path = smooth_joint_path(ik, rng)
    jumped = q_path.copy()
    jumped[10:, 0] += 0.6  # base joint asked to move 0.6 rad in one 33 ms step (max pi/30 = 0.105)
    result = ik.solve_chunk(ik.forward_kinematics(jumped), q_path[0])
    steps = np.abs(np.diff(np.vstack([q_path[0], result.q]), axis=0))
    assert np.all(steps <= ik.velocity_limits * PERIOD + 1e-9)
    assert not result.converged[10] and result.velocity_limited[10]
    assert result.converged[:10].all()
    assert result.converged[-10:].all(), result.summary()  # caught up afterwards
    assert "velocity limit" in result.summary() and "step 10:" in result.summary()


def test_joint_limits_respected_and_flagged(solvers):
    ik = solvers["piper"]
    q_path = np.tile([0.2, 1.2, -1.0, 0.1, 0.3, 0.0], (50, 1))
    q_path[:, 2] = np.linspace(-0.6, 0.4, 50)  # joint3 upper limit is 0
    result = ik.solve_chunk(ik.forward_kinematics(q_path), q_path[0])
    assert np.all(result.q >= ik.lower_limits) and np.all(result.q <= ik.upper_limits)
    beyond = q_path[:, 2] > 0.1
    assert np.all(~result.converged[beyond]) and np.all(result.at_joint_limit[beyond])
    assert result.converged[q_path[:, 2] < -0.05].all()
    assert "joint limit" in result.summary()


def test_unreachable_target_flagged(solvers):
    ik = solvers["ur5e"]
    target = pose_matrix([3.0, 0.0, 0.5], np.eye(3))
    result = ik.solve_pose(target, np.array([0.0, -1.5, 1.5, -1.5, -1.5, 0.0]))
    assert not result.ok and result.pos_err[0] > 1.5
    assert "0/1 steps converged" in result.summary()
    assert np.all(result.q >= ik.lower_limits) and np.all(result.q <= ik.upper_limits)


def test_dual_arm_chunk_through_the_container():
    """Absolute chunk -> relative (training) -> absolute (deployment) -> IK for two different arms."""
    dual = DualArmIK(("piper", "ur5e"))
    rng = np.random.default_rng(9)
    paths = [smooth_joint_path(ik, rng) for ik in dual.solvers]
    poses = dual.forward_kinematics(paths)
    grippers = [np.linspace(0, 1, 50), np.linspace(1, 0, 50)]
    chunk_abs = layout.pack(list(poses), grippers)
    state = chunk_abs[0]
    for convention in ("world_delta", "body", "elementwise:9,-1,9,-1", "absolute"):
        chunk_rel = relative.to_relative(chunk_abs, state, convention)
        recovered = relative.to_absolute(chunk_rel, state, convention)
        result = dual.solve_container_chunk(recovered, (paths[0][0], paths[1][0]))
        assert result.ok, result.summary()
        assert result.converged.shape == (50,)
        for ik, arm_result, targets in zip(dual.solvers, result.arms, poses, strict=True):
            assert_reaches(ik, arm_result.q, targets)


def test_dual_arm_same_arm_twice():
    dual = DualArmIK(("piper", "piper"))
    rng = np.random.default_rng(10)
    paths = [smooth_joint_path(ik, rng) for ik in dual.solvers]
    result = dual.solve_chunk(dual.forward_kinematics(paths), (paths[0][0], paths[1][0]))
    assert result.ok, result.summary()
    assert "slot 0 piper: 50/50" in result.summary() and "slot 1 piper: 50/50" in result.summary()


def test_ik_input_errors(solvers):
    ik = solvers["fr3"]
    q_ok = np.array([0, 0, 0, -1.5, 0, 1.5, 0])
    good = ik.forward_kinematics(q_ok)[None]
    with pytest.raises(ValueError, match=r"q_start: expected shape \(7,\) for fr3, got \(6,\)"):
        ik.solve_chunk(good, np.zeros(6))
    outside = r"q_start: joint fr3_joint4 = 0 rad is outside its limits \[-3.0421, -0.1518\]"
    with pytest.raises(ValueError, match=outside):
        ik.solve_chunk(good, np.zeros(7))
    bad = good.copy()
    bad[0, :3, :3] *= 1.1
    with pytest.raises(ValueError, match=r"poses\[0\]: rotation block is not a proper rotation"):
        ik.solve_chunk(bad, q_ok)
    with pytest.raises(ValueError, match=r"poses: expected shape \(H, 4, 4\)"):
        ik.solve_chunk(good[0], q_ok)
    with pytest.raises(ValueError, match="arm: expected one of"):
        ArmIK("kuka")
    with pytest.raises(ValueError, match="arms: expected two arm names"):
        DualArmIK(("ur5e",))
    with pytest.raises(ValueError, match="control_period: expected a positive number"):
        ArmIK("ur5e", control_period=0.0)
