"""Platform configurations: which arms, where they stand, how their grippers and limits map.

A platform is one robot cell as the policy sees it: one or two arms (each filling one slot of
the 32-d container), the cameras and tactile views it sends, its control rate and state source,
and the limits the safety checks enforce. Arm models (URDF, joint names, joint and velocity
limits) come from `kinematics.robots`; this module adds what depends on the cell.

Frames: each arm's container slot is expressed in that arm's own base frame (the URDF root).
`base_pose` places the arm base in the cell's world frame; the workspace box is in the world
frame, so two arms of a dual-arm cell share one box definition.

Gripper: the container's gripper channel is mapped linearly to device units
(`GripperMapping`), with container 0 = closed and 1 = open by default. The device ranges below
are the published strokes of the usual grippers of each arm; configure them for the hardware.

Workspace boxes are conservative defaults sized from each arm's reach; they are meant to be
tightened to the actual cell (table height, fixtures) before running on hardware.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from client.protocol import CAMERAS
from client.safety import ArmLimits, SafetyLimits
from kinematics import robots

STATE_SOURCES = ("commanded", "measured")
SINGLE_ARM_CAMERAS = CAMERAS[:2]  # base and the left (only) wrist
DUAL_ARM_CAMERAS = CAMERAS
LEFT_TACTILE = ("left_wrist_left", "left_wrist_right")
RIGHT_TACTILE = ("right_wrist_left", "right_wrist_right")


@dataclass(frozen=True)
class GripperMapping:
    """Linear map between the container's gripper value and the device command."""

    device_closed: float
    device_open: float
    unit: str
    container_closed: float = 0.0
    container_open: float = 1.0

    def __post_init__(self) -> None:
        if self.device_closed == self.device_open:
            raise ValueError("gripper: device_closed and device_open must differ")
        if self.container_closed == self.container_open:
            raise ValueError("gripper: container_closed and container_open must differ")

    @property
    def device_min(self) -> float:
        return min(self.device_closed, self.device_open)

    @property
    def device_max(self) -> float:
        return max(self.device_closed, self.device_open)

    def to_device(self, value: np.ndarray | float) -> np.ndarray:
        """Container gripper value(s) -> device units (not clipped: the safety check rejects)."""
        t = (np.asarray(value, dtype=np.float64) - self.container_closed) / (
            self.container_open - self.container_closed)
        return self.device_closed + t * (self.device_open - self.device_closed)

    def to_container(self, device: np.ndarray | float) -> np.ndarray:
        """Device units -> container gripper value(s)."""
        t = (np.asarray(device, dtype=np.float64) - self.device_closed) / (
            self.device_open - self.device_closed)
        return self.container_closed + t * (self.container_open - self.container_closed)


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], dtype=np.float64)


@dataclass(frozen=True)
class ArmConfig:
    """One arm of a platform."""

    label: str  # "left" / "right": names the arm in messages and logs
    robot: str  # kinematics.robots arm name ("ur5e", "fr3", ...)
    slot: int  # container slot (0 or 1)
    gripper: GripperMapping
    workspace_min: tuple[float, float, float]  # world frame, metres
    workspace_max: tuple[float, float, float]
    home: tuple[float, ...]  # a comfortable joint configuration away from limits and singularities
    base_pose: np.ndarray = field(default_factory=lambda: np.eye(4))  # arm base in the world
    tactile_views: tuple[str, ...] = ()  # the model's tactile views of this arm's fingers
    ee_frame: str | None = None  # None: the arm model's end-effector frame

    def __post_init__(self) -> None:
        spec = robots.arm_spec(self.robot)
        if self.slot not in (0, 1):
            raise ValueError(f"arm {self.label!r} slot: expected 0 or 1, got {self.slot!r}")
        base = np.asarray(self.base_pose, dtype=np.float64)
        if base.shape != (4, 4) or not np.allclose(base[3], [0, 0, 0, 1]):
            raise ValueError(f"arm {self.label!r} base_pose: expected a 4x4 rigid transform, got "
                             f"{base.shape}")
        object.__setattr__(self, "base_pose", base)
        if len(self.home) != spec.dof:
            raise ValueError(f"arm {self.label!r} home: expected {spec.dof} joint values for "
                             f"{self.robot}, got {len(self.home)}")

    @property
    def spec(self) -> robots.ArmSpec:
        return robots.arm_spec(self.robot)

    @property
    def end_effector_frame(self) -> str:
        return self.ee_frame or self.spec.ee_frame

    @property
    def ik_spec(self) -> robots.ArmSpec:
        """The arm model with this platform's end-effector frame (what IK and FK solve for)."""
        return dataclasses.replace(self.spec, ee_frame=self.end_effector_frame)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.spec.joint_names


