"""Compliant grasp-and-lift: a procedural visuo-tactile task in which touch carries what vision lacks.

A single arm (canonical container slot 0, arm base frame, metres) approaches a ball lying on a table,
closes a parallel-jaw gripper with gel tactile pads on both fingers, and lifts. Balls differ in
diameter (seen by the cameras) and in stiffness (never seen: every ball has the same colour, shading
and size-for-size look, and a squeezed ball is drawn from the finger gap alone). A grasp succeeds only
inside a force window: below it the ball slips out at lift, above it the ball is crushed. The stiffness
range is wider than the window, so no closure chosen from vision works for every ball, while the
tactile images (a contact blob whose size and brightness depend on force and stiffness) tell the
squeeze that does.

Physics (deterministic given the seed; one step per 30 Hz tick)
    gap d = D_open * (1 - gripper); compression delta = w - d when the ball sits between the pads;
    normal force per finger F = k_eff * delta, k_eff = 1 / (1/k_ball + 1/k_gel) (ball and gel in series);
    contact radius on each pad a = sqrt(R * F / k_ball) (a sphere pressed by F/(2 k_ball) per side);
    Hertz pressure p(r) = p0 sqrt(1 - r^2/a^2), p0 = 3F / (2 pi a^2);
    at lift the ball sticks while the friction capacity 2 mu_s F covers m (g + a_lift), else it
    slides down under kinetic friction 2 mu_k F, leaves the pads and falls;
    F above the crush force damages the ball (latched).
Success at the end of an episode: the ball held (not slipping), its bottom >= ``lift_success_m`` above
the table, and never crushed.

Rendering (OpenCV/numpy): a third-person base camera and a wrist camera (224x224x3 uint8) and two
tactile views ``left_wrist_left``/``left_wrist_right`` at the sensor's native 240x320x3: a static gel
texture with marker dots and +/-1 sensor noise, identical (up to that noise) whenever nothing touches;
under contact a pressure-shaded blob, and marker dots displaced by shear when the ball pulls on the gel.

Controllers act in chunks of ``H`` = 50 ticks, as the served policy does under full-chunk execution:
``ScriptedExpert`` re-plans every ``H`` ticks from what it can observe (the ball's position and size,
with perception noise, and the gel's contact reading: force and contact radius, the quantities the
tactile image renders). ``ScriptedExpert(use_touch=False)`` is the vision-only baseline: the same
approach, then a fixed compression from the seen diameter. ``closed_loop_eval`` drives the task
through a running ``n0-serve``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from client.protocol import CAMERAS as WIRE_CAMERAS
from client.protocol import TACTILE_VIEWS as WIRE_TACTILE_VIEWS
from kinematics.layout import CONTAINER_DIM
from kinematics.relative import DEFAULT_CONVENTION, check_convention, to_absolute

CAMERAS = WIRE_CAMERAS[:2]  # base and the wrist of the one arm
TACTILE_VIEWS = WIRE_TACTILE_VIEWS[:2]  # +y finger ("left" seen from the robot), -y finger
DEFAULT_PROMPT = "pick up the object"
ROBOT_NAME = "grasp_sim_arm"
GRAVITY = 9.81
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


# --------------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------------

_SUBPIXEL_BITS = 4
_SUBPIXEL = float(1 << _SUBPIXEL_BITS)
BALL_COLOUR = np.array([205.0, 92.0, 58.0])  # the same for every ball, whatever its stiffness
BALL_HIGHLIGHT = (238, 160, 128)
FINGER_COLOUR = (62, 64, 70)
PALM_COLOUR = (88, 90, 98)
ARM_COLOUR = (150, 152, 160)
TABLE_EXTENT = ((0.0, 0.9), (-0.45, 0.45))  # x range, y range of the table texture (m)
TABLE_RES = 0.002  # m per texture pixel
MARKER_REACH_PX = 30.0
SLIP_DISTANCE_M = 0.003


class _Camera:
    """Pinhole camera looking from ``position`` at ``target`` (image x right, y down)."""

    def __init__(self, position: np.ndarray, target: np.ndarray, focal_px: float, size: tuple[int, int]):
        self.position = np.asarray(position, dtype=np.float64)
        forward = np.asarray(target, dtype=np.float64) - self.position
        forward /= np.linalg.norm(forward)
        up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
        right = np.cross(forward, up)
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        self.rotation = np.stack([right, down, forward])  # world -> camera
        self.focal = float(focal_px)
        self.height, self.width = size
        self.centre = np.array([self.width / 2.0, self.height / 2.0])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> (N, 2) pixel coordinates and (N,) depths."""
        cam = (np.asarray(points, dtype=np.float64) - self.position) @ self.rotation.T
        depth = cam[:, 2]
        uv = self.centre + self.focal * cam[:, :2] / np.maximum(depth, 1e-4)[:, None]
        return uv, depth


