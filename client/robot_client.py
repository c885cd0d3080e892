"""`PlatformClient`: from camera, tactile and joint readings to safe joint commands, one tick at a time.

Per chunk:
  1. state = the 32-d container of the current end-effector poses (each arm in its own base
     frame): FK of the measured joints, or the last commanded target (`state_source`);
  2. `N0Client.predict` returns the chunk-relative actions (H, 32);
  3. `kinematics.relative.to_absolute` maps them back to absolute poses with the checkpoint's
     action convention (from the server's `info`);
  4. PlaCo IK (`kinematics.ik.ArmIK`) solves the whole chunk per arm, warm-started step to step
     from the measured joints;
  5. the safety checks run on the whole chunk (non-finite values, workspace box, gripper range,
     IK residuals, joint limits, per-tick joint steps, observation age);
  6. only then are the H commands handed to a `ChunkExecutor`, which gives out one per tick and
     allows the next request only after the last one (the full-chunk contract).

A failing check raises `SafetyViolation` and loads nothing: no command of that chunk is ever
returned. What to do next (stop, re-home, restart the episode) is the control loop's decision.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from client.executor import ChunkExecutor
from client.n0_client import N0Client, PredictResult
from client.platforms import PlatformConfig, get_platform
from client.protocol import CAMERAS, ModelSpec
from client.safety import (
    SafetyViolation,
    check_actions_finite,
    check_arm_joints,
    check_arm_targets,
    check_ik,
    check_observation_age,
)
from kinematics import layout, relative
from kinematics.ik import IKError

ACTION_SPACES = ("ee_pose", "joint")  # what a chunk can hold that this client drives
SECOND_ARM_CAMERA = CAMERAS[2]  # the right wrist: a model without it serves one arm

logger = logging.getLogger(__name__)

_IDENTITY_ROT6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


@dataclass(frozen=True)
class Observation:
    """What the robot reports at one tick (per arm lists follow the platform's arm order)."""

    images: Mapping[str, np.ndarray]  # camera -> HxWx3 uint8 RGB
    tactile: Mapping[str, np.ndarray]  # tactile view -> HxWx3 uint8 RGB
    joints: Sequence[np.ndarray]  # measured joint positions per arm (rad)
    grippers: Sequence[float]  # measured gripper per arm (device units)
    captured_at: float  # monotonic time the readings were taken (same clock as the client's)


@dataclass(frozen=True)
class JointCommand:
    """One control tick's command for every arm of the platform."""

    joints: tuple[np.ndarray, ...]  # joint position targets per arm (rad)
    grippers: tuple[float, ...]  # gripper targets per arm (device units)
    target_poses: tuple[np.ndarray, ...]  # the EE target each joint target solves (4x4, arm base frame)
    container: np.ndarray  # (32,) the absolute target in the container (the "commanded" state)
    chunk_index: int
    step_index: int  # index of this step in its chunk
    tick: int  # control ticks executed before this one in the episode
    new_chunk: bool  # first step of a chunk
    baseline_recaptured: bool  # the chunk came from a request whose tactile baseline was re-captured


@dataclass(frozen=True)
class PlannedChunk:
    """A chunk turned into commands, with what it was computed from."""

    commands: tuple[JointCommand, ...]
    state: np.ndarray  # (32,) the reference state sent with the request
    absolute: np.ndarray  # (H, 32) absolute targets
    ik_pos_err: tuple[np.ndarray, ...]  # per arm (H,)
    ik_rot_err: tuple[np.ndarray, ...]
    plan_ms: float
    result: PredictResult | None = None


def scale_relative_chunk(actions: np.ndarray, scale: float, num_arms: int,
                         convention: str = relative.DEFAULT_CONVENTION,
                         state: np.ndarray | None = None) -> np.ndarray:
    """Shrink chunk-relative motion toward "no motion" by `scale` (1.0: unchanged).

    Pose conventions: positions are multiplied by `scale`; each relative rot6d is blended
    linearly with the identity's rot6d (Gram-Schmidt later makes it a rotation), which shrinks
    the rotation monotonically but is not an exact geodesic scaling. `elementwise`: the delta
    dims are multiplied by `scale`. `absolute`: each slot's pose numbers are blended toward the
    `state`'s. The gripper stays as it is. This is the `PlatformConfig.action_scale` knob for
    exercising the pipeline with untrained models.
    """
    out = np.array(actions, dtype=np.float64)
    if scale == 1.0:
        return out
    conv = relative.parse_convention(convention)
    if conv.kind == "elementwise":
        mask = conv.delta_dims
        out[:, : mask.size][:, mask] *= scale
        return out
    if conv.kind == "absolute":
        if state is None:
            raise ValueError("state: required to scale an absolute chunk")
        for slot in range(num_arms):
            dims = slice(slot * layout.SLOT_DIM, slot * layout.SLOT_DIM + layout.ROT6D.stop)
            out[:, dims] = state[dims] + scale * (out[:, dims] - state[dims])
        return out
    for slot in range(num_arms):
        base = slot * layout.SLOT_DIM
        out[:, base:base + 3] *= scale
        rot = slice(base + layout.ROT6D.start, base + layout.ROT6D.stop)
        out[:, rot] = (1.0 - scale) * _IDENTITY_ROT6D + scale * out[:, rot]
    return out


class PlatformClient:
    """Drives one platform from an `N0Client`: `start_episode()`, then `step(observation)` per tick
    (or, as a `client.runtime` agent, `reset()` and `act(observation)` inside a `Runtime`).

    platform: a `PlatformConfig` or a registered platform name.
    client: a connected `N0Client` (its `describe()` is read once here); None to only `plan()`
        logged chunks offline, with `info` given.
    info: the served model (`ModelSpec`, or an `info` reply) to use instead of asking the server.
    ik: one solver per arm (objects with `solve_chunk(poses, q_start)` and
        `forward_kinematics(q)`, like `kinematics.ik.ArmIK`); default: `ArmIK` per arm at the
        platform's control period.
    action_convention: overrides the convention the server reports (rarely needed).
    prompt: the task sent with each episode's reset (None: the server's default).
    clock: the monotonic clock observations are stamped with.
    """

    def __init__(self, platform: PlatformConfig | str, client: N0Client | None,
                 ik: Sequence[object] | None = None, *, info: ModelSpec | Mapping[str, object] | None = None,
                 action_convention: str | None = None, prompt: str | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.platform = get_platform(platform) if isinstance(platform, str) else platform
        self.client = client
        self.prompt = prompt
        self.limits = self.platform.safety_limits()
        self.clock = clock
        if info is None:
            if client is None:
                raise ValueError("info: required when no client is given")
            spec = client.describe()
        else:
            spec = info if isinstance(info, ModelSpec) else ModelSpec.from_info(info)
        self._check_spec(spec)
        self.spec = spec
        self.action_convention = relative.check_convention(action_convention or spec.action_convention)
        # What the chunk holds: end-effector poses (IK resolves joints) or joint targets (no IK).
        self.action_space = spec.action_space
        if self.action_space not in ACTION_SPACES:
            hint = (" (the checkpoint does not say: restart n0-serve with --action-space ee_pose|joint)"
                    if self.action_space == "unspecified" else "")
            raise ValueError(f"server info action_space: expected one of {list(ACTION_SPACES)}, got "
                             f"{self.action_space!r}{hint}")
        if self.action_space == "joint":
            if relative.parse_convention(self.action_convention).kind in relative.POSE_CONVENTIONS:
                raise ValueError(f"server info: a joint-space checkpoint with the pose convention "
                                 f"{self.action_convention!r} cannot be executed")
            self._joint_counts = [len(self.platform.arms[i].joint_names) for i in self._slot_order()]
            layout.joint_slices(self._joint_counts)  # the platform's joints fit the container
        self._used_dims = np.zeros(layout.CONTAINER_DIM, dtype=bool)
        if self.action_space == "joint":
            for dims, grip in layout.joint_slices(self._joint_counts):
                self._used_dims[dims] = self._used_dims[grip] = True
        else:
            for arm in self.platform.arms:
                self._used_dims[layout.slot_slice(arm.slot)] = True
        self.send_tactile = spec.tactile and bool(self.platform.tactile_views)
        if ik is None:
            from kinematics.ik import ArmIK  # placo: loaded only when a platform is driven

            period = self.platform.control_period_s
            ik = [ArmIK(arm.ik_spec, control_period=period) for arm in self.platform.arms]
        if len(ik) != self.platform.num_arms:
            raise ValueError(f"ik: expected one solver per arm ({self.platform.num_arms}), got {len(ik)}")
        self.ik = list(ik)
        self.executor: ChunkExecutor[JointCommand] = ChunkExecutor(horizon=spec.action_horizon)
        self._commanded: np.ndarray | None = None
        self.last_chunk: PlannedChunk | None = None  # the last chunk loaded into the executor
        self.last_result: PredictResult | None = None  # the last reply, loaded or refused
        self.baseline_recaptures = 0
        # Set when the server re-captured the baselines; marks the next chunk that is loaded,
        # even when the chunk of that very reply was refused (e.g. stale after an outage).
        self._recapture_pending = False

    def _check_spec(self, spec: ModelSpec) -> None:
        if spec.action_dim != layout.CONTAINER_DIM:
            raise ValueError(f"server info action_dim: expected {layout.CONTAINER_DIM}, got "
                             f"{spec.action_dim}")
        cameras = [c for c in self.platform.cameras if c not in spec.cameras]
        views = [v for v in self.platform.tactile_views if v not in spec.tactile_views] \
            if spec.tactile else []
        if cameras or views:
            # One line naming both sides: what the platform sends, what the model takes.
            takes = f"cameras {list(spec.cameras)}" + (
                f" and tactile views {list(spec.tactile_views)}" if spec.tactile else " (no tactile)")
            lacks = " and ".join(part for part in (f"cameras {cameras}" if cameras else "",
                                                   f"tactile views {views}" if views else "") if part)
            model = f"the served model {spec.model!r}" if spec.model else "the served model"
            single = self.platform.num_arms == 2 and SECOND_ARM_CAMERA not in spec.cameras
            hint = "; it is a single-arm model: choose a single-arm platform (e.g. ur5e)" if single else ""
            raise ValueError(f"platform {self.platform.name!r} ({self.platform.num_arms} arm(s)) sends "
                             f"{lacks} that {model} does not take (it takes {takes}){hint}")

    # -- episode ----------------------------------------------------------------------------

    def start_episode(self, prompt: str | None = None) -> None:
        """Reset the server session (call with the grippers open and out of contact).

        The first observation after this is captured as each tactile view's zero-contact
        baseline. Any pending chunk of a previous episode is dropped. `prompt`: the episode's
        task (None: the client's `prompt`).
        """
        views = list(self.platform.tactile_views) if self.send_tactile else None
        self._require_client().reset(prompt=prompt if prompt is not None else self.prompt,
                                     robot=self.platform.robot_schema, tactile_views=views)
        self.executor.abort()
        self._commanded = None
        self._recapture_pending = False

    def _require_client(self) -> N0Client:
        if self.client is None:
            raise RuntimeError("this PlatformClient has no N0Client (offline planning only)")
        return self.client

    def stop(self) -> int:
        """Drop the rest of the current chunk (e.g. on an emergency stop); returns steps dropped."""
        return self.executor.abort()

    # -- state ------------------------------------------------------------------------------

    def _check_observation(self, observation: Observation) -> None:
        n = self.platform.num_arms
        if len(observation.joints) != n or len(observation.grippers) != n:
            raise ValueError(f"observation: expected joints and grippers for {n} arm(s), got "
                             f"{len(observation.joints)} and {len(observation.grippers)}")
        for i, arm in enumerate(self.platform.arms):
            q = np.asarray(observation.joints[i], dtype=np.float64)
            limits = self.limits.arms[i]
            if q.shape != (len(arm.joint_names),):
                raise ValueError(f"observation.joints[{i}] (arm {arm.label!r}): expected "
                                 f"({len(arm.joint_names)},) joint positions, got {q.shape}")
            if not np.all(np.isfinite(q)):
                raise SafetyViolation("non_finite", f"arm {arm.label!r}: measured joint positions are not "
                                      f"finite ({q})", arm=arm.label)
            outside = np.flatnonzero((q < limits.q_min - 1e-6) | (q > limits.q_max + 1e-6))
            if outside.size:
                j = int(outside[0])
                raise SafetyViolation(
                    "joint_limit", f"arm {arm.label!r}: measured joint {arm.joint_names[j]!r} = "
                    f"{q[j]:.4f} rad is outside its limits [{limits.q_min[j]:.4f}, "
                    f"{limits.q_max[j]:.4f}] rad",
                    joint=arm.joint_names[j], value=float(q[j]), arm=arm.label)

    def measured_state(self, observation: Observation) -> np.ndarray:
        """The container of the measured EE poses (FK of the joints) and grippers; for a joint-space
        checkpoint, of the measured joints and grippers."""
        if self.action_space == "joint":
            ordered = self._slot_order()
            return layout.pack_joints(
                [np.asarray(observation.joints[i], dtype=np.float64) for i in ordered],
                [float(self.platform.arms[i].gripper.to_container(observation.grippers[i])) for i in ordered])
        poses, grippers = [], []
        for i, arm in enumerate(self.platform.arms):
            poses.append(self.ik[i].forward_kinematics(np.asarray(observation.joints[i], dtype=np.float64)))
            grippers.append(float(arm.gripper.to_container(observation.grippers[i])))
        return self._pack(poses, grippers)

    def _slot_order(self) -> list[int]:
        """Platform arm indices in container order (slot 0 first)."""
        return sorted(range(self.platform.num_arms), key=lambda i: self.platform.arms[i].slot)

    def _pack(self, poses: Sequence[np.ndarray], grippers: Sequence[float]) -> np.ndarray:
        ordered = self._slot_order()
        return layout.pack([poses[i] for i in ordered], [grippers[i] for i in ordered])

    def state(self, observation: Observation) -> np.ndarray:
        """The 32-d state sent with a request, per the platform's state source."""
        if self.platform.state_source == "commanded" and self._commanded is not None:
            return self._commanded.copy()
        return self.measured_state(observation)

    # -- chunks -----------------------------------------------------------------------------

    def plan(self, actions: np.ndarray, observation: Observation, state: np.ndarray) -> PlannedChunk:
        """Chunk-relative actions (H, 32) -> checked joint commands. Raises `SafetyViolation`."""
        started = time.perf_counter()
        actions = np.asarray(actions)
        if actions.ndim != 2 or actions.shape[1] != layout.CONTAINER_DIM:
            raise ValueError(f"actions: expected (H, {layout.CONTAINER_DIM}), got {actions.shape}")
        self._check_observation(observation)
        check_actions_finite(actions)
        num_arms = self.platform.num_arms
        scaled = scale_relative_chunk(actions, self.platform.action_scale, num_arms, self.action_convention,
                                      np.asarray(state, dtype=np.float64))
        try:
            absolute = relative.to_absolute(scaled, state, self.action_convention, num_arms=num_arms)
        except ValueError as exc:  # e.g. a degenerate rot6d in the chunk: no rotation to execute
            raise SafetyViolation("invalid_action", f"chunk cannot be made absolute: {exc}") from None
        # Dims no arm of this platform uses (slot 1 of a single arm, the padding) carry nothing: the
        # commanded state sent with the next request must not echo what the model put there.
        absolute = np.where(self._used_dims, absolute, 0.0)
        horizon = absolute.shape[0]
        joints, grippers, targets, pos_errs, rot_errs = [], [], [], [], []
        if self.action_space == "joint":
            joints, grippers, targets = self._joint_targets(absolute, observation)
            pos_errs = rot_errs = [np.zeros(horizon)] * num_arms  # no IK: the targets are the joints
        for i, arm in enumerate(self.platform.arms if self.action_space == "ee_pose" else ()):
            poses = layout.slot_poses(absolute, arm.slot)
            gripper = arm.gripper.to_device(layout.slot_gripper(absolute, arm.slot))
            world = (arm.base_pose @ poses)[:, :3, 3]
            check_arm_targets(self.limits, i, world, gripper)
            q_start = np.asarray(observation.joints[i], dtype=np.float64)
            try:
                result = self.ik[i].solve_chunk(poses, q_start)
            except IKError as exc:
                raise SafetyViolation("ik", f"arm {arm.label!r}: {exc}", arm=arm.label) from None
            check_ik(self.limits, i, result.pos_err, result.rot_err,
                     getattr(result, "velocity_limited", None), getattr(result, "at_joint_limit", None))
            check_arm_joints(self.limits, i, result.q, q_start)
            joints.append(result.q)
            grippers.append(gripper)
            targets.append(poses)
            pos_errs.append(np.asarray(result.pos_err))
            rot_errs.append(np.asarray(result.rot_err))
        chunk_index = self.executor.chunks_loaded
        tick0 = self.executor.tick
        commands = tuple(
            JointCommand(
                joints=tuple(joints[i][k].copy() for i in range(num_arms)),
                grippers=tuple(float(grippers[i][k]) for i in range(num_arms)),
                target_poses=tuple(targets[i][k] for i in range(num_arms)),
                container=absolute[k].copy(), chunk_index=chunk_index, step_index=k, tick=tick0 + k,
                new_chunk=k == 0, baseline_recaptured=False)
            for k in range(horizon))
        return PlannedChunk(commands=commands, state=np.array(state, dtype=np.float64), absolute=absolute,
                            ik_pos_err=tuple(pos_errs), ik_rot_err=tuple(rot_errs),
                            plan_ms=(time.perf_counter() - started) * 1e3)

    def measure_latency(self, observation: Observation, predicts: int = 3) -> float:
        """The slowest of `predicts` predict calls (seconds, request to checked reply) for this
        observation, on a throwaway session of the same server: this client's session, its tactile
        baselines and the executor are untouched. The first calls of a fresh server are its slowest
        (lazy initialization), so this also warms the server up before an episode."""
        if predicts < 1:
            raise ValueError(f"predicts: expected at least 1, got {predicts}")
        self._check_observation(observation)
        images, tactile, state = self._request_views(observation)
        slowest = 0.0
        with self._require_client().companion() as probe:
            probe.reset(robot=self.platform.robot_schema,
                        tactile_views=list(self.platform.tactile_views) if self.send_tactile else None)
            for _ in range(predicts):
                started = time.perf_counter()
                probe.predict(images, tactile, state.astype(np.float32))
                slowest = max(slowest, time.perf_counter() - started)
        return slowest

    def set_max_observation_age(self, seconds: float) -> None:
        """Change the observation-age limit (e.g. to fit a slow model's measured latency)."""
        self.limits = dataclasses.replace(self.limits, max_observation_age_s=float(seconds))

    def _request_views(self, observation: Observation) -> tuple[dict, dict, np.ndarray]:
        """The cameras, tactile views and state sent for this observation, checked against the platform."""
        state = self.state(observation)
        missing = [c for c in self.platform.cameras if c not in observation.images]
        if missing:
            raise ValueError(f"observation.images: missing camera(s) {missing} of platform "
                             f"{self.platform.name!r} (expected {list(self.platform.cameras)})")
        unknown = [v for v in observation.tactile if v not in self.platform.tactile_views]
        if unknown:
            raise ValueError(f"observation.tactile: view(s) {unknown} are not views of platform "
                             f"{self.platform.name!r} (expected some of {list(self.platform.tactile_views)})")
        # A platform tactile view absent here is treated by the server as its own baseline
        # (no contact), the deployment rule for a sensor that drops out.
        tactile = dict(observation.tactile) if self.send_tactile else {}
        images = {c: observation.images[c] for c in self.platform.cameras}
        return images, tactile, state

    def _joint_targets(self, absolute: np.ndarray, observation: Observation
                       ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
        """A joint-space chunk's per-arm joint targets and grippers, checked like IK output: joint
        limits, per-tick steps from the measured joints, and the workspace of their FK poses."""
        joints_by_slot, grippers_by_slot = layout.unpack_joints(absolute, self._joint_counts)
        joints, grippers, targets = [], [], []
        slot_of = {arm_index: k for k, arm_index in enumerate(self._slot_order())}
        for i, arm in enumerate(self.platform.arms):
            q = joints_by_slot[slot_of[i]]
            gripper = arm.gripper.to_device(grippers_by_slot[slot_of[i]])
            poses = np.stack([self.ik[i].forward_kinematics(step) for step in q])
            check_arm_targets(self.limits, i, (arm.base_pose @ poses)[:, :3, 3], gripper)
            check_arm_joints(self.limits, i, q, np.asarray(observation.joints[i], dtype=np.float64))
            joints.append(q)
            grippers.append(gripper)
            targets.append(poses)
        return joints, grippers, targets

    def request_chunk(self, observation: Observation, prompt: str | None = None) -> PlannedChunk:
        """Ask for, check and load the next chunk. Refused while the current chunk has steps left."""
        self.executor.check_request_allowed()
        self._check_observation(observation)
        check_observation_age(observation.captured_at, self.clock(), self.limits.max_observation_age_s)
        images, tactile, state = self._request_views(observation)
        result = self._require_client().predict(images, tactile, state.astype(np.float32), prompt=prompt)
        self.last_result = result
        if result.baseline_recaptured:
            self.baseline_recaptures += 1
            self._recapture_pending = True
            logger.warning("the server lost the session mid-episode; the tactile baseline was re-captured "
                           "from the current frames (contact at this moment reads as zero)")
        planned = self.plan(result.actions, observation, state)
        # The chunk is about to be executed from the joints in `observation`: refuse it when
        # those readings have aged past the limit while the server was thinking.
        check_observation_age(observation.captured_at, self.clock(), self.limits.max_observation_age_s)
        commands = planned.commands
        if self._recapture_pending:
            commands = tuple(dataclasses.replace(c, baseline_recaptured=True) for c in commands)
        planned = dataclasses.replace(planned, commands=commands, result=result)
        self.executor.load(planned.commands)
        self._recapture_pending = False
        self.last_chunk = planned
        return planned

    def step(self, observation: Observation, prompt: str | None = None) -> JointCommand:
        """The command for this tick: the next step of the current chunk, or of a new one."""
        if self.executor.needs_chunk:
            self.request_chunk(observation, prompt)
        command = self.executor.next_step()
        self._commanded = command.container
        return command

    # -- as a client.runtime agent ------------------------------------------------------------

    def reset(self) -> None:
        """`start_episode()` with the client's prompt."""
        self.start_episode()

    def act(self, observation: Observation) -> JointCommand:
        return self.step(observation)

    @property
    def chunk(self) -> PlannedChunk | None:
        return self.last_chunk

