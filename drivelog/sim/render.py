"""Camera images of the synthetic town: ground, kerbs, lane markings, buildings, the lead car.

A flat-ground ray caster: every pixel's ray is fixed in the car's frame, so each frame only
rotates the ground hits into the world, classifies them, and casts one horizontal ray per image
column to the building faces. It also gives each pixel's class and depth (for segmentation and
depth targets).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from drivelog.sim import world as w
from drivelog.sim.world import StreetGrid

FloatArray = NDArray[np.float64]

MAX_RANGE_M = 150.0
#: BGR colours of the surface classes (OpenCV order).
PALETTE = np.array(
    [
        [230, 205, 160],  # sky (replaced by a gradient)
        [88, 88, 92],  # road
        [225, 225, 225],  # marking
        [170, 170, 175],  # kerb
        [140, 150, 160],  # sidewalk
        [60, 120, 70],  # terrain
        [110, 120, 150],  # building (tinted per block)
        [40, 40, 150],  # vehicle
    ],
    dtype=np.float64,
)


@dataclass(frozen=True)
class Camera:
    """A camera on the car: yaw left of straight ahead, field of view, mounting."""

    name: str
    yaw_deg: float
    hfov_deg: float = 90.0
    height_m: float = 1.4
    pitch_deg: float = 4.0  # down
    forward_m: float = 1.5  # ahead of the car's reference point (the rear axle)


RIG = (Camera("front", 0.0), Camera("left", 55.0), Camera("right", -55.0))


@dataclass(frozen=True)
class Frame:
    """One rendered view: BGR image, class per pixel, depth (m) per pixel, and at the render
    size which of the vehicle pixels show the pace car (the others are parked: they do not
    move)."""

    bgr: NDArray[np.uint8]
    segmentation: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    lead: NDArray[np.bool_] | None = None


class CameraRenderer:
    """Renders one camera of the rig at a fixed size."""

    def __init__(self, grid: StreetGrid, camera: Camera, width: int, height: int) -> None:
        self.grid, self.camera, self.width, self.height = grid, camera, width, height
        f = (width / 2) / np.tan(np.radians(camera.hfov_deg) / 2)
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        xc, yc = (u - width / 2) / f, (v - height / 2) / f
        pitch, yaw = np.radians(camera.pitch_deg), np.radians(camera.yaw_deg)
        fwd = np.cos(pitch) - yc * np.sin(pitch)
        up = -np.sin(pitch) - yc * np.cos(pitch)
        left = -xc
        fwd, left = fwd * np.cos(yaw) - left * np.sin(yaw), fwd * np.sin(yaw) + left * np.cos(yaw)
        horizontal = np.hypot(fwd, left)
        self.azimuth = np.arctan2(left, fwd)  # in the car's frame
        self.elevation = up / horizontal  # tangent of the ray's elevation
        with np.errstate(divide="ignore"):
            ground = np.where(up < 0, camera.height_m / -self.elevation, np.inf)
        self.ground_m = np.where(ground < MAX_RANGE_M, ground, np.inf)
        self.is_ground = np.isfinite(self.ground_m)
        self.ground_fwd = (self.ground_m * np.cos(self.azimuth))[self.is_ground]
        self.ground_left = (self.ground_m * np.sin(self.azimuth))[self.is_ground]
        self.column_azimuth = self.azimuth[height // 2]
        self.slant = np.sqrt(1 + self.elevation**2)
        sky_t = np.clip(np.arange(height)[:, None] / (height / 2), 0, 1)
        self.sky = (1 - sky_t) * np.array([235, 195, 140]) + sky_t * np.array([250, 232, 215])
        self.sky_image = np.broadcast_to(self.sky[:, None, :], (height, width, 3))
        self.focal = f
        self.pitch, self.yaw = pitch, yaw
        rng = np.random.default_rng(grid.seed + 1)
        tile = cv2.GaussianBlur(rng.normal(size=(128, 128)), (0, 0), 1.2)
        self.texture = tile / np.abs(tile).max()

    def _position(self, x: float, y: float, yaw: float) -> tuple[float, float]:
        c = self.camera
        return x + c.forward_m * np.cos(yaw), y + c.forward_m * np.sin(yaw)

    def render(
        self,
        x: float,
        y: float,
        yaw: float,
        lead: tuple[float, float, float] | None = None,
        brightness: float = 1.0,
        parked: Sequence[tuple[float, float, float]] = (),
    ) -> Frame:
        """The view from the car at (x, y, yaw), with the lead car's rear at `lead` if given,
        and parked cars with their rears at `parked`."""
        px, py = self._position(x, y, yaw)
        cy, sy = np.cos(yaw), np.sin(yaw)
        gx = px + self.ground_fwd * cy - self.ground_left * sy
        gy = py + self.ground_fwd * sy + self.ground_left * cy
        cls = np.full((self.height, self.width), w.SKY, dtype=np.int64)
        cls[self.is_ground] = self.grid.classify_ground(gx, gy)
        depth = np.where(self.is_ground, self.ground_m, np.inf)
        shade = np.zeros((self.height, self.width))
        tex = self.texture[
            (np.floor(gx / 0.2).astype(np.int64) & 127), (np.floor(gy / 0.2).astype(np.int64) & 127)
        ]
        shade[self.is_ground] = tex * 14.0
        # Buildings: one horizontal ray per column, then the rows its face covers.
        wall_m, bi, bj, face = self.grid.cast_to_buildings(
            px, py, yaw + self.column_azimuth, MAX_RANGE_M
        )
        finite_wall = np.where(np.isfinite(wall_m), wall_m, MAX_RANGE_M)
        height_m = self.camera.height_m + self.elevation * finite_wall[None, :]
        tall = self.grid.building_height(bi, bj)[None, :]
        wall = (wall_m[None, :] < depth) & (height_m >= 0) & (height_m <= tall)
        cls[wall] = w.BUILDING
        depth = np.where(wall, np.broadcast_to(wall_m, depth.shape), depth)
        storey = np.mod(height_m, 3.2)
        windows = (np.mod(face, 3.5)[None, :] < 1.8) & (storey > 1.0) & (storey < 2.2)
        windows &= height_m > 2.0
        tint = self.grid.building_tint(bi, bj)[None, :]
        shade = np.where(wall, np.where(windows, -55.0, 0.0), shade)
        image = PALETTE[cls] + shade[..., None]
        # Facade colour per block: shift the blue and red channels in opposite directions.
        image[..., 0] += np.where(wall, (tint - 0.5) * 70.0, 0.0)
        image[..., 2] -= np.where(wall, (tint - 0.5) * 50.0, 0.0)
        np.copyto(image, self.sky_image, where=(cls == w.SKY)[..., None])
        for pose in parked:
            self._draw_car(image, cls, depth, px, py, yaw, pose)
        shown = (
            self._draw_car(image, cls, depth, px, py, yaw, lead)
            if lead is not None
            else np.zeros(cls.shape, dtype=bool)
        )
        np.multiply(image, brightness, out=image)
        bgr = np.clip(image, 0, 255, out=image).astype(np.uint8)
        depth_m = np.where(np.isfinite(depth), depth * self.slant, MAX_RANGE_M).astype(np.float32)
        return Frame(bgr, cls.astype(np.uint8), np.minimum(depth_m, MAX_RANGE_M), shown)

    def true_flow(
        self,
        frame: Frame,
        pose: tuple[float, float, float],
        next_pose: tuple[float, float, float],
        lead: tuple[float, float, float] | None,
        next_lead: tuple[float, float, float] | None,
    ) -> NDArray[np.float32]:
        """The exact optical flow (2, H, W) pixels from `frame` (rendered by this renderer at
        the car's `pose`, x, y, yaw) to the view at `next_pose`: each pixel's point, from its
        depth, moved with the pace car where it shows the pace car, projected into both views.

        NaN where the point leaves the front of the camera, or shows a pace car that is gone.
        The sky is at infinity (it moves with the car's rotation only); the pace car's pixels
        are at its rear face's distance, as the renderer draws them.
        """
        px, py = self._position(*pose)
        horizontal = frame.depth_m / self.slant
        horizontal = np.where(frame.segmentation == w.SKY, 1e6, horizontal)
        azimuth = pose[2] + self.azimuth
        points = np.stack(
            [
                px + horizontal * np.cos(azimuth),
                py + horizontal * np.sin(azimuth),
                self.camera.height_m + self.elevation * horizontal,
            ],
            axis=-1,
        ).reshape(-1, 3)
        moved = points.copy()
        shown = frame.lead if frame.lead is not None else frame.segmentation == w.VEHICLE
        vehicle = shown.reshape(-1)
        if lead is not None and next_lead is not None:
            (lx, ly, lyaw), (nx, ny, nyaw) = lead, next_lead
            turn = nyaw - lyaw
            dx, dy = points[vehicle, 0] - lx, points[vehicle, 1] - ly
            moved[vehicle, 0] = nx + dx * np.cos(turn) - dy * np.sin(turn)
            moved[vehicle, 1] = ny + dx * np.sin(turn) + dy * np.cos(turn)
        uv, _ = self._project(points, px, py, pose[2])
        nx_, ny_ = self._position(*next_pose)
        next_uv, ahead = self._project(moved, nx_, ny_, next_pose[2])
        flow = (next_uv - uv).astype(np.float32)
        gone = (ahead < 0.5) | (vehicle & (lead is None or next_lead is None))
        flow[gone] = np.nan
        return np.ascontiguousarray(flow.T.reshape(2, self.height, self.width))

    def _project(
        self, points: FloatArray, px: float, py: float, yaw: float
    ) -> tuple[FloatArray, FloatArray]:
        """Pixel coordinates (n, 2) and forward distance (n,) of world points (n, 3)."""
        dx, dy = points[:, 0] - px, points[:, 1] - py
        a = yaw + self.yaw
        fwd = dx * np.cos(a) + dy * np.sin(a)
        left = -dx * np.sin(a) + dy * np.cos(a)
        up = points[:, 2] - self.camera.height_m
        zc = fwd * np.cos(self.pitch) - up * np.sin(self.pitch)
        yc = -(fwd * np.sin(self.pitch) + up * np.cos(self.pitch))
        zc_safe = np.maximum(zc, 1e-3)
        uv = np.stack(
            [
                self.width / 2 - left / zc_safe * self.focal,
                self.height / 2 + yc / zc_safe * self.focal,
            ],
            axis=1,
        )
        return uv, zc

    def _draw_car(
        self,
        image: FloatArray,
        cls: NDArray[np.int64],
        depth: FloatArray,
        px: float,
        py: float,
        yaw: float,
        rear: tuple[float, float, float],
    ) -> NDArray[np.bool_]:
        """A car with its rear centre at `rear` (x, y, heading); returns the pixels it shows."""
        lx, ly, lyaw = rear
        fwd = np.array([np.cos(lyaw), np.sin(lyaw)])
        side = np.array([-fwd[1], fwd[0]]) * 0.9
        corners = []
        for along in (0.0, 4.5):
            for lateral in (-1, 1):
                for z in (0.25, 1.5):
                    base = np.array([lx, ly]) + fwd * along + side * lateral
                    corners.append([base[0], base[1], z])
        uv, forward = self._project(np.array(corners), px, py, yaw)
        distance = float(np.hypot(lx - px, ly - py))
        if (forward < 1.0).any() or distance > MAX_RANGE_M:
            return np.zeros(cls.shape, dtype=bool)
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        mask = np.zeros(cls.shape, dtype=np.uint8)
        cv2.fillConvexPoly(mask, hull, 1)
        body: NDArray[np.bool_] = (mask == 1) & (depth > distance)
        cls[body] = w.VEHICLE
        depth[body] = distance
        image[body] = PALETTE[w.VEHICLE]
        # Rear face darker, with two tail lights near its top corners.
        rear_face = cv2.convexHull(np.round(uv[:4]).astype(np.int32))
        rear_mask = np.zeros(cls.shape, dtype=np.uint8)
        cv2.fillConvexPoly(rear_mask, rear_face, 1)
        image[(rear_mask == 1) & body] = (25, 25, 110)
        for light_offset in (-0.7, 0.7):
            centre = np.array([lx, ly]) + side / 0.9 * light_offset
            light, _ = self._project(np.array([[centre[0], centre[1], 1.0]]), px, py, yaw)
            radius = max(round(0.15 * self.focal / max(distance, 1.0)), 1)
            spot = np.zeros(cls.shape, dtype=np.uint8)
            cv2.circle(spot, tuple(int(c) for c in np.round(light[0])), radius, 1, -1)
            image[(spot == 1) & body] = (30, 30, 255)
        return body


def daylight(seed: int) -> float:
    """The brightness of a seed's drive, by the hour it starts: dimmer early and late."""
    hour = 7 + seed % 12
    return float(0.75 + 0.25 * np.sin(np.pi * (hour - 6) / 13))


def render_size(width: int, height: int, limit: int = 480) -> tuple[int, int]:
    """The size to ray-cast at: the target, or a proportional size no wider than `limit`.

    Larger targets are upscaled from it: the town has no detail finer than that anyway.
    """
    if width <= limit:
        return width, height
    return limit, max(round(height * limit / width), 1)


def flow_to_size(flow: NDArray[np.float32], width: int, height: int) -> NDArray[np.float32]:
    """A (2, H, W) flow at another size: nearest neighbour (a vector is never blended with
    its neighbour's, nor with NaN), its vectors scaled to the new pixels."""
    h, w_ = flow.shape[1:]
    if (w_, h) == (width, height):
        return flow
    resized = [cv2.resize(c, (width, height), interpolation=cv2.INTER_NEAREST) for c in flow]
    return np.stack([resized[0] * (width / w_), resized[1] * (height / h)]).astype(np.float32)


def to_size(frame: Frame, width: int, height: int) -> Frame:
    """Resize a rendered frame to the output size (images smoothly, labels and depth nearest)."""
    if frame.bgr.shape[1] == width and frame.bgr.shape[0] == height:
        return frame
    size = (width, height)
    return Frame(
        np.asarray(cv2.resize(frame.bgr, size, interpolation=cv2.INTER_LINEAR), dtype=np.uint8),
        np.asarray(
            cv2.resize(frame.segmentation, size, interpolation=cv2.INTER_NEAREST), dtype=np.uint8
        ),
        np.asarray(
            cv2.resize(frame.depth_m, size, interpolation=cv2.INTER_NEAREST), dtype=np.float32
        ),
    )
