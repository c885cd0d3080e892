"""``GraspTask``: the grasp-and-lift environment, one physics step per tick (the model is in the
package docstring), observed through ``tasks.grasp.rendering``."""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from kinematics.layout import CONTAINER_DIM
from tasks.grasp.rendering import FrameGeometry, Renderer
from tasks.grasp.scene import (
    CAMERAS,
    GRAVITY,
    NO_CONTACT,
    SLIP_DISTANCE_M,
    TACTILE_VIEWS,
    ContactReading,
    GraspConfig,
    SceneParams,
    container,
)

STILL_SPEED = 0.02  # m/s: the arm counts as still below it (the stage annotation's motion threshold)
STILL_TICKS = 10  # measured over this many ticks (a tick's command noise alone moves it ~0.02 m/s)


class GraspTask:
    """Closed-loop environment: ``obs = env.reset()``, then ``obs = env.step(action)`` once per tick.

    ``action`` is the commanded ABSOLUTE 32-d container (slot 0 position in metres in the arm base
    frame, rot6d, gripper 0 open .. 1 closed); the task holds the gripper pointing down, so rotation
    channels must be a valid rot6d but do not move the wrist. Positions outside the workspace are
    clamped and motion is limited to ``ee_speed``. ``obs`` = {"images": {camera: 224x224x3 uint8},
    "tactile": {view: 240x320x3 uint8}, "state": (32,) float32}. ``render=False`` skips all images
    (``images`` and ``tactile`` are then empty) for fast evaluation of scripted controllers.
    """

    cameras = CAMERAS
    tactile_views = TACTILE_VIEWS

    def __init__(self, seed: int, config: GraspConfig | None = None, params: SceneParams | None = None,
                 render: bool = True):
        self.seed = int(seed)
        self.config = config or GraspConfig()
        self.params = params or SceneParams.sample(self.seed, self.config)
        self.render = render
        self._renderer = Renderer(self.config, self.params.texture_seed) if render else None
        self.reset()

    # -- episode ---------------------------------------------------------------------------------------

    def reset(self) -> dict[str, Any]:
        cfg, p = self.config, self.params
        self.tick = 0
        self.ee = np.array(p.start_position, dtype=np.float64)
        self.ee_velocity = np.zeros(3)
        self.gap = cfg.gripper_open_gap
        self.gripper_command = 0.0
        self.radius = p.width / 2
        self.ball_bottom = np.array([p.object_xy[0], p.object_xy[1], 0.0])  # x, y of centre; z of bottom
        self.ball_vz = 0.0
        self.force = 0.0
        self.shear = 0.0
        self.holding = False  # pads in contact with the ball
        self._grip_dz = 0.0
        self.slipping = False
        self.ever_slipped = False
        self.crushed = False
        self.crush_tick: int | None = None  # the tick the pads' force first passed the crush force
        self.peak_force = 0.0
        self.max_lift = 0.0
        self._still_success = 0  # ticks the grasp has been a success with the arm still, so far
        self._recent_ee: deque[np.ndarray] = deque(maxlen=STILL_TICKS)
        self.completed_tick: int | None = None  # the tick the task became complete (`completion_s`)
        return self.observation()

    @property
    def done(self) -> bool:
        if self.config.end_at_completion and self.completed_tick is not None:
            return True
        return self.tick >= self.config.episode_ticks

    @property
    def ball_centre(self) -> np.ndarray:
        return self.ball_bottom + np.array([0.0, 0.0, self.radius])

    @property
    def lift_height(self) -> float:
        """Height of the ball's bottom above the table (m)."""
        return float(self.ball_bottom[2])

    @property
    def success(self) -> bool:
        """Held without slip, lifted by at least ``lift_success_m``, never crushed (checked now)."""
        return (self.holding and not self.slipping and not self.crushed
                and self.lift_height >= self.config.lift_success_m)

    def outcome(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "success": self.success,
            "ticks": self.tick,
            "lift_height_m": round(self.lift_height, 4),
            "max_lift_m": round(self.max_lift, 4),
            "holding": self.holding,
            "slipping": self.slipping,
            "ever_slipped": self.ever_slipped,
            "crushed": self.crushed,
            "crush_tick": self.crush_tick,
            "completed_tick": self.completed_tick,
            "peak_force_n": round(self.peak_force, 3),
            "width_m": round(self.params.width, 4),
            "stiffness_n_per_m": round(self.params.stiffness, 1),
        }

    @property
    def state(self) -> np.ndarray:
        """The 32-d container of the measured end-effector pose and gripper opening."""
        return container(self.ee, self.config.gripper_of(self.gap))

    def step(self, action: np.ndarray) -> dict[str, Any]:
        if self.done:
            raise RuntimeError(f"episode is over after {self.tick} ticks; call reset()")
        target, gripper = self._parse_action(action)
        cfg = self.config
        dt = cfg.dt
        previous_ee = self.ee.copy()
        target = np.clip(target, cfg.workspace_min, cfg.workspace_max)
        move = target - self.ee
        distance = float(np.linalg.norm(move))
        limit = cfg.ee_speed * dt
        self.ee = self.ee + (move if distance <= limit else move * (limit / distance))
        self._block_from_above(previous_ee)
        self.gripper_command = gripper
        gap_target = cfg.gap_of(gripper)
        step = float(np.clip(gap_target - self.gap, -cfg.gripper_speed * dt, cfg.gripper_speed * dt))
        self.gap += step
        new_velocity = (self.ee - previous_ee) / dt
        acceleration_z = (new_velocity[2] - self.ee_velocity[2]) / dt
        self.ee_velocity = new_velocity
        self._contact_and_motion(previous_ee, acceleration_z)
        self.max_lift = max(self.max_lift, self.lift_height)
        self.tick += 1
        self._recent_ee.append(self.ee.copy())  # the arm's speed over the last STILL_TICKS, not its jitter
        moved = float(np.linalg.norm(self._recent_ee[-1] - self._recent_ee[0]))
        still = len(self._recent_ee) == STILL_TICKS and moved < STILL_SPEED * (STILL_TICKS - 1) * dt
        self._still_success = self._still_success + 1 if self.success and still else 0
        if self.completed_tick is None and self._still_success >= round(cfg.completion_s * cfg.fps):
            self.completed_tick = self.tick
        return self.observation()

    def _parse_action(self, action: np.ndarray) -> tuple[np.ndarray, float]:
        arr = np.asarray(action, dtype=np.float64)
        if arr.shape != (CONTAINER_DIM,):
            raise ValueError(
                f"action: expected the ({CONTAINER_DIM},) canonical container, got shape {arr.shape}")
        if not np.all(np.isfinite(arr[:10])):
            raise ValueError(f"action: slot 0 (dims 0-9) must be finite, got {arr[:10]}")
        r6 = arr[3:9]
        if np.linalg.norm(r6[:3]) < 1e-6 or np.linalg.norm(np.cross(r6[:3], r6[3:])) < 1e-6:
            raise ValueError(f"action: dims 3-8 must be a rot6d (two independent columns), got {r6}")
        return arr[0:3].copy(), float(np.clip(arr[9], 0.0, 1.0))

    # -- physics ---------------------------------------------------------------------------------------

    def _pad_overlap(self) -> tuple[float, float, bool]:
        """(dx, dz) of the ball centre in the pads' frame and whether the pads face the ball's equator."""
        cfg = self.config
        centre = self.ball_centre
        dx = float(centre[0] - self.ee[0])
        dz = float(centre[2] - self.ee[2])  # from the fingertip up
        facing = abs(dx) < cfg.pad_width / 2 and 0.0 <= dz <= cfg.pad_length
        return dx, dz, facing

    def _block_from_above(self, previous_ee: np.ndarray) -> None:
        """Fingers closed narrower than the ball cannot pass down through it: they rest on its top."""
        if self.holding or self.gap >= 2 * self.radius:
            return
        top = self.ball_bottom[2] + 2 * self.radius
        centre = self.ball_centre
        reach = self.config.pad_width / 2 + self.radius
        over = (abs(centre[0] - self.ee[0]) < reach
                and abs(centre[1] - self.ee[1]) < self.radius + self.gap / 2)
        if over and previous_ee[2] >= top - 1e-9 and self.ee[2] < top:
            self.ee[2] = top

    def _contact_and_motion(self, previous_ee: np.ndarray, acceleration_z: float) -> None:
        cfg, p = self.config, self.params
        dt = cfg.dt
        width = 2 * self.radius
        _, _, facing = self._pad_overlap()
        dy = float(self.ball_bottom[1] - self.ee[1])
        between = abs(dy) < self.gap / 2 + 1e-9
        if facing and between and self.gap < width + 2 * abs(dy):
            # A finger reaches the ball first and pushes it toward the middle of the gap.
            allowed = max(0.0, (self.gap - width) / 2)
            self.ball_bottom[1] = self.ee[1] + float(np.clip(dy, -allowed, allowed))
        k_eff = cfg.effective_stiffness(p.stiffness)
        was_holding = self.holding
        self.holding = bool(facing and between and self.gap < width)
        if self.holding and not was_holding:
            self._grip_dz = self._pad_overlap()[1]  # where on the pads the ball was gripped
        self.slipping = False
        self.shear = 0.0
        if not self.holding:
            self.force = 0.0
            self._fall(dt)
            return
        compression = width - self.gap
        if k_eff * compression > cfg.gripper_stall_force:  # the gripper stalls at its force limit
            self.gap = width - cfg.gripper_stall_force / k_eff
            compression = width - self.gap
        self.force = k_eff * compression
        self.peak_force = max(self.peak_force, self.force)
        if self.force > cfg.crush_force:
            if not self.crushed:
                self.crush_tick = self.tick  # the frame observed before this step: the last intact one
            self.crushed = True
        # Held: the ball follows the fingers horizontally; vertically it sticks or slides.
        self.ball_bottom[0] += self.ee[0] - previous_ee[0]
        ee_vz = (self.ee[2] - previous_ee[2]) / dt
        on_table = self.ball_bottom[2] <= 1e-9
        if on_table and ee_vz <= 0.0:
            self.ball_vz = 0.0  # the table carries the weight
            return
        needed = cfg.mass * (GRAVITY + acceleration_z)  # total tangential force both pads must supply
        capacity = 2.0 * cfg.friction_static * self.force
        if abs(needed) <= capacity:
            self.ball_vz = ee_vz
            self.ball_bottom[2] = max(0.0, self.ball_bottom[2] + ee_vz * dt)
            self.shear = needed / 2.0
        else:
            kinetic = 2.0 * cfg.friction_kinetic * self.force
            self.ball_vz = min(ee_vz, self.ball_vz + (kinetic / cfg.mass - GRAVITY) * dt)
            self.ball_bottom[2] = max(0.0, self.ball_bottom[2] + self.ball_vz * dt)
            if self.ball_bottom[2] <= 0.0:
                self.ball_vz = 0.0
            self.shear = kinetic / 2.0
            self.slipping = True
            # A slip is the ball sliding along the pads by more than the gel's give, not sensor jitter.
            if abs(self._pad_overlap()[1] - self._grip_dz) > SLIP_DISTANCE_M:
                self.ever_slipped = True
        if not self._pad_overlap()[2]:  # slid off the pads
            self.ever_slipped = True
            self.holding = False
            self.force = 0.0
            self.shear = 0.0

    def _fall(self, dt: float) -> None:
        if self.ball_bottom[2] > 0.0 or self.ball_vz > 0.0:
            self.ball_vz -= GRAVITY * dt
            self.ball_bottom[2] = max(0.0, self.ball_bottom[2] + self.ball_vz * dt)
            if self.ball_bottom[2] <= 0.0:
                self.ball_vz = 0.0

    # -- sensing ---------------------------------------------------------------------------------------

    def squeeze_force(self, gripper: float) -> float:
        """N per finger that gripper command ``gripper`` would press this ball with once the gap
        settles (0 where it leaves the ball free; the motor's stall limit not applied)."""
        cfg = self.config
        compression = max(0.0, 2 * self.radius - cfg.gap_of(gripper))
        return cfg.effective_stiffness(self.params.stiffness) * compression

    def contact_readings(self) -> dict[str, ContactReading]:
        """Per tactile view, the contact its image renders (both pads feel the same squeeze)."""
        if not self.holding or self.force <= 0.0:
            return dict.fromkeys(TACTILE_VIEWS, NO_CONTACT)
        dx, dz, _ = self._pad_overlap()
        radius = math.sqrt(self.radius * self.force / self.params.stiffness)
        reading = ContactReading(True, self.force, radius, self.shear, dx, dz)
        return dict.fromkeys(TACTILE_VIEWS, reading)

    def _scene(self) -> FrameGeometry:
        squeeze = min(1.0, self.gap / (2 * self.radius)) if self.holding else 1.0
        return FrameGeometry(self.ee.copy(), self.gap, self.ball_centre, self.radius, squeeze, self.crushed)

    def observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {"images": {}, "tactile": {}, "state": self.state}
        if self._renderer is not None:
            scene = self._scene()
            obs["images"] = {"base_0_rgb": self._renderer.base_image(scene),
                             "left_wrist_0_rgb": self._renderer.wrist_image(scene)}
            readings = self.contact_readings()
            obs["tactile"] = {view: self._renderer.tactile_image(view, readings[view], self.tick)
                              for view in TACTILE_VIEWS}
        return obs