@dataclass(frozen=True)
class PlatformConfig:
    """A robot cell: arms, sensors, control rate, state source and safety settings."""

    name: str
    arms: tuple[ArmConfig, ...]
    cameras: tuple[str, ...]
    control_hz: float = 30.0
    # "commanded": the state sent with a request is the last commanded target pose (the
    # reference deployment's choice; chunks then chain exactly). "measured": FK of the measured
    # joints. Before the first command of an episode both use the measured pose.
    state_source: str = "commanded"
    robot_schema: str | None = None  # the server's robot / norm-stat schema name for this platform
    max_observation_age_s: float = 0.5
    velocity_fraction: float = 1.0
    ik_position_tolerance_m: float = 2e-3
    ik_rotation_tolerance_rad: float = 2e-2
    # Shrinks the chunk-relative motion before it is made absolute (1.0 = as predicted). Only
    # for exercising the pipeline with untrained models, whose raw offsets are not executable;
    # a deployed platform keeps 1.0.
    action_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 1 <= len(self.arms) <= 2:
            raise ValueError(f"platform {self.name!r}: expected 1 or 2 arms, got {len(self.arms)}")
        slots = [a.slot for a in self.arms]
        if sorted(slots) != list(range(len(self.arms))):
            raise ValueError(f"platform {self.name!r}: arm slots must be {list(range(len(self.arms)))} "
                             f"(slot 0 first), got {slots}")
        if not self.cameras:
            raise ValueError(f"platform {self.name!r}: cameras: expected at least one camera")
        if self.state_source not in STATE_SOURCES:
            raise ValueError(f"platform {self.name!r} state_source: expected one of {STATE_SOURCES}, got "
                             f"{self.state_source!r}")
        if not self.control_hz > 0:
            raise ValueError(f"platform {self.name!r} control_hz: expected > 0, got {self.control_hz}")
        if not 0 < self.action_scale <= 1:
            raise ValueError(f"platform {self.name!r} action_scale: expected in (0, 1], got "
                             f"{self.action_scale}")
        views = self.tactile_views
        if len(set(views)) != len(views):
            raise ValueError(f"platform {self.name!r}: a tactile view belongs to two arms: {views}")

    @property
    def num_arms(self) -> int:
        return len(self.arms)

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.control_hz

    @property
    def tactile_views(self) -> tuple[str, ...]:
        return tuple(v for arm in self.arms for v in arm.tactile_views)

    def arm_in_slot(self, slot: int) -> ArmConfig:
        return next(a for a in self.arms if a.slot == slot)

    def replace(self, **changes: object) -> PlatformConfig:
        """A copy with some fields changed (e.g. `state_source="measured"`, `control_hz=50`)."""
        return dataclasses.replace(self, **changes)

    def safety_limits(self) -> SafetyLimits:
        arms = []
        for arm in self.arms:
            spec = arm.spec
            arms.append(ArmLimits(
                arm=arm.label, joint_names=spec.joint_names, q_min=spec.lower_limits,
                q_max=spec.upper_limits, v_max=spec.velocity_limits,
                workspace_min=np.array(arm.workspace_min), workspace_max=np.array(arm.workspace_max),
                gripper_min=arm.gripper.device_min, gripper_max=arm.gripper.device_max,
                gripper_unit=arm.gripper.unit))
        return SafetyLimits(arms=tuple(arms), control_period_s=self.control_period_s,
                            max_observation_age_s=self.max_observation_age_s,
                            velocity_fraction=self.velocity_fraction,
                            ik_position_tolerance_m=self.ik_position_tolerance_m,
                            ik_rotation_tolerance_rad=self.ik_rotation_tolerance_rad)


