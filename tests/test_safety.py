"""Safety checks: each violation class raises with the step, joint and limit named."""

from __future__ import annotations

import numpy as np
import pytest

from client.safety import (
    ArmLimits,
    SafetyLimits,
    SafetyViolation,
    check_actions_finite,
    check_arm_chunk,
    check_chunk,
    check_ik,
    check_observation_age,
)

H = 50
JOINTS = ("base_yaw", "shoulder", "elbow")
PERIOD = 1 / 30


def _limits() -> SafetyLimits:
    arm = ArmLimits(arm="left", joint_names=JOINTS, q_min=np.array([-2.0, -1.0, -3.0]),
                    q_max=np.array([2.0, 1.5, 0.0]), v_max=np.array([3.0, 1.5, 3.0]),
                    workspace_min=np.array([-0.5, -0.5, 0.0]), workspace_max=np.array([0.5, 0.5, 0.8]),
                    gripper_min=0.0, gripper_max=0.08, gripper_unit="m")
    return SafetyLimits(arms=(arm,), control_period_s=PERIOD, max_observation_age_s=0.2)


def _good_chunk():
    """A slow, legal motion: joints ramp a little, EE inside the box, gripper closing."""
    q_start = np.array([0.1, 0.2, -1.0])
    ramp = np.linspace(0, 0.5, H)[:, None] * np.array([1.0, 0.5, -0.5])
    q = q_start + ramp
    ee = np.column_stack([np.linspace(0.2, 0.3, H), np.zeros(H), np.full(H, 0.4)])
    gripper = np.linspace(0.08, 0.0, H)
    return q, q_start, ee, gripper


def test_a_legal_chunk_passes():
    q, q_start, ee, gripper = _good_chunk()
    check_arm_chunk(_limits(), 0, q, q_start, ee, gripper)
    check_chunk(_limits(), [q], [q_start], [ee], [gripper])


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_action_names_step_and_dimension(value):
    actions = np.zeros((H, 32), np.float32)
    actions[17, 14] = value
    with pytest.raises(SafetyViolation, match=r"step 17: action dim 14 \(slot 1 r10\)") as info:
        check_actions_finite(actions)
    assert info.value.kind == "non_finite" and info.value.step == 17


def test_non_finite_joint_target_names_the_joint():
    q, q_start, ee, gripper = _good_chunk()
    q[9, 1] = np.nan
    with pytest.raises(SafetyViolation, match=r"step 9: arm 'left' joint 'shoulder' is not finite") as info:
        check_arm_chunk(_limits(), 0, q, q_start, ee, gripper)
    assert (info.value.kind, info.value.joint) == ("non_finite", "shoulder")


def test_joint_limit_violation_names_step_joint_and_limit():
    q, q_start, ee, gripper = _good_chunk()
    q[33, 2] = 0.05  # elbow upper limit is 0.0
    # Keep the per-tick step legal so the limit check is the one that fires.
    q[32, 2], q[34, 2] = 0.0, 0.0
    with pytest.raises(SafetyViolation) as info:
        check_arm_chunk(_limits(), 0, q, q_start, ee, gripper)
    msg = str(info.value)
    assert "step 33" in msg and "'elbow'" in msg and "above its upper limit 0.0000 rad" in msg
    assert (info.value.kind, info.value.step, info.value.joint, info.value.limit) == (
        "joint_limit", 33, "elbow", 0.0)


def test_velocity_violation_inside_the_chunk():
    q, q_start, ee, gripper = _good_chunk()
    q[20:, 0] += 0.2  # a 0.2 rad jump between steps 19 and 20; the limit is 1.5 * (1/30) = 0.05 rad
    q[20:, 0] = np.minimum(q[20:, 0], 2.0)
    with pytest.raises(SafetyViolation) as info:
        check_arm_chunk(_limits(), 0, q, q_start, ee, gripper)
    v = info.value
    assert v.kind == "joint_velocity" and v.step == 20 and v.joint == "base_yaw"
    assert v.limit == pytest.approx(3.0 * PERIOD)
    assert "from step 19 in one tick" in str(v) and "3.000 rad/s x 0.0333 s" in str(v)


