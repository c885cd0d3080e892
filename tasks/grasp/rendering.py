"""Images of the grasp scene (OpenCV/numpy): a base and a wrist camera, and the two gel pads'
tactile views (marker dots, a pressure-shaded contact blob, shear)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from tasks.grasp.scene import TACTILE_VIEWS, ContactReading, GraspConfig

_SUBPIXEL_BITS = 4
_SUBPIXEL = float(1 << _SUBPIXEL_BITS)
BALL_COLOUR = np.array([205.0, 92.0, 58.0])  # the same for every ball, whatever its stiffness
BALL_HIGHLIGHT = (238, 160, 128)
# A crushed ball stays dented (plastic): flattened across the closing axis, bulging along the other,
# darker where the skin folded, with a crease: what a camera sees of a crushed object.
CRUSHED_COLOUR = (150, 62, 40)
CRUSHED_CREASE = (90, 34, 22)
CRUSHED_FLATTEN = 0.72  # visible width / diameter across the closing axis at most
CRUSHED_BULGE = 1.12  # visible height / diameter
FINGER_COLOUR = (62, 64, 70)
PALM_COLOUR = (88, 90, 98)
ARM_COLOUR = (150, 152, 160)
TABLE_EXTENT = ((0.0, 0.9), (-0.45, 0.45))  # x range, y range of the table texture (m)
TABLE_RES = 0.002  # m per texture pixel
MARKER_REACH_PX = 30.0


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
class FrameGeometry:
    """The kinematic quantities one frame is drawn from (nothing about stiffness)."""

    ee: np.ndarray
    gap: float
    ball_centre: np.ndarray
    ball_radius: float
    squeeze: float  # visible width / diameter (1 when not squeezed)
    crushed: bool = False  # squeezed past the crush force once: drawn dented from then on


class Renderer:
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

    def _draw_ball(self, image: np.ndarray, camera: _Camera, scene: FrameGeometry) -> None:
        uv, depth = camera.project(scene.ball_centre[None])
        if depth[0] <= 0.01:
            return
        radius = camera.focal * scene.ball_radius / depth[0]
        # The squeezed axis is world y (the closing direction) as the camera sees it.
        side, _ = camera.project((scene.ball_centre + np.array([0.0, scene.ball_radius, 0.0]))[None])
        along = side[0] - uv[0]
        angle = math.degrees(math.atan2(along[1], along[0]))
        centre = _fixed(uv[0])
        if scene.crushed:
            axes = (radius * min(scene.squeeze, CRUSHED_FLATTEN), radius * CRUSHED_BULGE)
            cv2.ellipse(image, (int(centre[0]), int(centre[1])),
                        (int(axes[0] * _SUBPIXEL), int(axes[1] * _SUBPIXEL)), angle, 0, 360,
                        CRUSHED_COLOUR, -1, cv2.LINE_AA, _SUBPIXEL_BITS)
            # The crease runs along the bulge, across the closing axis.
            across = np.array([-math.sin(math.radians(angle)), math.cos(math.radians(angle))])
            ends = _fixed(uv[0][None] + np.outer([-0.8, 0.8], across) * axes[1])
            cv2.line(image, tuple(int(v) for v in ends[0]), tuple(int(v) for v in ends[1]), CRUSHED_CREASE,
                     max(1, int(radius * 0.18)), cv2.LINE_AA, _SUBPIXEL_BITS)
            return
        axes = (radius * scene.squeeze, radius)
        cv2.ellipse(image, (int(centre[0]), int(centre[1])),
                    (int(axes[0] * _SUBPIXEL), int(axes[1] * _SUBPIXEL)), angle, 0, 360,
                    tuple(int(c) for c in BALL_COLOUR), -1, cv2.LINE_AA, _SUBPIXEL_BITS)
        light = _fixed(uv[0] + np.array([-0.32, -0.34]) * radius)
        cv2.circle(image, (int(light[0]), int(light[1])), int(0.38 * radius * scene.squeeze * _SUBPIXEL),
                   BALL_HIGHLIGHT, -1, cv2.LINE_AA, _SUBPIXEL_BITS)

    def _draw_shadow(self, image: np.ndarray, camera: _Camera, scene: FrameGeometry) -> None:
        c = scene.ball_centre
        spread = scene.ball_radius * (1.0 + 0.8 * max(0.0, c[2] - scene.ball_radius))
        angles = np.linspace(0, 2 * np.pi, 20, endpoint=False)
        ring = np.stack([c[0] + 0.01 + spread * np.cos(angles),
                         c[1] + spread * scene.squeeze * np.sin(angles),
                         np.zeros_like(angles)], axis=1)
        uv, depth = camera.project(ring)
        if np.all(depth > 0.01):
            cv2.fillConvexPoly(image, _fixed(uv).reshape(-1, 1, 2), (92, 72, 55), cv2.LINE_AA, _SUBPIXEL_BITS)

    def _gripper_parts(self, scene: FrameGeometry
                       ) -> list[tuple[np.ndarray, np.ndarray, tuple[int, int, int]]]:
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

    def base_image(self, scene: FrameGeometry) -> np.ndarray:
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

    def wrist_image(self, scene: FrameGeometry) -> np.ndarray:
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
