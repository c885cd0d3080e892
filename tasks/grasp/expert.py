"""Scripted controllers: ``ScriptedExpert`` (touch-guided probe and squeeze; ``use_touch=False`` the
vision-only baseline), whole episodes of it, and the task's description written beside datasets."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from kinematics.layout import CONTAINER_DIM
from tasks.grasp.physics import GraspTask
from tasks.grasp.scene import (
    CAMERAS,
    DEFAULT_PROMPT,
    GRIPPER_DOWN_ROT6D,
    NO_CONTACT,
    ROBOT_NAME,
    TACTILE_VIEWS,
    ContactReading,
    GraspConfig,
)


def _min_jerk(start: np.ndarray, end: np.ndarray, steps: int) -> np.ndarray:
    tau = np.arange(1, steps + 1, dtype=np.float64)[:, None] / steps
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    return start + s * (end - start)


@dataclass
class _Plan:
    position: list[np.ndarray] = field(default_factory=list)
    gripper: list[float] = field(default_factory=list)

    def hold(self, position: np.ndarray, gripper: float, steps: int) -> None:
        self.position.extend([position.copy()] * steps)
        self.gripper.extend([gripper] * steps)

    def move(self, start: np.ndarray, end: np.ndarray, gripper: float, steps: int) -> None:
        self.position.extend(_min_jerk(start, end, steps))
        self.gripper.extend([gripper] * steps)

    def ramp_gripper(self, position: np.ndarray, start: float, end: float, steps: int) -> None:
        self.position.extend([position.copy()] * steps)
        self.gripper.extend(list(start + (end - start) * np.arange(1, steps + 1) / steps))


class ScriptedExpert:
    """Chunked scripted controller; ``plan(env)`` returns the next ``H`` absolute actions (H, 32).

    It observes what the cameras show (ball position and diameter, with per-episode perception error)
    and, with ``use_touch``, the pads' contact reading (force and contact radius, with reading noise).
    Each plan is made from the current observation alone:

    - gripper open, nothing felt: approach (after the still baseline period at the episode start),
      descend so the pads face the ball's equator, close to a light probe squeeze (per episode, in
      ``probe_range_m``);
    - probe closed and contact felt: estimate the ball's stiffness from the reading
      (``k = R F / a^2``), squeeze to ``target_force``, settle, lift; once lifted, hold;
    - gripper closed but nothing felt (missed, dropped): open and back off above the ball.

    ``use_touch=False`` is the vision-only baseline: the same approach, then a fixed compression
    ``vision_compression_m`` of the seen diameter, and it cannot tell a miss from a grasp.
    """

    # Probe squeeze past first contact, drawn per episode. A learned policy's probe closes a few
    # millimetres off the expert's; demonstrations whose probes spread over this range show the
    # squeeze that follows from each reading (after a fixed 1.5 mm probe, which presses the hardest
    # ball with 1.6 N, the models trained here met probe forces of 3 N and more in their rollouts).
    probe_range_m = (0.001, 0.0035)
    first_look_sigma_m = 0.006  # position error per axis of a look from above first_look_above_m
    first_look_above_m = 0.11
    # N per finger: the middle of the slip..crush window (hold_force 1.05 N .. crush_force 5 N). A
    # gripper command maps to force linearly on each ball, so the middle leaves the most room for a
    # learned squeeze's error either way (2 N left 0.95 N above the slip limit, 0.02 of the gripper
    # range on a ball of medium stiffness).
    target_force = 3.0
    vision_compression_m = 0.004  # best single compression for the stiffness prior (see docs)

    def __init__(self, seed: int, config: GraspConfig | None = None, use_touch: bool = True,
                 action_noise: bool = True):
        self.config = config or GraspConfig()
        self.use_touch = use_touch
        self.action_noise = action_noise
        rng = np.random.default_rng([seed, 0xE4E])
        self.rng = np.random.default_rng([seed, 0xE4F])  # per-tick noise, drawn as plans are made
        self.perception_xy = rng.normal(0.0, 0.0025, size=2)
        self.perception_width = float(rng.normal(0.0, 0.0004))
        # From high above (the start pose) the ball's position is seen coarsely; the next plan, made
        # from close by, corrects the approach. So the demonstrations show how to correct an offset.
        self.first_look_xy = rng.normal(0.0, self.first_look_sigma_m, size=2)
        self.grasp_z_offset = float(rng.uniform(-0.005, 0.005))
        self.pregrasp_height = float(rng.uniform(0.05, 0.08))
        self.baseline_ticks = int(rng.integers(18, 25))  # 0.6-0.8 s still at the start
        self.approach_speed = float(rng.uniform(0.10, 0.14))
        self.descend_speed = float(rng.uniform(0.06, 0.09))
        self.close_ticks = int(rng.integers(9, 14))
        self.squeeze_ticks = int(rng.integers(8, 13))
        self.settle_ticks = int(rng.integers(4, 9))
        self.lift_m = float(rng.uniform(0.08, 0.12))
        self.lift_ticks = int(rng.integers(22, 29))
        self.probe_m = float(rng.uniform(*self.probe_range_m))

    def _seen(self, env: GraspTask) -> tuple[np.ndarray, float]:
        """Ball centre (x, y) and diameter as the cameras give them."""
        error = self.perception_xy + (self.first_look_xy if env.ee[2] > self.first_look_above_m else 0.0)
        return env.ball_bottom[:2] + error, 2 * env.radius + self.perception_width

    def _felt(self, env: GraspTask) -> ContactReading:
        reading = env.contact_readings()[TACTILE_VIEWS[0]]
        if not reading.in_contact:
            return reading
        noise = self.rng.normal(1.0, 0.04, size=2)
        return replace(reading, force=reading.force * noise[0], radius=reading.radius * noise[1])

    def plan(self, env: GraspTask) -> np.ndarray:
        cfg = self.config
        horizon = cfg.chunk_horizon
        xy, width = self._seen(env)
        radius = width / 2
        grasp_z = max(0.003, radius - cfg.pad_length / 2 + self.grasp_z_offset)
        lift_z = grasp_z + self.lift_m
        here = env.ee.copy()
        gripper_now = cfg.gripper_of(env.gap)
        command = env.gripper_command
        probe = cfg.gripper_of(width - self.probe_m)
        reading = self._felt(env) if self.use_touch else NO_CONTACT
        # Closed: at the probe or tighter, or holding the ball after easing a firm probe to the target.
        closed = gripper_now >= probe - 0.02 or reading.in_contact
        plan = _Plan()
        if closed and (reading.in_contact or not self.use_touch):
            if self.use_touch:
                stiffness = radius * reading.force / max(reading.radius, 1e-5) ** 2
                k_eff = cfg.effective_stiffness(stiffness)
                gap_target = env.gap - (self.target_force - reading.force) / k_eff
            else:
                gap_target = width - self.vision_compression_m
            squeeze = cfg.gripper_of(max(0.004, gap_target))
            plan.ramp_gripper(here, command, squeeze, self.squeeze_ticks)
            if here[2] < lift_z - 0.01:
                plan.hold(here, squeeze, self.settle_ticks)
                plan.move(here, np.array([here[0], here[1], lift_z]), squeeze, self.lift_ticks)
        elif closed:
            # Closed on nothing: let go and back off above the ball.
            plan.ramp_gripper(here, command, 0.0, 8)
            above = np.array([here[0], here[1], max(here[2], grasp_z + self.pregrasp_height)])
            plan.move(here, above, 0.0, 15)
        else:
            wait = max(0, self.baseline_ticks - env.tick)
            plan.hold(here, command, wait)
            pregrasp = np.array([xy[0], xy[1], grasp_z + self.pregrasp_height])
            grasp = np.array([xy[0], xy[1], grasp_z])
            aligned = np.linalg.norm(here[:2] - xy) < 0.004 and here[2] <= pregrasp[2] + 0.005
            start = here
            if not aligned:
                steps = max(10, math.ceil(np.linalg.norm(pregrasp - here) / self.approach_speed * cfg.fps))
                plan.move(here, pregrasp, 0.0, steps)
                start = pregrasp
            if abs(start[2] - grasp_z) > 5e-4:
                steps = max(6, math.ceil(abs(start[2] - grasp_z) / self.descend_speed * cfg.fps))
                plan.move(start, grasp, 0.0, steps)
            plan.ramp_gripper(grasp, command, probe, self.close_ticks)
        if plan.position:
            plan.hold(plan.position[-1], plan.gripper[-1], max(0, horizon - len(plan.position)))
        else:
            plan.hold(here, command, horizon)
        positions = np.stack(plan.position[:horizon])
        grippers = np.asarray(plan.gripper[:horizon])
        if self.action_noise:
            positions = positions + self.rng.normal(0.0, 0.0003, size=positions.shape)
            jitter = self.rng.normal(0.0, 0.002, size=grippers.shape)
            grippers = grippers + np.where(grippers > 0, jitter, 0.0)
        out = np.zeros((horizon, CONTAINER_DIM), dtype=np.float32)
        out[:, 0:3] = positions
        out[:, 3:9] = GRIPPER_DOWN_ROT6D
        out[:, 9] = np.clip(grippers, 0.0, 1.0)
        return out


def run_scripted_episode(seed: int, config: GraspConfig | None = None, use_touch: bool = True,
                         render: bool = False) -> dict[str, Any]:
    """One episode of the scripted expert (or, without touch, the vision-only baseline); its outcome."""
    env = GraspTask(seed, config, render=render)
    controller = ScriptedExpert(seed, env.config, use_touch=use_touch)
    while not env.done:
        for action in controller.plan(env):
            if env.done:
                break
            env.step(action)
    return env.outcome()


# the scripted references' names in reports and on progress bars, by use_touch
SCRIPTED_NAMES = {True: "scripted expert", False: "vision-only baseline"}


def evaluate_scripted(episodes: int, seed: int, config: GraspConfig | None = None,
                      use_touch: bool = True, progress: bool | None = None) -> dict[str, Any]:
    """Success rate of the scripted expert (``use_touch``) or the vision-only baseline over seeds
    ``seed .. seed + episodes - 1``. ``progress``: a bar on stderr (None: on a terminal only)."""
    from client.cli import progress as bar

    name = SCRIPTED_NAMES[use_touch]
    outcomes = [run_scripted_episode(seed + i, config, use_touch)
                for i in bar(range(episodes), name, progress, unit="ep")]
    successes = sum(o["success"] for o in outcomes)
    return {
        "controller": "scripted_expert" if use_touch else "vision_only",
        "episodes": outcomes,
        "successes": successes,
        "success_rate": successes / max(1, episodes),
        "crushed": sum(o["crushed"] for o in outcomes),
        "slipped": sum(o["ever_slipped"] for o in outcomes),
    }




def task_description(config: GraspConfig | None = None) -> Mapping[str, Any]:
    """The task's constants, as written next to generated datasets."""
    cfg = config or GraspConfig()
    return {"task": "compliant_grasp_and_lift", "prompt": DEFAULT_PROMPT, "robot": ROBOT_NAME,
            "cameras": list(CAMERAS), "tactile_views": list(TACTILE_VIEWS), "config": asdict(cfg),
            "expert": {"probe_range_m": list(ScriptedExpert.probe_range_m),
                       "target_force_n": ScriptedExpert.target_force,
                       "vision_compression_m": ScriptedExpert.vision_compression_m}}