def test_velocity_violation_at_step_zero_is_measured_from_the_current_position():
    q, q_start, ee, gripper = _good_chunk()
    far_start = q_start.copy()
    far_start[1] = q[0, 1] - 0.3  # the chunk starts 0.3 rad away from where the arm is
    with pytest.raises(SafetyViolation, match=r"step 0: .*'shoulder' moves 0\.3000 rad from the current "
                                              r"position in one tick, above its limit 0\.0500 rad"):
        check_arm_chunk(_limits(), 0, q, far_start, ee, gripper)


def test_velocity_fraction_tightens_the_per_tick_limit():
    q, q_start, ee, gripper = _good_chunk()  # base_yaw moves 0.0102 rad per tick
    limits = _limits()
    half = SafetyLimits(arms=limits.arms, control_period_s=PERIOD, velocity_fraction=0.1)
    check_arm_chunk(limits, 0, q, q_start, ee, gripper)
    with pytest.raises(SafetyViolation, match="joint 'base_yaw'") as info:
        check_arm_chunk(half, 0, q, q_start, ee, gripper)
    assert info.value.limit == pytest.approx(3.0 * PERIOD * 0.1)


@pytest.mark.parametrize(("axis", "value", "side", "bound"), [
    (0, 0.7, "above the maximum", 0.5),
    (1, -0.6, "below the minimum", -0.5),
    (2, -0.01, "below the minimum", 0.0),
])
def test_workspace_violation_names_step_axis_and_bound(axis, value, side, bound):
    q, q_start, ee, gripper = _good_chunk()
    ee[41, axis] = value
    with pytest.raises(SafetyViolation) as info:
        check_arm_chunk(_limits(), 0, q, q_start, ee, gripper)
    assert f"step 41: arm 'left' end-effector {'xyz'[axis]} = {value:.4f} m is {side} {bound:.4f} m" in str(
        info.value)
    assert (info.value.kind, info.value.limit) == ("workspace", bound)


def test_gripper_out_of_range_names_step_and_range():
    q, q_start, ee, gripper = _good_chunk()
    gripper[48] = 0.095
    with pytest.raises(SafetyViolation, match=r"step 48: arm 'left' gripper command 0\.095 m is outside the "
                                              r"range \[0, 0\.08\] m") as info:
        check_arm_chunk(_limits(), 0, q, q_start, ee, gripper)
    assert (info.value.kind, info.value.limit) == ("gripper", 0.08)


def test_stale_observation():
    check_observation_age(10.0, 10.15, 0.2)
    with pytest.raises(SafetyViolation, match=r"age 250\.0 ms exceeds the limit 200\.0 ms") as info:
        check_observation_age(10.0, 10.25, 0.2)
    assert info.value.kind == "stale_observation"


def test_ik_miss_names_step_and_tolerance():
    limits = _limits()
    pos = np.zeros(H)
    pos[7] = 0.01
    with pytest.raises(SafetyViolation, match=r"step 7: arm 'left' IK position error 0\.01 m exceeds the "
                                              r"tolerance 0\.002 m") as info:
        check_ik(limits, 0, pos, np.zeros(H))
    assert info.value.kind == "ik"
    rot = np.zeros(H)
    rot[3] = np.nan  # a NaN error is a miss, not a pass
    with pytest.raises(SafetyViolation, match="step 3: arm 'left' IK rotation error nan"):
        check_ik(limits, 0, np.zeros(H), rot)


