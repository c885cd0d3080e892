"""Full control loops against a real `n0-serve --preset tiny`, on simulated robots.

What is and is not checked: the tiny preset has random weights, so its chunks mean nothing and
their chunk-relative offsets are of order 1 (metres, and arbitrary rotations). The test platforms
therefore shrink the chunk-relative motion with `action_scale` (a knob a deployed platform
leaves at 1.0) and accept the random gripper channel's wider range in their gripper mapping.
With that, these tests check the pipeline, not the policy: requests built from simulated
sensors reach the server; chunks are mapped to absolute poses under the server's convention and
chained from the commanded (or measured) state; PlaCo IK follows them within tolerance and
within the joint velocity limits; every step of every chunk is executed before the next
request; and the unscaled random chunk is refused by the safety layer with nothing sent.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from client.executor import EarlyRequeryError
from client.inspection import Inspector
from client.n0_client import N0Client
from client.platforms import PlatformConfig, get_platform
from client.robot_client import PlatformClient
from client.runtime import ChunkLog, Runtime, Subscriber, Tick
from client.safety import SafetyViolation
from client.sim import SimRobot
from kinematics import layout, se3
from tests.conftest import REPO, start_server
from tests.rrd import read_rrd

H = 50
CHUNKS = 3
# Test knobs for the random-weight model (see the module docstring).
TEST_ACTION_SCALE = 0.002
RANDOM_GRIPPER_RANGE = (-6.0, 6.0)  # container values mapped onto the device's stroke
# CPU inference on a shared test machine can take longer than the 0.5 s default allows a GPU
# server; the age check itself is tested in test_safety.py.
OBSERVATION_AGE_S = 5.0


@pytest.fixture(scope="module")
def server():
    proc = start_server("--preset", "tiny")
    yield proc
    proc.stop()


def scaled_platform(name: str, **changes) -> PlatformConfig:
    base = get_platform(name)
    lo, hi = RANDOM_GRIPPER_RANGE
    arms = tuple(dataclasses.replace(arm, gripper=dataclasses.replace(arm.gripper, container_closed=lo,
                                                                      container_open=hi))
                 for arm in base.arms)
    return base.replace(arms=arms, action_scale=TEST_ACTION_SCALE, max_observation_age_s=OBSERVATION_AGE_S,
                        **changes)


class Collect(Subscriber):
    """Keeps what the runtime showed: every observation and the chunk of each first step."""

    def __init__(self) -> None:
        self.chunks, self.observations, self.ended = [], [], []

    def on_tick(self, tick: Tick) -> None:
        self.observations.append(tick.observation)
        if tick.new_chunk:
            self.chunks.append(tick.chunk)

    def on_episode_end(self, result) -> None:
        self.ended.append(result)


def run_loop(server_address: str, platform: PlatformConfig, prompt: str = "pick up the cube",
             subscribers=()):
    sim = SimRobot(platform)
    collect = Collect()
    with N0Client(server_address, timeout_s=30.0, retries=1) as client:
        pc = PlatformClient(platform, client, prompt=prompt)
        result = Runtime(sim, pc, [collect, *subscribers]).run_episode(max_ticks=CHUNKS * H)
    assert result.ticks == CHUNKS * H and result.chunks_completed == CHUNKS and result.dropped_steps == 0
    assert collect.ended == [result]
    return sim, pc, collect.chunks, collect.observations


def test_runtime_logs_each_chunk_to_rerun_one_recording_per_episode(server, tmp_path):
    platform = scaled_platform("ur5e")
    inspector = Inspector(f"save:{tmp_path}", app_id="robot")
    with N0Client(server.address, timeout_s=30.0, retries=1) as client:
        pc = PlatformClient(platform, client, prompt="wipe the table")
        runtime = Runtime(SimRobot(platform), pc, [ChunkLog(inspector, "ur5e-left", pc.spec, pc.prompt)])
        for _ in range(2):
            runtime.run_episode(max_ticks=2 * H - 10)  # the second chunk is cut short and dropped
    inspector.close()
    assert inspector.stats()["logged"] == 4 and inspector.stats()["failed"] == 0
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["ur5e-left.1.rrd", "ur5e-left.rrd"]
    for path in tmp_path.glob("*.rrd"):
        data = read_rrd(path)
        assert sorted(data["/world/arm0/chunk"]) == [0, 1]  # the server's steps, one per chunk
        assert sorted(data["/cameras/base_0_rgb"]) == [0, 1]
        assert set(data["/timing/roundtrip_ms"]) == {0, 1}
        assert "/world/arm1/chunk" not in data  # one arm: the state sent has nothing in slot 1
        assert not any(entity.startswith("/tactile/") for entity in data)  # the server's to log
    assert pc.executor.chunks_aborted == 2


@pytest.mark.parametrize(("name", "state_source"), [("ur5e", "commanded"), ("dual_piper", "commanded"),
                                                    ("ur5e", "measured")])
def test_three_full_chunks(server, name, state_source):
    platform = scaled_platform(name, state_source=state_source)
    sim, pc, chunks, observations = run_loop(server.address, platform)
    limits = pc.limits

    # Nothing outside the platform's slots is commanded (or sent back as the next state).
    used = np.zeros(32, dtype=bool)
    for arm in platform.arms:
        used[layout.slot_slice(arm.slot)] = True
    assert all(not np.any(c.absolute[:, ~used]) for c in chunks)
    # Three requests, each after the previous chunk's last step; every step went to the arm.
    assert [c.result.step for c in chunks] == [0, 1, 2]
    assert pc.executor.tick == CHUNKS * H and pc.executor.chunks_completed == CHUNKS
    assert pc.executor.needs_chunk and len(sim.applied) == CHUNKS * H
    assert [(c.chunk_index, c.step_index) for c in sim.applied] == [(i, k) for i in range(CHUNKS)
                                                                     for k in range(H)]
    # The first request captured every tactile view of the platform as its baseline, once.
    assert sorted(chunks[0].result.baseline_captured) == sorted(platform.tactile_views)
    assert all(c.result.baseline_captured == () for c in chunks[1:])

    for i, chunk in enumerate(chunks):
        # The state sent: the measured pose at the start, then the last commanded target
        # (commanded) or the FK of the joints reached (measured).
        obs = observations[i * H]
        if i == 0 or state_source == "measured":
            np.testing.assert_allclose(chunk.state, pc.measured_state(obs), atol=1e-9)
        else:
            np.testing.assert_array_equal(chunk.state, chunks[i - 1].commands[-1].container)
        # world_delta: absolute position = reference + scaled chunk-relative offset, per slot.
        raw = chunk.result.actions.astype(np.float64)
        for arm in platform.arms:
            dims = layout.slot_slice(arm.slot)
            offset = chunk.absolute[:, dims][:, :3] - chunk.state[dims][:3]
            np.testing.assert_allclose(offset, TEST_ACTION_SCALE * raw[:, dims][:, :3], atol=1e-9)

    # Independent checks on what the arm actually received (FK of the commanded joints).
    for a, arm in enumerate(platform.arms):
        q = np.array([c.joints[a] for c in sim.applied])
        q_prev = np.vstack([observations[0].joints[a][None], q[:-1]])
        assert np.all(np.abs(q - q_prev) <= limits.max_step(a) + 1e-9)
        assert np.all(q >= limits.arms[a].q_min - 1e-9) and np.all(q <= limits.arms[a].q_max + 1e-9)
        reached = sim.fk[a].forward_kinematics(q)
        targets = np.array([c.target_poses[a] for c in sim.applied])
        pos_err = np.linalg.norm(reached[:, :3, 3] - targets[:, :3, 3], axis=1)
        rot_err = se3.rotation_error(reached[:, :3, :3], targets[:, :3, :3])
        assert pos_err.max() <= platform.ik_position_tolerance_m and rot_err.max() <= 0.02
        world = (arm.base_pose @ reached)[:, :3, 3]
        assert np.all(world >= np.array(arm.workspace_min)) and np.all(world <= np.array(arm.workspace_max))
        grip = np.array([c.grippers[a] for c in sim.applied])
        assert np.all((grip >= arm.gripper.device_min) & (grip <= arm.gripper.device_max))
        assert sim.grippers[a] == sim.applied[-1].grippers[a]
    # The arms actually moved (the chunks were not empty motions).
    moved = [np.linalg.norm(sim.ee_poses()[a][:3, 3] - sim.fk[a].forward_kinematics(
        observations[0].joints[a])[:3, 3]) for a in range(platform.num_arms)]
    assert all(m > 1e-3 for m in moved), moved


def test_early_requery_is_refused_and_sends_nothing(server):
    platform = scaled_platform("ur5e")
    sim = SimRobot(platform)
    with N0Client(server.address, timeout_s=30.0, retries=0) as client:
        pc = PlatformClient(platform, client)
        pc.start_episode("stack the blocks")
        for _ in range(20):
            sim.apply(pc.step(sim.observe()))
        with pytest.raises(EarlyRequeryError, match=r"chunk 0 has 30 of 50 steps left"):
            pc.request_chunk(sim.observe())
        for _ in range(30):
            sim.apply(pc.step(sim.observe()))
        command = pc.step(sim.observe())
        # The refused request never reached the server: this is its second predict, step 1.
        assert command.new_chunk and pc.last_chunk.result.step == 1 and command.chunk_index == 1


def test_unscaled_random_chunk_is_refused_and_nothing_reaches_the_arm(server):
    # The raw random-weight output (offsets of order a metre, random rotations, grippers outside
    # [0, 1]) is what a broken checkpoint would send: the safety layer must stop it.
    for name in ("ur5e", "dual_piper"):
        platform = get_platform(name, max_observation_age_s=OBSERVATION_AGE_S)
        sim = SimRobot(platform)
        with N0Client(server.address, timeout_s=30.0, retries=0) as client:
            pc = PlatformClient(platform, client)
            pc.start_episode("pick up the cube")
            with pytest.raises(SafetyViolation) as info:
                pc.step(sim.observe())
            assert info.value.kind in ("workspace", "gripper", "ik") and info.value.step is not None
            assert f"step {info.value.step}" in str(info.value)
            assert sim.applied == [] and pc.executor.chunks_loaded == 0


def test_example_control_loop_runs(server):
    script = str(REPO / "examples" / "control_loop.py")
    out = subprocess.run([sys.executable, script, "--server", server.address, "--platform", "dual_piper",
                          "--chunks", "2", "--max-observation-age", str(OBSERVATION_AGE_S)],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "done: 100 ticks, 2 chunks, every step executed" in out.stdout
    assert "untrained preset" in out.stdout  # the test knobs it applied are announced


class NoIK:
    """Forward kinematics of a real solver; inverse kinematics must not be asked for."""

    def __init__(self, solver) -> None:
        self.solver = solver
        self.solves = 0

    def forward_kinematics(self, q):
        return self.solver.forward_kinematics(q)

    def solve_chunk(self, poses, q_start):
        self.solves += 1
        raise AssertionError("a joint-space chunk went through IK")


@pytest.fixture(scope="module")
def joint_server():
    # a ur5e policy in joint space: 6 joint deltas + an absolute gripper (openpi's convention)
    proc = start_server("--preset", "tiny", "--action-space", "joint",
                        "--action-convention", "elementwise:6,-1")
    yield proc
    proc.stop()


def test_joint_space_checkpoint_drives_the_arm_without_ik(joint_server):
    from kinematics.ik import ArmIK

    platform = scaled_platform("ur5e")
    sim = SimRobot(platform)
    ik = [NoIK(ArmIK(arm.ik_spec, control_period=platform.control_period_s)) for arm in platform.arms]
    with N0Client(joint_server.address, timeout_s=30.0, retries=1) as client:
        info = client.info()
        assert (info["action_space"], info["action_convention"]) == ("joint", "elementwise:6,-1")
        pc = PlatformClient(platform, client, ik=ik)
        pc.start_episode("pick up the cube")
        start = sim.observe()
        np.testing.assert_allclose(pc.measured_state(start)[:6], start.joints[0])  # the state is the joints
        chunks = []
        for _ in range(2 * H):
            command = pc.step(sim.observe())
            if command.new_chunk:
                chunks.append(pc.last_chunk)
            sim.apply(command)
    assert ik[0].solves == 0 and pc.executor.chunks_completed == 2 and len(sim.applied) == 2 * H
    for chunk in chunks:
        raw = chunk.result.actions.astype(np.float64)
        q = np.array([c.joints[0] for c in chunk.commands])
        # joints = the chunk's start state + the (scaled) element-wise deltas; no IK in between
        np.testing.assert_allclose(q, chunk.state[:6] + TEST_ACTION_SCALE * raw[:, :6], atol=1e-9)
        grippers = [c.grippers[0] for c in chunk.commands]
        np.testing.assert_allclose(grippers, platform.arms[0].gripper.to_device(raw[:, 6]), atol=1e-9)
    np.testing.assert_allclose(sim.joints[0], sim.applied[-1].joints[0])


def test_a_client_refuses_a_checkpoint_whose_action_space_is_unknown():
    info = {"action_dim": 32, "action_horizon": 50, "cameras": ["base_0_rgb", "left_wrist_0_rgb"],
            "tactile": False, "action_convention": "absolute", "action_space": "unspecified"}
    with pytest.raises(ValueError, match="does not say: restart n0-serve with --action-space"):
        PlatformClient("ur5e", None, info=info)
    with pytest.raises(ValueError, match="pose convention 'world_delta' cannot be executed"):
        PlatformClient("ur5e", None,
                       info={**info, "action_space": "joint", "action_convention": "world_delta"})


def test_deployment_episodes_are_recorded_as_a_lerobot_dataset(server, tmp_path):
    from episodes.check import check_dataset
    from episodes.dataset import open_dataset
    from episodes.deployment import DeploymentRecording
    from episodes.layout import CHUNK_KEY, CHUNK_VALID_KEY

    platform = scaled_platform("ur5e")
    sim = SimRobot(platform)
    with N0Client(server.address, timeout_s=30.0, retries=1) as client:
        pc = PlatformClient(platform, client, prompt="stack the cups")
        recording = DeploymentRecording(tmp_path / "corpus", pc)
        collect = Collect()
        runtime = Runtime(sim, pc, [recording, collect])
        runtime.run_episode(max_ticks=H + 5)  # the second chunk cut short: its 5 steps are recorded
        sim.set_contact("left_wrist_left", 0.8)  # touching from the first frame: still recorded
        runtime.run_episode(max_ticks=H)
        recording.close()
    assert recording.episodes == [0, 1]
    ds = open_dataset(tmp_path / "corpus")
    assert ds.episodes == [0, 1] and ds.fps == 30
    assert ds.info["n0"]["chunk_convention"] == pc.action_convention
    first = ds.episode(0)
    assert first.length == H + 5 and first.task == "stack the cups"
    columns = {key: first.column(key) for key in (CHUNK_KEY, CHUNK_VALID_KEY, "action", "observation.state")}
    valid = columns[CHUNK_VALID_KEY].reshape(-1)
    assert np.flatnonzero(valid).tolist() == [0, H]  # the frames where a chunk arrived
    np.testing.assert_allclose(columns[CHUNK_KEY][H], collect.chunks[1].result.actions, atol=1e-6)
    # The action is what was commanded; the state is what was measured at that tick.
    np.testing.assert_allclose(columns["action"][:H + 5], [c.container for c in sim.applied[:H + 5]],
                               atol=1e-6)
    np.testing.assert_allclose(columns["observation.state"][3], pc.measured_state(collect.observations[3]),
                               atol=1e-6)
    frame = first.frame(7)
    np.testing.assert_array_equal(frame["tactile"]["left_wrist_left"],
                                  collect.observations[7].tactile["left_wrist_left"])  # lossless
    violations = [v.code for v in check_dataset(tmp_path / "corpus")]
    assert "corrupt_video" not in violations and "invalid_metadata" not in violations, violations


def test_an_episode_stopped_by_a_safety_violation_is_kept_as_aborted(server, tmp_path):
    from episodes.dataset import open_dataset
    from episodes.deployment import DeploymentRecording

    platform = scaled_platform("ur5e")

    class Unscale(Subscriber):  # from the second chunk on, the raw random chunk: refused by the checks
        def on_tick(self, tick: Tick) -> None:
            if tick.index == H - 1:
                pc.platform = platform.replace(action_scale=1.0)

    with N0Client(server.address, timeout_s=30.0, retries=1) as client:
        pc = PlatformClient(platform, client, prompt="stack the cups")
        recording = DeploymentRecording(tmp_path / "corpus", pc)
        runtime = Runtime(SimRobot(platform), pc, [recording, Unscale()])
        with pytest.raises(SafetyViolation):
            runtime.run_episode(max_ticks=3 * H)
        with pytest.raises(SafetyViolation):  # refused before its first frame: nothing to keep
            Runtime(SimRobot(platform), pc, [recording]).run_episode(max_ticks=H)
        recording.close()
    assert recording.episodes == [0]
    ds = open_dataset(tmp_path / "corpus")
    assert ds.episodes == [0] and ds.episode(0).length == H
    assert ds.episode_meta(0)["outcome"] == "aborted" and "SafetyViolation" in ds.episode_meta(0)["notes"]
