"""The grasp task's constants and scene: ``GraspConfig`` (the published task), ``SceneParams``
(what a seed draws), ``ContactReading`` (one gel pad's contact) and the container of a top-down pose."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from client.protocol import CAMERAS as WIRE_CAMERAS
from client.protocol import TACTILE_VIEWS as WIRE_TACTILE_VIEWS
from kinematics.layout import CONTAINER_DIM

CAMERAS = WIRE_CAMERAS[:2]  # base and the wrist of the one arm
TACTILE_VIEWS = WIRE_TACTILE_VIEWS[:2]  # +y finger ("left" seen from the robot), -y finger
DEFAULT_PROMPT = "pick up the object"
ROBOT_NAME = "grasp_sim_arm"
GRAVITY = 9.81
# A slip is the ball sliding along the pads by more than the gel's give.
SLIP_DISTANCE_M = 0.003
# Tool z axis pointing at the table; the task is top-down and holds this orientation.
GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])
GRIPPER_DOWN_ROT6D = np.concatenate([GRIPPER_DOWN[:, 0], GRIPPER_DOWN[:, 1]])


@dataclass(frozen=True)
class GraspConfig:
    """Task constants. Defaults are the published task; tests shorten ``episode_ticks``."""

    fps: int = 30
    episode_ticks: int = 300  # 10 s
    chunk_horizon: int = 50
    camera_size: tuple[int, int] = (224, 224)
    tactile_size: tuple[int, int] = (240, 320)  # rows along the pad's length (z), columns across it (x)
    # Gripper (parallel jaw; command 0 = open, 1 = closed).
    gripper_open_gap: float = 0.085
    gripper_speed: float = 0.15  # m/s of gap change
    gripper_stall_force: float = 20.0  # N per finger: the motor cannot squeeze harder
    pad_length: float = 0.030  # m along z, from the fingertip up
    pad_width: float = 0.040  # m along x
    # N/m, in series with the ball. It bounds how stiff the hardest grasp feels: at 1500 the hardest
    # ball is crushed 4.6 mm past first contact, room for a learned probe's error (2500 N/m with
    # balls up to 6000 N/m gave 2.8 mm).
    gel_stiffness: float = 1500.0
    finger_length: float = 0.045
    finger_thickness: float = 0.012
    # Arm.
    ee_speed: float = 0.5  # m/s, per-tick limit on commanded motion
    workspace_min: tuple[float, float, float] = (0.20, -0.30, 0.002)
    workspace_max: tuple[float, float, float] = (0.75, 0.30, 0.45)
    # Balls.
    width_range: tuple[float, float] = (0.045, 0.075)  # diameter, m (visible)
    stiffness_range: tuple[float, float] = (50.0, 4000.0)  # N/m, log-uniform (not visible)
    object_x_range: tuple[float, float] = (0.42, 0.48)
    object_y_range: tuple[float, float] = (-0.03, 0.03)
    mass: float = 0.15  # kg, the same for every ball
    friction_static: float = 0.7
    friction_kinetic: float = 0.5
    crush_force: float = 5.0  # N per finger
    lift_success_m: float = 0.05
    # The task is complete once a successful grasp has been held with the arm still this long (a
    # second of hold, the template's `complete_after_s`, and half a second after it). With
    # `end_at_completion` an episode ends there, as a demonstration or a rollout of a real robot
    # does, instead of filling the rest of `episode_ticks` with frames where nothing is left to do.
    completion_s: float = 1.5
    end_at_completion: bool = False
    # Start pose of the arm: above the placement area, so the wrist camera sees the ball from the
    # first frame. (A start anywhere in a wider box, 0.32-0.40 x +/-0.08 m, with balls over
    # 0.40-0.50 x +/-0.06 m, left small models trained here unable to localize the ball at all.)
    start_x_range: tuple[float, float] = (0.41, 0.49)
    start_y_range: tuple[float, float] = (-0.04, 0.04)
    start_z_range: tuple[float, float] = (0.14, 0.18)

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    def gap_of(self, gripper: float) -> float:
        return self.gripper_open_gap * (1.0 - float(np.clip(gripper, 0.0, 1.0)))

    def gripper_of(self, gap: float) -> float:
        return float(np.clip(1.0 - gap / self.gripper_open_gap, 0.0, 1.0))

    def effective_stiffness(self, stiffness: float) -> float:
        return 1.0 / (1.0 / stiffness + 1.0 / self.gel_stiffness)

    @property
    def hold_force(self) -> float:
        """N per finger below which a ball held still slips out (static friction on both pads)."""
        return self.mass * GRAVITY / (2.0 * self.friction_static)


@dataclass(frozen=True)
class SceneParams:
    """Everything an episode's scene is made of; ``sample`` draws it from a seed."""

    object_xy: tuple[float, float]
    width: float
    stiffness: float
    start_position: tuple[float, float, float]
    texture_seed: int

    @classmethod
    def sample(cls, seed: int, config: GraspConfig) -> SceneParams:
        rng = np.random.default_rng([seed, 0x5CE7E])
        lo, hi = config.stiffness_range
        return cls(
            object_xy=(float(rng.uniform(*config.object_x_range)),
                       float(rng.uniform(*config.object_y_range))),
            width=float(rng.uniform(*config.width_range)),
            stiffness=float(math.exp(rng.uniform(math.log(lo), math.log(hi)))),
            start_position=(
                float(rng.uniform(*config.start_x_range)),
                float(rng.uniform(*config.start_y_range)),
                float(rng.uniform(*config.start_z_range)),
            ),
            texture_seed=int(rng.integers(0, 2**31 - 1)),
        )


@dataclass(frozen=True)
class ContactReading:
    """One gel pad's contact: what its tactile image renders (force sets brightness, radius the size)."""

    in_contact: bool
    force: float  # N, normal
    radius: float  # m, contact patch radius
    shear: float  # N, tangential, positive when the ball pulls toward the fingertip
    center_x: float  # m, patch centre across the pad (from the pad's middle)
    center_z: float  # m, patch centre along the pad (from the fingertip)


NO_CONTACT = ContactReading(False, 0.0, 0.0, 0.0, 0.0, 0.0)


def container(position: np.ndarray, gripper: float) -> np.ndarray:
    """The 32-d canonical container of one top-down pose (slot 0) and gripper value."""
    out = np.zeros(CONTAINER_DIM, dtype=np.float32)
    out[0:3] = position
    out[3:9] = GRIPPER_DOWN_ROT6D
    out[9] = gripper
    return out