def test_bad_limit_configurations_are_refused_with_the_field_named():
    base = dict(arm="a", joint_names=("j",), q_min=[0.0], q_max=[1.0], v_max=[1.0],
                workspace_min=[0, 0, 0], workspace_max=[1, 1, 1], gripper_min=0.0, gripper_max=1.0)
    ArmLimits(**base)
    with pytest.raises(ValueError, match=r"arm 'a' v_max: expected shape \(1,\)"):
        ArmLimits(**{**base, "v_max": [1.0, 2.0]})
    with pytest.raises(ValueError, match="v_max must be positive"):
        ArmLimits(**{**base, "v_max": [0.0]})
    with pytest.raises(ValueError, match="workspace_min must be below"):
        ArmLimits(**{**base, "workspace_max": [1, 0, 1]})
    with pytest.raises(ValueError, match="control_period_s"):
        SafetyLimits(arms=(ArmLimits(**base),), control_period_s=0)


# ---------------------------------------------------------------------------------------------
# Through the platform client: real UR5e kinematics (PlaCo), a simulated arm, and an N0Client
# pointed at a socket that records what it receives. A violating chunk loads nothing, so the
# arm receives nothing, and a stale observation sends nothing to the server either.

import zmq  # noqa: E402

from client.executor import ChunkExhaustedError  # noqa: E402
from client.n0_client import N0Client  # noqa: E402
from client.platforms import get_platform  # noqa: E402
from client.robot_client import Observation, PlatformClient  # noqa: E402
from client.sim import SimRobot  # noqa: E402
from kinematics import se3  # noqa: E402

# The parts of the tiny preset's `info` reply the platform client reads.
TINY_INFO = {"action_horizon": H, "action_dim": 32, "action_convention": "world_delta", "tactile": True,
             "cameras": ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"],
             "tactile_views": ["left_wrist_left", "left_wrist_right", "right_wrist_left",
                               "right_wrist_right"]}


def _identity_chunk() -> np.ndarray:
    """Chunk-relative "stay where you are" with the gripper half open (container 0.5)."""
    actions = np.zeros((H, 32))
    actions[:, 3], actions[:, 7], actions[:, 9] = 1.0, 1.0, 0.5
    return actions


def _setup(**changes):
    platform = get_platform("ur5e", **changes)
    sim = SimRobot(platform)
    pc = PlatformClient(platform, None, info=TINY_INFO)
    obs = sim.observe()
    return pc, sim, obs, pc.measured_state(obs)


def _expect_nothing_sent(pc, sim, violation, kind):
    assert violation.kind == kind
    assert pc.executor.remaining == 0 and pc.executor.chunks_loaded == 0
    with pytest.raises(ChunkExhaustedError):
        pc.executor.next_step()
    assert sim.applied == []


def test_platform_plan_accepts_a_still_chunk():
    pc, _, obs, state = _setup()
    planned = pc.plan(_identity_chunk(), obs, state)
    assert len(planned.commands) == H
    np.testing.assert_allclose(planned.commands[-1].joints[0], obs.joints[0], atol=1e-3)
    assert planned.commands[0].grippers[0] == pytest.approx(0.0425)  # half of the 2F-85 stroke


def test_platform_nan_action_sends_nothing():
    pc, sim, obs, state = _setup()
    actions = _identity_chunk()
    actions[5, 1] = np.nan
    with pytest.raises(SafetyViolation, match=r"step 5: action dim 1 \(slot 0 y\)") as info:
        pc.plan(actions, obs, state)
    _expect_nothing_sent(pc, sim, info.value, "non_finite")


def test_platform_workspace_violation_sends_nothing():
    pc, sim, obs, state = _setup()
    actions = _identity_chunk()
    actions[30:, 2] = -0.6  # drop 0.6 m from z = 0.488 m: below the table plane
    with pytest.raises(SafetyViolation) as info:
        pc.plan(actions, obs, state)
    z = state[2] - 0.6
    assert f"step 30: arm 'left' end-effector z = {z:.4f} m is below the minimum 0.0000 m" in str(info.value)
    _expect_nothing_sent(pc, sim, info.value, "workspace")


