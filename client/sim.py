"""A kinematic simulated robot for exercising the client without hardware.

Tracking is perfect: a joint command is the next measured joint state. Nothing is rendered:
camera frames are synthetic arrays (a fixed gradient with a marker that moves with the tick),
tactile frames are a static gel-like baseline image, optionally with Gaussian contact blobs
pressed into it (`set_contact`). The measured end-effector pose comes from the same FK the
client uses (`kinematics.ik.ArmIK.forward_kinematics`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from client.platforms import PlatformConfig, get_platform
from client.robot_client import JointCommand, Observation


def _gradient(height: int, width: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y = np.linspace(0.0, 1.0, height)[:, None, None]
    x = np.linspace(0.0, 1.0, width)[None, :, None]
    colour = rng.uniform(0.2, 0.8, size=(1, 1, 3))
    frame = 255.0 * (0.5 * colour + 0.3 * y + 0.2 * x)
    return np.clip(frame, 0, 255).astype(np.uint8)


class SimRobot:
    """Simulated platform: `observe()` for readings, `apply(command)` to move (or, as a
    `client.runtime` environment, `reset()` and `step(command)`).

    platform: a `PlatformConfig` or a registered name.
    joints: start joint positions per arm (default: each arm's home).
    image_size, tactile_size: (height, width) of the synthetic frames (tactile at a sensor-like
        resolution; the server resizes).
    """

    def __init__(self, platform: PlatformConfig | str, joints: Sequence[np.ndarray] | None = None, *,
                 image_size: tuple[int, int] = (224, 224), tactile_size: tuple[int, int] = (240, 320),
                 seed: int = 0, clock: Callable[[], float] = time.monotonic) -> None:
        from kinematics.ik import ArmIK  # placo: loaded only when simulating

        self.platform = get_platform(platform) if isinstance(platform, str) else platform
        self.clock = clock
        self.fk = [ArmIK(arm.ik_spec, control_period=None) for arm in self.platform.arms]
        homes = [np.array(arm.home, dtype=np.float64) for arm in self.platform.arms]
        self.joints = [np.array(q, dtype=np.float64) for q in (joints if joints is not None else homes)]
        if len(self.joints) != self.platform.num_arms:
            raise ValueError(f"joints: expected one array per arm ({self.platform.num_arms}), "
                             f"got {len(self.joints)}")
        for i, (q, arm) in enumerate(zip(self.joints, self.platform.arms, strict=True)):
            if q.shape != (len(arm.joint_names),):
                raise ValueError(f"joints[{i}]: expected ({len(arm.joint_names)},), got {q.shape}")
        self.grippers = [float(arm.gripper.device_open) for arm in self.platform.arms]
        self._images = {cam: _gradient(*image_size, seed + i) for i, cam in enumerate(self.platform.cameras)}
        self._tactile_base = {view: _gradient(*tactile_size, seed + 100 + i)
                              for i, view in enumerate(self.platform.tactile_views)}
        self._contacts: dict[str, tuple[float, float, float]] = {}
        self.tick = 0
        self.applied: list[JointCommand] = []

    # -- sensing ----------------------------------------------------------------------------

    def set_contact(self, view: str, strength: float, center: tuple[float, float] = (0.5, 0.5)) -> None:
        """Press a contact blob into a tactile view (strength 0 removes it; 1 = strong)."""
        if view not in self._tactile_base:
            raise ValueError(f"view: expected one of {list(self._tactile_base)}, got {view!r}")
        if strength <= 0:
            self._contacts.pop(view, None)
        else:
            self._contacts[view] = (float(strength), float(center[0]), float(center[1]))

    def tactile_frame(self, view: str) -> np.ndarray:
        base = self._tactile_base[view]
        if view not in self._contacts:
            return base.copy()
        strength, cy, cx = self._contacts[view]
        h, w = base.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w]
        sigma = 0.08 * min(h, w)
        blob = np.exp(-(((yy - cy * h) ** 2 + (xx - cx * w) ** 2) / (2 * sigma**2)))
        darker = base.astype(np.float64) * (1.0 - 0.6 * min(strength, 1.0) * blob[..., None])
        return darker.astype(np.uint8)

    def camera_frame(self, camera: str) -> np.ndarray:
        frame = self._images[camera].copy()
        h, w = frame.shape[:2]
        r, c = (self.tick * 3) % (h - 8), (self.tick * 5) % (w - 8)
        frame[r:r + 8, c:c + 8] = 255  # a marker that moves, so consecutive frames differ
        return frame

    def ee_poses(self) -> list[np.ndarray]:
        """Measured end-effector pose of each arm, in its own base frame."""
        return [fk.forward_kinematics(q) for fk, q in zip(self.fk, self.joints, strict=True)]

    def observe(self) -> Observation:
        return Observation(
            images={cam: self.camera_frame(cam) for cam in self.platform.cameras},
            tactile={view: self.tactile_frame(view) for view in self.platform.tactile_views},
            joints=[q.copy() for q in self.joints], grippers=list(self.grippers), captured_at=self.clock())

    # -- as a client.runtime environment ----------------------------------------------------

    done = False  # a simulated arm runs until the loop stops it

    def reset(self) -> Observation:
        """The first observation of an episode (the arm stays where it is)."""
        return self.observe()

    def step(self, command: JointCommand) -> Observation:
        self.apply(command)
        return self.observe()

    # -- acting -----------------------------------------------------------------------------

    def apply(self, command: JointCommand) -> None:
        """Track the command exactly (the next measured state is the command)."""
        if len(command.joints) != self.platform.num_arms:
            raise ValueError(f"command: expected joints for {self.platform.num_arms} arm(s), got "
                             f"{len(command.joints)}")
        for i, q in enumerate(command.joints):
            q = np.asarray(q, dtype=np.float64)
            if q.shape != self.joints[i].shape:
                raise ValueError(f"command.joints[{i}]: expected {self.joints[i].shape}, got {q.shape}")
            self.joints[i] = q.copy()
        self.grippers = [float(g) for g in command.grippers]
        self.applied.append(command)
        self.tick += 1