def _fixed(uv: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(uv) * _SUBPIXEL).astype(np.int32)


def _table_texture(seed: int) -> np.ndarray:
    """Top-down wood-like table texture over TABLE_EXTENT (rows along x, columns along y)."""
    rng = np.random.default_rng([seed, 7])
    rows = round((TABLE_EXTENT[0][1] - TABLE_EXTENT[0][0]) / TABLE_RES)
    cols = round((TABLE_EXTENT[1][1] - TABLE_EXTENT[1][0]) / TABLE_RES)
    noise = cv2.GaussianBlur(rng.normal(size=(rows, cols)).astype(np.float32), (0, 0), 6.0)
    noise /= np.abs(noise).max() + 1e-6
    y = np.arange(cols, dtype=np.float32)[None, :]
    grain = np.sin(y * 0.11 + 6.0 * noise) * 0.5 + 0.5
    tint = rng.uniform(0.9, 1.1)
    base = np.array([150.0, 118.0, 84.0]) * tint
    texture = base[None, None, :] * (0.92 + 0.08 * grain[..., None]) + 5.0 * noise[..., None]
    return np.clip(texture, 0, 255).astype(np.uint8)


def _box_corners(centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return centre + signs * half


def _fill_box(image: np.ndarray, camera: _Camera, centre: np.ndarray, half: np.ndarray, colour) -> None:
    uv, depth = camera.project(_box_corners(centre, half))
    if np.any(depth <= 0.01):
        return
    hull = cv2.convexHull(_fixed(uv).reshape(-1, 1, 2))
    cv2.fillConvexPoly(image, hull, colour, lineType=cv2.LINE_AA, shift=_SUBPIXEL_BITS)


@dataclass
class _Scene:
    """The kinematic quantities one frame is drawn from (nothing about stiffness)."""

    ee: np.ndarray
    gap: float
    ball_centre: np.ndarray
    ball_radius: float
    squeeze: float  # visible width / diameter (1 when not squeezed)


class _Renderer:
    """Camera and tactile images of the scene. Static parts are drawn once per episode."""

    def __init__(self, config: GraspConfig, texture_seed: int):
        self.config = config
        h, w = config.camera_size
        self.table = _table_texture(texture_seed)
        # Framed on the ball's placement area (it spans most of the image width), so a model at a
        # reduced input resolution still sees position to a few millimetres.
        self.base_camera = _Camera(np.array([0.95, -0.30, 0.40]), np.array([0.45, 0.0, 0.03]), 700.0, (h, w))
        self.base_background = self._draw_base_background()
        th, tw = config.tactile_size
        self.tactile_px_per_m = th / config.pad_length  # 8 px/mm along both pad axes
        rng = np.random.default_rng([texture_seed, 11])
        self.gel = {view: self._gel_texture(rng, th, tw) for view in TACTILE_VIEWS}
        self.markers_rest = self._marker_grid(th, tw)
        self.tactile_rest = {view: self._draw_markers(self.gel[view].copy(), self.markers_rest)
                             for view in TACTILE_VIEWS}
        # A small bank of sensor-noise frames, cycled through tick by tick: +/-1 on about 1% of the values
        # (denser noise would make the losslessly stored tactile video several times larger).
        flips = rng.random(size=(7, th, tw, 3))
        self.noise = np.where(flips < 0.005, -1, np.where(flips > 0.995, 1, 0)).astype(np.int16)

    # -- cameras -------------------------------------------------------------------------------------

    def _table_homography(self, camera: _Camera, x_range, y_range) -> np.ndarray:
        (x0, x1), (y0, y1) = x_range, y_range
        corners = np.array([[x0, y0, 0.0], [x0, y1, 0.0], [x1, y1, 0.0], [x1, y0, 0.0]])
        uv, _ = camera.project(corners)
        tx0, ty0 = TABLE_EXTENT[0][0], TABLE_EXTENT[1][0]
        tex = np.array([[(y - ty0) / TABLE_RES, (x - tx0) / TABLE_RES] for x, y, _ in corners],
                       dtype=np.float32)
        return cv2.getPerspectiveTransform(tex, uv.astype(np.float32))

    def _draw_base_background(self) -> np.ndarray:
        h, w = self.config.camera_size
        camera = self.base_camera
        image = np.empty((h, w, 3), dtype=np.uint8)
        image[:] = np.linspace(196, 170, h, dtype=np.float32)[:, None, None].astype(np.uint8)  # wall
        homography = self._table_homography(camera, TABLE_EXTENT[0], TABLE_EXTENT[1])
        table = cv2.warpPerspective(self.table, homography, (w, h), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.full(self.table.shape[:2], 255, np.uint8), homography, (w, h))
        image[mask > 127] = table[mask > 127]
        _fill_box(image, camera, np.array([0.0, 0.0, 0.06]), np.array([0.07, 0.07, 0.06]), (70, 72, 80))
        return image

    def _draw_ball(self, image: np.ndarray, camera: _Camera, scene: _Scene) -> None:
        uv, depth = camera.project(scene.ball_centre[None])
        if depth[0] <= 0.01:
            return
        radius = camera.focal * scene.ball_radius / depth[0]
        # The squeezed axis is world y (the closing direction) as the camera sees it.
        side, _ = camera.project((scene.ball_centre + np.array([0.0, scene.ball_radius, 0.0]))[None])
        along = side[0] - uv[0]
        angle = math.degrees(math.atan2(along[1], along[0]))
        axes = (radius * scene.squeeze, radius)
        centre = _fixed(uv[0])
        cv2.ellipse(image, (int(centre[0]), int(centre[1])),
                    (int(axes[0] * _SUBPIXEL), int(axes[1] * _SUBPIXEL)), angle, 0, 360,
                    tuple(int(c) for c in BALL_COLOUR), -1, cv2.LINE_AA, _SUBPIXEL_BITS)
        light = _fixed(uv[0] + np.array([-0.32, -0.34]) * radius)
        cv2.circle(image, (int(light[0]), int(light[1])), int(0.38 * radius * scene.squeeze * _SUBPIXEL),
                   BALL_HIGHLIGHT, -1, cv2.LINE_AA, _SUBPIXEL_BITS)

    def _draw_shadow(self, image: np.ndarray, camera: _Camera, scene: _Scene) -> None:
        c = scene.ball_centre
        spread = scene.ball_radius * (1.0 + 0.8 * max(0.0, c[2] - scene.ball_radius))
        angles = np.linspace(0, 2 * np.pi, 20, endpoint=False)
        ring = np.stack([c[0] + 0.01 + spread * np.cos(angles),
                         c[1] + spread * scene.squeeze * np.sin(angles),
                         np.zeros_like(angles)], axis=1)
        uv, depth = camera.project(ring)
        if np.all(depth > 0.01):
            cv2.fillConvexPoly(image, _fixed(uv).reshape(-1, 1, 2), (92, 72, 55), cv2.LINE_AA, _SUBPIXEL_BITS)

    def _gripper_parts(self, scene: _Scene) -> list[tuple[np.ndarray, np.ndarray, tuple[int, int, int]]]:
        cfg = self.config
        ee = scene.ee
        parts = []
        for sign in (1.0, -1.0):
            offset = sign * (scene.gap / 2 + cfg.finger_thickness / 2)
            centre = ee + np.array([0.0, offset, cfg.finger_length / 2])
            half = np.array([cfg.pad_width / 2, cfg.finger_thickness / 2, cfg.finger_length / 2])
            parts.append((centre, half, FINGER_COLOUR))
        palm_half = np.array([0.028, cfg.gripper_open_gap / 2 + cfg.finger_thickness, 0.012])
        parts.append((ee + np.array([0.0, 0.0, cfg.finger_length + 0.012]), palm_half, PALM_COLOUR))
        return parts

    def base_image(self, scene: _Scene) -> np.ndarray:
        camera = self.base_camera
        image = self.base_background.copy()
        self._draw_shadow(image, camera, scene)
        ee = scene.ee
        wrist = ee + np.array([0.0, 0.0, 0.12])
        shoulder = np.array([0.0, 0.0, 0.30])
        elbow = (shoulder + wrist) / 2 + np.array([-0.05, 0.0, 0.14])
        joints, depth = camera.project(np.stack([np.array([0.0, 0.0, 0.1]), shoulder, elbow, wrist]))
        items: list[tuple[float, Any]] = []
        if np.all(depth > 0.01):
            pts = _fixed(joints)
            for i in range(3):
                seg_depth = float(depth[i:i + 2].mean())
                thickness = max(2, int(camera.focal * 0.045 / seg_depth))
                items.append((seg_depth + 0.2, ("line", pts[i], pts[i + 1], thickness)))
        for centre, half, colour in self._gripper_parts(scene):
            items.append((float(camera.project(centre[None])[1][0]), ("box", centre, half, colour)))
        items.append((float(camera.project(scene.ball_centre[None])[1][0]), ("ball",)))
        for _, item in sorted(items, key=lambda it: -it[0]):  # far to near
            if item[0] == "line":
                cv2.line(image, tuple(int(v) for v in item[1]), tuple(int(v) for v in item[2]), ARM_COLOUR,
                         item[3], cv2.LINE_AA, _SUBPIXEL_BITS)
            elif item[0] == "box":
                _fill_box(image, camera, item[1], item[2], item[3])
            else:
                self._draw_ball(image, camera, scene)
        return image

    def wrist_image(self, scene: _Scene) -> np.ndarray:
        h, w = self.config.camera_size
        ee = scene.ee
        camera = _Camera(ee + np.array([-0.07, 0.0, 0.11]), ee + np.array([0.02, 0.0, 0.0]), 150.0, (h, w))
        x_range = (max(TABLE_EXTENT[0][0], ee[0] - 0.03), min(TABLE_EXTENT[0][1], ee[0] + 0.45))
        homography = self._table_homography(camera, x_range, TABLE_EXTENT[1])
        image = cv2.warpPerspective(self.table, homography, (w, h), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=(60, 60, 66))
        self._draw_shadow(image, camera, scene)
        items: list[tuple[float, Any]] = [(float(camera.project(scene.ball_centre[None])[1][0]), None)]
        for centre, half, colour in self._gripper_parts(scene)[:2]:  # the palm is behind the camera's view
            items.append((float(camera.project(centre[None])[1][0]), (centre, half, colour)))
        for _, item in sorted(items, key=lambda it: -it[0]):
            if item is None:
                self._draw_ball(image, camera, scene)
            else:
                _fill_box(image, camera, *item)
        return image

    # -- tactile -------------------------------------------------------------------------------------

    @staticmethod
    def _gel_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        """GelSight-like background: LED colour ramps plus a faint smooth mottling."""
        rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
        cols = np.linspace(0.0, 1.0, w, dtype=np.float32)[None, :]
        mottle = cv2.GaussianBlur(rng.normal(size=(h, w, 3)).astype(np.float32), (0, 0), 9.0)
        mottle *= 6.0 / (np.abs(mottle).max() + 1e-6)
        gel = np.empty((h, w, 3), dtype=np.float32)
        gel[..., 0] = 95 + 55 * cols + 0 * rows
        gel[..., 1] = 90 + 50 * rows + 0 * cols
        gel[..., 2] = 130 - 25 * cols + 15 * rows
        return np.clip(gel + mottle, 20, 235).astype(np.uint8)

    @staticmethod
    def _marker_grid(h: int, w: int) -> np.ndarray:
        rows = np.arange(15.0, h, 30.0)
        cols = np.arange(16.0, w, 32.0)
        return np.stack(np.meshgrid(rows, cols, indexing="ij"), axis=-1).reshape(-1, 2)  # (N, 2) row, col

    @staticmethod
    def _draw_markers(image: np.ndarray, markers: np.ndarray) -> np.ndarray:
        for row, col in _fixed(markers):
            cv2.circle(image, (int(col), int(row)), int(3.5 * _SUBPIXEL), (34, 34, 40), -1, cv2.LINE_AA,
                       _SUBPIXEL_BITS)
        return image

    def tactile_image(self, view: str, reading: ContactReading, tick: int) -> np.ndarray:
        cfg = self.config
        th, tw = cfg.tactile_size
        k = self.tactile_px_per_m
        if not reading.in_contact:
            frame = self.tactile_rest[view].astype(np.int16)
        else:
            canvas = self.gel[view].astype(np.float32)
            mirror = 1.0 if view == TACTILE_VIEWS[0] else -1.0  # the pads face each other
            centre_row = th - 1 - reading.center_z * k
            centre_col = tw / 2 + mirror * reading.center_x * k
            a_px = max(reading.radius * k, 1.0)
            p0 = 3.0 * reading.force / (2.0 * math.pi * max(reading.radius, 1e-4) ** 2)  # Pa
            r0, r1 = max(0, int(centre_row - a_px - 2)), min(th, int(centre_row + a_px + 3))
            c0, c1 = max(0, int(centre_col - a_px - 2)), min(tw, int(centre_col + a_px + 3))
            if r1 > r0 and c1 > c0:
                rr = np.arange(r0, r1, dtype=np.float32)[:, None] - centre_row
                cc = np.arange(c0, c1, dtype=np.float32)[None, :] - centre_col
                inside = np.clip(1.0 - (rr**2 + cc**2) / a_px**2, 0.0, None)
                pressure = p0 * np.sqrt(inside)
                depth = 150.0 * pressure / (pressure + 4_000.0)  # gel indentation, saturating
                depth = cv2.GaussianBlur(depth, (0, 0), 1.5)
                grad_r, grad_c = np.gradient(depth)
                shade = (depth[..., None] * np.array([0.55, 0.62, 0.78], dtype=np.float32)
                         + grad_c[..., None] * np.array([2.2, -0.6, -0.6], dtype=np.float32)
                         + grad_r[..., None] * np.array([-0.6, 2.2, -0.6], dtype=np.float32))
                canvas[r0:r1, c0:c1] += shade
            canvas = np.clip(canvas, 0, 255).astype(np.uint8)
            # Markers move with the gel surface, dragged by the shear near the contact patch.
            shear_px = float(np.clip(6.0 * reading.shear, -14.0, 14.0))
            markers = self.markers_rest
            if shear_px != 0.0:
                distance = np.hypot(markers[:, 0] - centre_row, markers[:, 1] - centre_col)
                # Compact support: the gel does not move farther than MARKER_REACH_PX beyond the patch.
                weight = np.clip(1.0 - distance / (a_px + MARKER_REACH_PX), 0.0, 1.0) ** 2
                markers = markers + np.stack([shear_px * weight, np.zeros_like(weight)], axis=1)
            frame = self._draw_markers(canvas, markers).astype(np.int16)
        frame += self.noise[(tick + 3 * TACTILE_VIEWS.index(view)) % len(self.noise)]
        return np.clip(frame, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------------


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
        self._renderer = _Renderer(self.config, self.params.texture_seed) if render else None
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
        self.peak_force = 0.0
        self.max_lift = 0.0
        return self.observation()

    @property
    def done(self) -> bool:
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

    def _scene(self) -> _Scene:
        squeeze = min(1.0, self.gap / (2 * self.radius)) if self.holding else 1.0
        return _Scene(self.ee.copy(), self.gap, self.ball_centre, self.radius, squeeze)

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


# --------------------------------------------------------------------------------------------------
# Scripted controllers
# --------------------------------------------------------------------------------------------------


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


def evaluate_scripted(episodes: int, seed: int, config: GraspConfig | None = None,
                      use_touch: bool = True, progress: bool | None = None) -> dict[str, Any]:
    """Success rate of the scripted expert (``use_touch``) or the vision-only baseline over seeds
    ``seed .. seed + episodes - 1``. ``progress``: a bar on stderr (None: on a terminal only)."""
    from client.cli import progress as bar

    name = "scripted expert" if use_touch else "vision-only baseline"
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


# --------------------------------------------------------------------------------------------------
# Closed-loop evaluation through a running server
# --------------------------------------------------------------------------------------------------


class ServedPolicy:
    """A policy behind ``n0-serve``, as the grasp task drives it through an ``N0Client``.

    From the server's ``info``: its action convention and horizon, and which of the task's cameras
    and tactile views it takes. ``plan(obs)`` sends one observation and returns the chunk as the
    task's ABSOLUTE commands (H, 32) (mapped through the state sent; slot 1 and padding zeroed), with
    the raw ``PredictResult``.
    """

    def __init__(self, client: Any, prompt: str = DEFAULT_PROMPT):
        self.client = client
        self.prompt = prompt
        self.info = client.info()
        self.convention = check_convention(str(self.info.get("action_convention", DEFAULT_CONVENTION)))
        self.cameras = [c for c in CAMERAS if c in self.info.get("cameras", CAMERAS)]
        if not self.cameras:
            raise ValueError(f"server cameras {self.info.get('cameras')}: none of the task's cameras "
                             f"{list(CAMERAS)}")
        self.views = [v for v in TACTILE_VIEWS if v in self.info.get("tactile_views", ())]
        self.horizon = int(self.info["action_horizon"])

    @property
    def has_touch(self) -> bool:
        return bool(self.info.get("tactile")) and bool(self.views)

    def reset(self) -> None:
        """A new episode: the session's next predict takes its tactile baseline."""
        self.client.reset(prompt=self.prompt, tactile_views=self.views or None)

    def plan(self, obs: Mapping[str, Any], **predict: Any) -> tuple[np.ndarray, Any]:
        result = self.client.predict({c: obs["images"][c] for c in self.cameras},
                                     {v: obs["tactile"][v] for v in self.views}, obs["state"], **predict)
        chunk = to_absolute(result.actions, obs["state"], self.convention, num_arms=1).astype(np.float32)
        chunk[:, 10:] = 0.0  # single arm: slot 1 and padding carry nothing
        return chunk, result


def closed_loop_eval(server_address: str, episodes: int, seed: int, *, config: GraspConfig | None = None,
                     prompt: str = DEFAULT_PROMPT, robot: str | None = None,
                     timeout_s: float = 30.0, probe: bool = True,
                     progress: bool | None = None) -> dict[str, Any]:
    """Drive ``episodes`` episodes (seeds ``seed ..``) through the policy served at ``server_address``.

    Per episode: reset the env and the server session; at every chunk boundary send the observation,
    map the returned chunk to absolute poses with the server's ``action_convention`` (from ``info``)
    relative to the state sent, and execute every one of its ``action_horizon`` steps before asking
    again (full-chunk execution, enforced by ``client.executor.ChunkExecutor``). ``robot`` names the
    norm-stat schema sent with reset and predict (None: the server's default).

    ``probe`` (for a model with a tactile pathway): every predict also asks for the touch-removed
    counterfactual, and the report splits its latent and action divergences by whether the pads
    were in contact when the observation was taken (``probe`` in the result).

    ``progress``: a bar on stderr (None: on a terminal only).
    """
    from client.cli import progress as bar
    from client.executor import ChunkExecutor
    from client.n0_client import N0Client

    if episodes < 1:
        raise ValueError(f"episodes: expected at least 1, got {episodes}")
    cfg = config or GraspConfig()
    outcomes = []
    call_ms: list[float] = []
    started = time.perf_counter()
    with N0Client(server_address, timeout_s=timeout_s, robot=robot) as client:
        policy = ServedPolicy(client, prompt)
        probing = probe and policy.has_touch
        divergences: dict[str, dict[str, list[float]]] = {
            where: {"latent": [], "action": []} for where in ("contact", "free")}
        for episode in bar(range(episodes), f"closed loop ({policy.info.get('model')})", progress, unit="ep"):
            env = GraspTask(seed + episode, cfg)
            obs = env.reset()
            policy.reset()
            executor: ChunkExecutor[np.ndarray] = ChunkExecutor(policy.horizon)
            predicts = 0
            while not env.done:
                if executor.needs_chunk:
                    chunk, result = policy.plan(obs, probe=probing)
                    predicts += 1
                    if probing and result.probe is not None:
                        where = divergences["contact" if env.holding else "free"]
                        where["latent"].append(float(result.probe["latent_divergence"]))
                        where["action"].append(float(np.mean(result.probe["action_divergence"])))
                    call_ms.append(float(result.timing.get("call_ms", 0.0)))
                    executor.load(list(chunk))
                obs = env.step(executor.next_step())
            executor.abort()  # the episode ended inside a chunk: its tail is dropped on purpose
            outcome = env.outcome()
            outcome.update(predicts=predicts, chunks_completed=executor.chunks_completed)
            outcomes.append(outcome)
    successes = sum(o["success"] for o in outcomes)
    return {
        "server": server_address,
        "model": policy.info.get("model"),
        "action_convention": policy.convention,
        "action_horizon": policy.horizon,
        "cameras": policy.cameras,
        "tactile_views": policy.views,
        "episodes": outcomes,
        "successes": successes,
        "success_rate": successes / episodes,
        "predicts": sum(o["predicts"] for o in outcomes),
        "mean_call_ms": float(np.mean(call_ms)) if call_ms else 0.0,
        "probe": {where: {"predicts": len(d["latent"]),
                          "latent_divergence_mean": float(np.mean(d["latent"])) if d["latent"] else None,
                          "action_divergence_mean": float(np.mean(d["action"])) if d["action"] else None}
                  for where, d in divergences.items()} if probing else None,
        "wall_s": time.perf_counter() - started,
        "config": {k: v for k, v in asdict(cfg).items() if k in ("fps", "episode_ticks", "chunk_horizon")},
    }


def squeeze_eval(server_address: str, episodes: int, seed: int, *, config: GraspConfig | None = None,
                 prompt: str = DEFAULT_PROMPT, timeout_s: float = 30.0,
                 progress: bool | None = None) -> dict[str, Any]:
    """The squeeze a served policy picks where the expert's probe leaves the gripper, without the
    errors of its own approach: the scripted expert drives each scene (seeds ``seed ..``), whole
    chunks at a time, to the first chunk boundary with the pads holding the ball; the policy, whose
    session saw the episode's first frame (its tactile baseline), then plans one chunk from there
    (fixed noise per seed). Per scene: the force the chunk's firmest gripper command would give on
    this ball (``GraspTask.squeeze_force``), the same for the expert's own next plan, and whether the
    policy's lies in the slip..crush window. ``progress``: a bar on stderr (None: on a terminal only)."""
    from client.cli import progress as bar
    from client.n0_client import N0Client

    if episodes < 1:
        raise ValueError(f"episodes: expected at least 1, got {episodes}")
    cfg = config or GraspConfig()
    window = (cfg.hold_force, cfg.crush_force)
    scenes = []
    with N0Client(server_address, timeout_s=timeout_s) as client:
        policy = ServedPolicy(client, prompt)
        shape = (policy.horizon, int(policy.info["action_dim"]))
        for episode in bar(range(episodes), "squeeze at the probe", progress, unit="ep"):
            env, expert = GraspTask(seed + episode, cfg), ScriptedExpert(seed + episode, cfg)
            obs = env.reset()
            policy.reset()
            noise = np.random.default_rng(seed + episode).standard_normal(shape).astype(np.float32)
            policy.plan(obs, noise=noise)  # the first frame: the session's tactile baseline, taken untouched
            while not env.holding and not env.done:  # whole chunks: it asks where it would be asked
                for action in expert.plan(env):
                    if env.done:
                        break
                    obs = env.step(action)
            if not env.holding:
                raise RuntimeError(f"seed {seed + episode}: the scripted expert never held the ball")
            policy_g = float(np.max(policy.plan(obs, noise=noise)[0][:, 9]))
            expert_g = float(np.max(expert.plan(env)[:, 9]))
            force = env.squeeze_force(policy_g)
            scenes.append({"seed": seed + episode, "stiffness_n_per_m": env.params.stiffness,
                           "width_m": 2 * env.radius, "probe_force_n": env.force,
                           "gripper": policy_g, "expert_gripper": expert_g,
                           "force_n": force, "expert_force_n": env.squeeze_force(expert_g),
                           "in_window": window[0] <= force <= window[1]})
    return {"server": server_address, "model": policy.info.get("model"), "window_n": list(window),
            "episodes": scenes, "in_window": sum(s["in_window"] for s in scenes),
            "expert_in_window": sum(window[0] <= s["expert_force_n"] <= window[1] for s in scenes),
            "median_gripper_error": float(np.median([abs(s["gripper"] - s["expert_gripper"])
                                                     for s in scenes]))}


def task_description(config: GraspConfig | None = None) -> Mapping[str, Any]:
    """The task's constants, as written next to generated datasets."""
    cfg = config or GraspConfig()
    return {"task": "compliant_grasp_and_lift", "prompt": DEFAULT_PROMPT, "robot": ROBOT_NAME,
            "cameras": list(CAMERAS), "tactile_views": list(TACTILE_VIEWS), "config": asdict(cfg),
            "expert": {"probe_range_m": list(ScriptedExpert.probe_range_m),
                       "target_force_n": ScriptedExpert.target_force,
                       "vision_compression_m": ScriptedExpert.vision_compression_m}}