def test_platform_gripper_violation_sends_nothing():
    pc, sim, obs, state = _setup()
    actions = _identity_chunk()
    actions[40, 9] = 1.5
    with pytest.raises(SafetyViolation, match=r"step 40: arm 'left' gripper command 0\.1275 m is outside the "
                                              r"range \[0, 0\.085\] m") as info:
        pc.plan(actions, obs, state)
    _expect_nothing_sent(pc, sim, info.value, "gripper")


def test_platform_jump_is_an_ik_miss_naming_the_velocity_limit():
    pc, sim, obs, state = _setup()
    actions = _identity_chunk()
    actions[12:, 0] = 0.15  # 15 cm in one tick: no joint of a UR5e moves that fast
    with pytest.raises(SafetyViolation, match=r"step 12: arm 'left' IK position error .* m exceeds the "
                                              r"tolerance 0\.002 m; reaching it needs a joint") as info:
        pc.plan(actions, obs, state)
    _expect_nothing_sent(pc, sim, info.value, "ik")


def test_platform_velocity_fraction_violation_names_the_joint():
    # A turn about the base axis at 0.07 rad per tick: within the UR5e's 3.14 rad/s x 1/30 s
    # = 0.105 rad (IK follows it), but above half of it, the limit this platform sets.
    pc, sim, obs, state = _setup(velocity_fraction=0.5)
    p_ref = state[:3]
    actions = _identity_chunk()
    for k in range(H):
        rz = se3.exp_so3(np.array([0.0, 0.0, 0.07 * (k + 1)]))
        actions[k, :3] = rz @ p_ref - p_ref
        actions[k, 3:9] = se3.rot6d_from_matrix(rz)
    with pytest.raises(SafetyViolation) as info:
        pc.plan(actions, obs, state)
    v = info.value
    assert v.step == 0 and v.joint == "shoulder_pan_joint" and v.limit == pytest.approx(np.pi / 30 * 0.5)
    assert "step 0: arm 'left' joint 'shoulder_pan_joint' moves 0.0700 rad from the current" in str(v)
    _expect_nothing_sent(pc, sim, v, "joint_velocity")
    # The same chunk with the full velocity allowance is executable.
    full, _, _, _ = _setup()
    assert len(full.plan(actions, obs, state).commands) == H


def test_platform_measured_joint_outside_limits_is_refused():
    platform = get_platform("piper")
    sim = SimRobot(platform)
    pc = PlatformClient(platform, None, info=TINY_INFO)
    q = np.array(platform.arms[0].home)
    q[2] = 0.2  # Piper joint3 range is [-2.967, 0]
    obs = Observation(images=sim.observe().images, tactile={}, joints=[q], grippers=[70.0],
                      captured_at=pc.clock())
    with pytest.raises(SafetyViolation, match=r"measured joint 'joint3' = 0\.2000 rad is outside its limits "
                                              r"\[-2\.9670, 0\.0000\] rad") as info:
        pc.request_chunk(obs)
    assert info.value.kind == "joint_limit" and sim.applied == []


def test_stale_observation_sends_nothing_to_the_server_or_the_arm():
    context = zmq.Context()
    sink = context.socket(zmq.ROUTER)
    sink.setsockopt(zmq.LINGER, 0)
    port = sink.bind_to_random_port("tcp://127.0.0.1")
    try:
        with N0Client(f"tcp://127.0.0.1:{port}", timeout_s=0.5, retries=0) as client:
            platform = get_platform("ur5e", max_observation_age_s=0.1)
            sim = SimRobot(platform)
            pc = PlatformClient(platform, client, info=TINY_INFO)
            obs = sim.observe()
            old = Observation(images=obs.images, tactile=obs.tactile, joints=obs.joints,
                              grippers=obs.grippers, captured_at=obs.captured_at - 0.35)
            with pytest.raises(SafetyViolation, match=r"age 35\d\.\d ms exceeds the limit 100\.0 ms"):
                pc.step(old)
            assert not sink.poll(100), "a request reached the server"
            assert pc.executor.chunks_loaded == 0 and sim.applied == []
    finally:
        sink.close(linger=0)
        context.term()