# ---------------------------------------------------------------------------------------------
# Per-arm defaults

ROBOTIQ_2F85 = GripperMapping(device_closed=0.0, device_open=0.085, unit="m")
FRANKA_HAND = GripperMapping(device_closed=0.0, device_open=0.08, unit="m")
PIPER_GRIPPER = GripperMapping(device_closed=0.0, device_open=70.0, unit="mm")
NORMALIZED_GRIPPER = GripperMapping(device_closed=0.0, device_open=1.0, unit="")

# robot -> (gripper, home joints, reach in metres, lowest z above the base plane)
_ARM_DEFAULTS: dict[str, tuple[GripperMapping, tuple[float, ...], float, float]] = {
    "ur5e": (ROBOTIQ_2F85, (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0), 0.85, 0.0),
    "fr3": (FRANKA_HAND, (0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854), 0.855, 0.0),
    "panda": (FRANKA_HAND, (0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854), 0.855, 0.0),
    "rizon4": (NORMALIZED_GRIPPER, (0.0, -0.6981, 0.0, 1.5708, 0.0, 0.6981, 0.0), 0.78, 0.0),
    "piper": (PIPER_GRIPPER, (0.0, 1.2, -1.0, 0.0, 0.6, 0.0), 0.626, 0.0),
    "x5": (NORMALIZED_GRIPPER, (0.0, 1.0, 1.0, 0.0, 0.0, 0.0), 0.62, 0.0),
}


def _arm(robot: str, label: str, slot: int, base_pose: np.ndarray, views: tuple[str, ...]) -> ArmConfig:
    gripper, home, reach, z_floor = _ARM_DEFAULTS[robot]
    origin = base_pose[:3, 3]
    return ArmConfig(label=label, robot=robot, slot=slot, gripper=gripper, home=home, base_pose=base_pose,
                     workspace_min=(origin[0] - reach, origin[1] - reach, origin[2] + z_floor),
                     workspace_max=(origin[0] + reach, origin[1] + reach, origin[2] + reach + 0.2),
                     tactile_views=views)


def single_arm(robot: str, name: str | None = None) -> PlatformConfig:
    """One arm at the world origin in slot 0, with the left gripper's two tactile views."""
    return PlatformConfig(name=name or robot, arms=(_arm(robot, "left", 0, _pose(), LEFT_TACTILE),),
                          cameras=SINGLE_ARM_CAMERAS, robot_schema=None)


def dual_arm(robot: str, separation_m: float, name: str | None = None) -> PlatformConfig:
    """Two arms side by side facing +x: left (slot 0) at +y, right (slot 1) at -y."""
    half = separation_m / 2
    return PlatformConfig(
        name=name or f"dual_{robot}",
        arms=(_arm(robot, "left", 0, _pose(y=half), LEFT_TACTILE),
              _arm(robot, "right", 1, _pose(y=-half), RIGHT_TACTILE)),
        cameras=DUAL_ARM_CAMERAS)


PLATFORMS: dict[str, Callable[[], PlatformConfig]] = {
    "ur5e": lambda: single_arm("ur5e"),
    "fr3": lambda: single_arm("fr3"),
    "panda": lambda: single_arm("panda"),
    "rizon4": lambda: single_arm("rizon4"),
    "piper": lambda: single_arm("piper"),
    "x5": lambda: single_arm("x5"),
    "dual_piper": lambda: dual_arm("piper", 0.6),
    "dual_x5": lambda: dual_arm("x5", 0.6),
    "dual_ur5e": lambda: dual_arm("ur5e", 1.0),
}


def platform_names() -> tuple[str, ...]:
    return tuple(PLATFORMS)


def get_platform(name: str, **changes: object) -> PlatformConfig:
    """The named platform configuration, optionally with fields changed."""
    if name not in PLATFORMS:
        raise ValueError(f"platform: unknown {name!r}, expected one of {list(PLATFORMS)}")
    config = PLATFORMS[name]()
    return config.replace(**changes) if changes else config
