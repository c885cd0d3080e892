"""SE(3)/rot6d, the 32-d container and the chunk-relative conventions (numpy only)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from kinematics import layout, relative, robots, se3

FAST = settings(max_examples=60, deadline=None)

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quaternions = arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 0.1)
positions = arrays(np.float64, 3, elements=st.floats(-2.0, 2.0, allow_nan=False))
grippers = st.floats(0.0, 1.0, allow_nan=False)


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Independent construction of a rotation from an (unnormalised) quaternion (w, x, y, z)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@st.composite
def poses(draw) -> np.ndarray:
    return se3.pose_matrix(draw(positions), rotation_from_quaternion(draw(quaternions)))


@st.composite
def chunks(draw, horizon: int = 5) -> tuple[np.ndarray, np.ndarray, int]:
    """(absolute chunk (H, 32), state (32,), num_arms) with proper rotations in active slots."""
    num_arms = draw(st.sampled_from([1, 2]))
    state_arms = [draw(poses()) for _ in range(num_arms)]
    state = layout.pack(state_arms, [draw(grippers) for _ in range(num_arms)])
    steps = []
    for _ in range(horizon):
        arm_poses = [draw(poses()) for _ in range(num_arms)]
        steps.append(layout.pack(arm_poses, [draw(grippers) for _ in range(num_arms)]))
    return np.stack(steps), state, num_arms


# -- rot6d ----------------------------------------------------------------------------------------


@FAST
@given(quaternions)
def test_rot6d_round_trip(q):
    R = rotation_from_quaternion(q)
    r6 = se3.rot6d_from_matrix(R)
    np.testing.assert_array_equal(r6, [R[0, 0], R[1, 0], R[2, 0], R[0, 1], R[1, 1], R[2, 1]])
    np.testing.assert_allclose(se3.matrix_from_rot6d(r6), R, atol=1e-12)


@FAST
@given(quaternions, arrays(np.float64, 6, elements=st.floats(-0.3, 0.3, allow_nan=False)),
       st.floats(0.2, 5.0))
def test_gram_schmidt_of_perturbed_input_is_proper_rotation(q, noise, scale):
    r6 = se3.rot6d_from_matrix(rotation_from_quaternion(q)) * scale + noise
    R = se3.matrix_from_rot6d(r6)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    # Gram–Schmidt keeps the first column's direction and the plane of the two columns.
    np.testing.assert_allclose(R[:, 0], r6[:3] / np.linalg.norm(r6[:3]), atol=1e-12)
    assert abs(np.dot(R[:, 2], r6[3:])) < 1e-9 * np.linalg.norm(r6[3:])


def test_gram_schmidt_batched_and_degenerate_inputs():
    batch = se3.rot6d_from_matrix(se3.exp_so3(np.random.default_rng(0).normal(size=(4, 7, 3))))
    assert se3.matrix_from_rot6d(batch).shape == (4, 7, 3, 3)
    with pytest.raises(ValueError, match=r"first column \[R00, R10, R20\] is zero"):
        se3.matrix_from_rot6d([0, 0, 0, 0, 1, 0])
    with pytest.raises(ValueError, match="parallel to the first"):
        se3.matrix_from_rot6d([1, 0, 0, 2, 0, 0])
    with pytest.raises(ValueError, match=r"rot6d: expected shape \(\.\.\., 6\)"):
        se3.matrix_from_rot6d(np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        se3.matrix_from_rot6d([np.nan, 0, 0, 0, 1, 0])


# -- SE(3) ----------------------------------------------------------------------------------------


@FAST
@given(poses(), poses())
def test_compose_invert(a, b):
    np.testing.assert_allclose(se3.compose(a, se3.invert(a)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(se3.invert(se3.compose(a, b)), se3.invert(b) @ se3.invert(a), atol=1e-12)
    p, r6 = se3.pose_to_pos_rot6d(a)
    np.testing.assert_allclose(se3.pose_from_pos_rot6d(p, r6), a, atol=1e-12)


@FAST
@given(arrays(np.float64, 3, elements=st.floats(-1.0, 1.0, allow_nan=False)))
def test_exp_so3_and_rotation_angle(w):
    R = se3.exp_so3(w)
    assert se3.is_rotation(R)
    theta = np.linalg.norm(w)
    assert se3.rotation_angle(R) == pytest.approx(theta, abs=1e-12)
    np.testing.assert_allclose(R @ w, w, atol=1e-12)  # the axis is fixed
    assert se3.rotation_error(R, R) == pytest.approx(0.0, abs=1e-15)


def test_rotation_angle_is_accurate_for_tiny_angles():
    assert se3.rotation_angle(se3.exp_so3([1e-9, 0, 0])) == pytest.approx(1e-9, rel=1e-6)


# -- container layout -----------------------------------------------------------------------------


@FAST
@given(poses(), poses(), grippers, grippers)
def test_pack_unpack_dual(p0, p1, g0, g1):
    x = layout.pack([p0, p1], [g0, g1])
    assert x.shape == (32,)
    np.testing.assert_array_equal(x[0:3], p0[:3, 3])
    np.testing.assert_array_equal(x[3:9], se3.rot6d_from_matrix(p0[:3, :3]))
    np.testing.assert_array_equal(x[10:13], p1[:3, 3])
    assert x[9] == g0 and x[19] == g1
    np.testing.assert_array_equal(x[20:], 0.0)
    (q0, h0), (q1, h1) = layout.unpack(x, num_arms=2)
    np.testing.assert_allclose(q0, p0, atol=1e-12)
    np.testing.assert_allclose(q1, p1, atol=1e-12)
    assert h0 == g0 and h1 == g1
    layout.validate_container(x, num_arms=2)
    assert layout.infer_num_arms(x) == 2


@FAST
@given(poses(), grippers)
def test_pack_unpack_single(p0, g0):
    x = layout.pack([p0], [g0])
    np.testing.assert_array_equal(x[10:], 0.0)
    [(q0, h0)] = layout.unpack(x, num_arms=1)
    np.testing.assert_allclose(q0, p0, atol=1e-12)
    assert h0 == g0
    assert layout.infer_num_arms(x) == 1
    layout.validate_container(x, num_arms=1)


def test_pack_batched_chunk():
    rng = np.random.default_rng(1)
    T = se3.pose_matrix(rng.normal(size=(50, 3)), se3.exp_so3(rng.normal(size=(50, 3))))
    g = rng.uniform(size=50)
    x = layout.pack([T], [g])
    assert x.shape == (50, 32)
    np.testing.assert_allclose(layout.slot_poses(x, 0), T, atol=1e-12)
    np.testing.assert_array_equal(layout.slot_gripper(x, 0), g)


def test_container_errors_name_the_dims():
    good = layout.pack([np.eye(4), np.eye(4)], [0.0, 1.0])
    with pytest.raises(ValueError, match=r"state: expected shape \(\.\.\., 32\), got \(31,\)"):
        layout.validate_container(np.zeros(31), num_arms=1)
    bad = good.copy()
    bad[25] = 0.5
    with pytest.raises(ValueError, match=r"dims 20–31 must be zero.*dims \[25\]"):
        layout.validate_container(bad, num_arms=2)
    with pytest.raises(ValueError, match=r"single-arm container must have dims 10–19 zero"):
        layout.validate_container(good, num_arms=1)
    bad = good.copy()
    bad[13:16] *= 2.0
    unit_norm = r"slot 1 rot6d first column \(dims 13–15\) must have unit norm, got norm 2"
    with pytest.raises(ValueError, match=unit_norm):
        layout.validate_container(bad, num_arms=2)
    bad = good.copy()
    bad[6:9] = [0.6, 0.8, 0.0]
    with pytest.raises(ValueError, match=r"slot 0 rot6d columns \(dims 3–5 and 6–8\) must be orthogonal"):
        layout.validate_container(bad, num_arms=2)
    bad = good.copy()
    bad[4] = np.inf
    with pytest.raises(ValueError, match=r"actions: non-finite values in dims \[4\]"):
        layout.validate_container(bad, num_arms=2, name="actions")
    with pytest.raises(ValueError, match=r"slot 1 rot6d \(dims 13–18\).*zero"):
        layout.unpack(layout.pack([np.eye(4)], [0.0]), num_arms=2)
    with pytest.raises(ValueError, match="num_arms: expected 1 or 2, got 3"):
        layout.unpack(good, num_arms=3)
    with pytest.raises(ValueError, match="slot: expected 0 or 1, got 2"):
        layout.slot_poses(good, 2)
    with pytest.raises(ValueError, match="expected 1 or 2 poses with as many grippers"):
        layout.pack([np.eye(4)] * 3, [0.0] * 3)


# -- chunk-relative conventions -------------------------------------------------------------------


# One spec per kind of convention (elementwise over both arms' pose and gripper dims).
SPECS = ("world_delta", "body", "elementwise:9,-1,9,-1", "absolute")


@FAST
@given(chunks(), st.sampled_from(SPECS))
def test_conventions_round_trip(data, convention):
    chunk, state, num_arms = data
    rel = relative.to_relative(chunk, state, convention)
    back = relative.to_absolute(rel, state, convention)
    assert np.abs(back - chunk).max() < 1e-9
    # The other direction, starting from a relative chunk with proper rotations.
    again = relative.to_relative(back, state, convention, num_arms=num_arms)
    assert np.abs(again - rel).max() < 1e-9


@FAST
@given(chunks(), st.sampled_from(SPECS))
def test_gripper_padding_and_inactive_slot_pass_through(data, convention):
    chunk, state, num_arms = data
    chunk = chunk.copy()
    chunk[:, 20:] = 0.25  # padding is carried, whatever it holds
    rel = relative.to_relative(chunk, state, convention)
    np.testing.assert_array_equal(rel[:, 9], chunk[:, 9])
    np.testing.assert_array_equal(rel[:, 19], chunk[:, 19])
    np.testing.assert_array_equal(rel[:, 20:], chunk[:, 20:])
    if num_arms == 1:
        np.testing.assert_array_equal(rel[:, 10:20], chunk[:, 10:20])


@FAST
@given(poses(), poses(), st.sampled_from(relative.POSE_CONVENTIONS))
def test_chunk_at_state_is_identity(ref, other, convention):
    state = layout.pack([ref, other], [0.3, 0.7])
    rel = relative.to_relative(state[None], state, convention)[0]
    for base in (0, 10):
        np.testing.assert_allclose(rel[base : base + 3], 0.0, atol=1e-12)
        np.testing.assert_allclose(rel[base + 3 : base + 9], [1, 0, 0, 0, 1, 0], atol=1e-12)


@FAST
@given(poses(), poses())
def test_world_delta_and_body_formulas(ref, target):
    state = layout.pack([ref], [0.0])
    chunk = layout.pack([target], [1.0])[None]
    p, R = target[:3, 3], target[:3, :3]
    p_ref, R_ref = ref[:3, 3], ref[:3, :3]
    wd = relative.to_relative(chunk, state, "world_delta")[0]
    np.testing.assert_allclose(wd[0:3], p - p_ref, atol=1e-12)
    np.testing.assert_allclose(se3.matrix_from_rot6d(wd[3:9]), R @ R_ref.T, atol=1e-12)
    body = relative.to_relative(chunk, state, "body")[0]
    T_rel = np.linalg.inv(ref) @ target
    np.testing.assert_allclose(body[0:3], T_rel[:3, 3], atol=1e-9)
    np.testing.assert_allclose(se3.matrix_from_rot6d(body[3:9]), T_rel[:3, :3], atol=1e-9)


def test_world_delta_matches_reference_inverse():
    """Reference N0-VTLA deployment: xyz_abs = d + s, R_abs = R_rel · R_s (rot6d column-major)."""
    rng = np.random.default_rng(7)
    R_s = se3.exp_so3(rng.normal(size=3))
    s = rng.normal(size=3)
    d = rng.normal(size=(10, 3)) * 0.05
    R_rel = se3.exp_so3(rng.normal(size=(10, 3)) * 0.2)
    state = layout.pack([se3.pose_matrix(s, R_s)], [0.0])
    rel = np.zeros((10, 32))
    rel[:, 0:3] = d
    rel[:, 3:9] = np.concatenate([R_rel[:, :, 0], R_rel[:, :, 1]], axis=1)
    rel[:, 9] = np.linspace(0, 1, 10)
    out = relative.to_absolute(rel, state, "world_delta")
    np.testing.assert_allclose(out[:, 0:3], d + s, atol=1e-12)
    np.testing.assert_allclose(layout.slot_poses(out, 0)[:, :3, :3], R_rel @ R_s, atol=1e-12)
    np.testing.assert_array_equal(out[:, 9], rel[:, 9])


def test_to_absolute_orthonormalises_model_output():
    state = layout.pack([np.eye(4)], [0.0])
    rel = np.zeros((1, 32))
    rel[0, 3:9] = [1.1, 0.05, 0.0, 0.1, 0.9, 0.02]  # slightly off, as a model predicts
    out = relative.to_absolute(rel, state, "body")
    assert se3.is_rotation(layout.slot_poses(out, 0)[0, :3, :3], tol=1e-12)
    layout.validate_container(out, num_arms=1, rot6d_tol=1e-12)


def test_relative_errors():
    state = layout.pack([np.eye(4)], [0.0])
    chunk = np.repeat(state[None], 3, axis=0)
    known = r"convention: expected one of \['world_delta', 'body', 'elementwise', 'absolute'\].*got 'delta'"
    with pytest.raises(ValueError, match=known):
        relative.to_relative(chunk, state, "delta")
    with pytest.raises(ValueError, match=r"chunk_abs: expected shape \(H, 32\), got \(32,\)"):
        relative.to_relative(state, state, "body")
    with pytest.raises(ValueError, match=r"state: expected shape \(32,\), got \(3, 32\)"):
        relative.to_absolute(chunk, chunk, "body")
    with pytest.raises(ValueError, match=r"state slot 1 rot6d \(dims 13–18\)"):
        relative.to_absolute(chunk, state, "world_delta", num_arms=2)
    broken = chunk.copy()
    broken[1, 3:9] = 0.0
    with pytest.raises(ValueError, match=r"chunk_rel slot 0 rot6d \(dims 3–8\).*index \(1,\)"):
        relative.to_absolute(broken, state, "world_delta")


def test_elementwise_matches_openpi_delta_actions_by_hand():
    """openpi: DeltaActions(make_bool_mask(2, -1)) subtracts the state on dims 0-1 and keeps dim 2;
    AbsoluteActions adds it back; dims past the mask are untouched."""
    np.testing.assert_array_equal(relative.make_bool_mask(2, -1), [True, True, False])
    np.testing.assert_array_equal(relative.make_bool_mask(3, -2, 1), [True] * 3 + [False] * 2 + [True])
    state = np.zeros(32)
    state[:4] = [1.0, 2.0, 3.0, 4.0]
    actions = np.zeros((2, 32))
    actions[:, :4] = [[3.0, 5.0, 7.0, 9.0], [4.0, 6.0, 8.0, 10.0]]
    rel = relative.to_relative(actions, state, "elementwise:2,-1")
    np.testing.assert_array_equal(rel[:, :4], [[2.0, 3.0, 7.0, 9.0], [3.0, 4.0, 8.0, 10.0]])
    np.testing.assert_array_equal(relative.to_absolute(rel, state, "elementwise:2,-1"), actions)
    # two 6-joint arms with grippers: joints are deltas, grippers absolute
    joints = relative.to_relative(np.ones((1, 32)), np.full(32, 0.25), "elementwise:6,-1,6,-1")[0]
    np.testing.assert_array_equal(joints[:14], [0.75] * 6 + [1.0] + [0.75] * 6 + [1.0])
    np.testing.assert_array_equal(joints[14:], 1.0)
    np.testing.assert_array_equal(relative.to_relative(actions, state, "absolute"), actions)


def test_elementwise_rot6d_is_not_a_world_delta():
    """A 40° yaw from a tilted state, encoded element-wise as openpi does: decoding it element-wise
    gives the yaw back exactly; decoding the same numbers as world_delta is far off."""
    R_s = se3.exp_so3(np.array([0.0, 0.0, np.deg2rad(-120.0)])) @ se3.exp_so3(np.array([0.6, 0.0, 0.0]))
    yaw = se3.exp_so3(np.array([0.0, 0.0, np.deg2rad(40.0)]))
    state = layout.pack([se3.pose_matrix(np.array([0.4, 0.0, 0.3]), R_s)], [0.0])
    target = layout.pack([se3.pose_matrix(np.array([0.45, 0.02, 0.3]), yaw @ R_s)], [1.0])[None]
    rel = relative.to_relative(target, state, "elementwise:9,-1")
    np.testing.assert_allclose(rel[0, :9], target[0, :9] - state[:9], atol=1e-12)
    back = relative.to_absolute(rel, state, "elementwise:9,-1")
    np.testing.assert_allclose(back, target, atol=1e-12)
    wrong = relative.to_absolute(rel, state, "world_delta")
    err = se3.rotation_angle(layout.slot_poses(wrong, 0)[0, :3, :3].T @ (yaw @ R_s))
    assert np.rad2deg(err) > 20.0  # 50° here


def test_convention_specs_parse_and_refuse_with_the_expected_form():
    assert relative.check_convention(" elementwise:9,-1,9,-1 ") == "elementwise:9,-1,9,-1"
    assert relative.parse_convention("elementwise:6,-1").mask == (6, -1)
    assert relative.check_convention("absolute") == "absolute"
    for bad, message in (("elementwise", "needs a mask"), ("elementwise:0", "nonzero"),
                         ("elementwise:x", "comma-separated integers"), ("absolute:3", "takes no mask"),
                         ("elementwise:33", "more than the container's 32"), ("delta", "expected one of")):
        with pytest.raises(ValueError, match=message):
            relative.check_convention(bad)


# -- registry and import hygiene ------------------------------------------------------------------


def test_registry():
    assert set(robots.arm_names()) == {"ur5e", "fr3", "panda", "rizon4", "piper", "x5"}
    for name in robots.arm_names():
        spec = robots.arm_spec(name)
        assert robots.urdf_path(name).is_file()
        assert spec.lower_limits.shape == spec.upper_limits.shape == spec.velocity_limits.shape == (spec.dof,)
        assert np.all(spec.lower_limits < spec.upper_limits) and np.all(spec.velocity_limits > 0)
    fr3_velocity = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]
    np.testing.assert_array_equal(robots.arm_spec("fr3").velocity_limits, fr3_velocity)
    np.testing.assert_array_equal(robots.arm_spec("panda").upper_limits[3], -0.0698)
    with pytest.raises(ValueError, match=r"arm: expected one of \['ur5e'.*got 'ur10'"):
        robots.arm_spec("ur10")


def test_import_is_light():
    code = (
        "import sys, kinematics, kinematics.ik\n"
        "heavy = [m for m in ('torch', 'placo', 'pinocchio') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
