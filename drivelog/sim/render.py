"""Camera images of the synthetic town: ground, kerbs, lane markings, buildings, the lead car.

A flat-ground ray caster: every pixel's ray is fixed in the car's frame, so each frame only
rotates the ground hits into the world, classifies them, and casts one horizontal ray per image
column to the building faces. It also gives each pixel's class and depth (for segmentation and
depth targets). Colours come from tables made once per brightness, so a pixel's bytes are the
same arithmetic on the same values whichever pixels a frame computes (docs/synth.md, Speed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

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


#: The car's corners (rear then front, each right and left side, bottom then top), then its
#: tail lights (right and left, 1 m up).
_CAR_ALONG = np.repeat([0.0, 4.5], 4)
_CAR_LATERAL = np.tile(np.repeat([-1, 1], 2), 2)
_LIGHT_OFFSET = np.array([-0.7, 0.7])
_CAR_UP = np.concatenate([np.tile([0.25, 1.5], 4), [1.0, 1.0]])
_REAR_FACE = (25.0, 25.0, 110.0)
_TAIL_LIGHT = (30.0, 30.0, 255.0)


def _pack(bgr: FloatArray) -> NDArray[np.uint32]:
    """Colours (..., 3) as the frame's bytes (clipped, truncated to uint8), packed one per
    uint32 (B, G, R, 0 in memory) so that a pixel is set with one store."""
    channels = np.clip(bgr, 0, 255).astype(np.uint8)
    packed = np.zeros((*bgr.shape[:-1], 4), dtype=np.uint8)
    packed[..., :3] = channels
    return packed.view(np.uint32)[..., 0]


def _output_depth(depth: FloatArray, slant: FloatArray) -> NDArray[np.float32]:
    """The depth images' value: along the ray (from the horizontal depth), at most the range."""
    return np.minimum((depth * slant).astype(np.float32), MAX_RANGE_M)  # inf (sky): the range


@dataclass
class _Colours:
    """The packed colours of one brightness: the sky image, the ground by class and texture
    cell (class << 14 | cell), the facades by block, plain then with a lit window, and the
    cars."""

    sky: NDArray[np.uint32]
    ground: NDArray[np.uint32]
    facade: NDArray[np.uint32]
    car: np.uint32
    rear_face: np.uint32
    tail_light: np.uint32


@dataclass
class _Layers:
    """The frame being drawn, flat row by row: packed colour, class, depth (m, horizontal) and
    the depth image."""

    colour: NDArray[np.uint32]
    cls: NDArray[np.uint8]
    depth: FloatArray
    depth_m: NDArray[np.float32]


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
        ground_m, azimuth = self.ground_m[self.is_ground], self.azimuth[self.is_ground]
        self.ground_fwd, self.ground_left = ground_m * np.cos(azimuth), ground_m * np.sin(azimuth)
        self.column_azimuth = self.azimuth[height // 2]
        self.slant = np.sqrt(1 + self.elevation**2)
        sky_t = np.clip(np.arange(height)[:, None] / (height / 2), 0, 1)
        self.sky = (1 - sky_t) * np.array([235, 195, 140]) + sky_t * np.array([250, 232, 215])
        self.sky_image = np.broadcast_to(self.sky[:, None, :], (height, width, 3))
        self.focal = f
        self.pitch, self.yaw = pitch, yaw
        # What every frame starts from: the sky, and the ground's depth (flat, row by row).
        # The ground's pixels are a run of whole rows but for a few near the horizon.
        ground_index = np.flatnonzero(self.is_ground)
        jumps = np.flatnonzero(np.diff(ground_index) != 1)
        self.ground_split = int(jumps[-1]) + 1 if jumps.size else 0
        self.ground_scattered = ground_index[: self.ground_split]
        run = ground_index[self.ground_split :]
        self.ground_run = slice(int(run[0]), int(run[-1]) + 1) if run.size else slice(0, 0)
        self.sky_classes = np.full(width * height, w.SKY, dtype=np.uint8)
        self.column_of = np.tile(np.arange(width), height)
        self.farthest_ground_m = self.ground_m.max(axis=1)  # per row; inf where sky
        self.depth_m = _output_depth(self.ground_m, self.slant).reshape(-1)
        rng = np.random.default_rng(grid.seed + 1)
        tile = cv2.GaussianBlur(rng.normal(size=(128, 128)), (0, 0), 1.2)
        self.texture = tile / np.abs(tile).max()
        self._colours_at: tuple[float, _Colours] | None = None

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
        colours = self._colours(brightness)
        cy, sy = np.cos(yaw), np.sin(yaw)
        gx = px + self.ground_fwd * cy - self.ground_left * sy
        gy = py + self.ground_fwd * sy + self.ground_left * cy
        ground = self.grid.classify_ground(gx, gy)
        # A ground point's colour: its class's, shaded by its cell of the 128x128 texture.
        colour = (np.floor(gx / 0.2).astype(np.int32) & 127) << 7
        colour |= np.floor(gy / 0.2).astype(np.int32) & 127
        colour |= ground.astype(np.int32) << 14
        layers = _Layers(
            colours.sky.copy(),
            self.sky_classes.copy(),
            self.ground_m.reshape(-1).copy(),
            self.depth_m.copy(),
        )
        self._set_ground(layers.colour, np.take(colours.ground, colour))
        self._set_ground(layers.cls, ground)
        self._draw_buildings(layers, colours, px, py, yaw)
        for pose in parked:
            self._draw_car(layers, colours, px, py, yaw, pose)
        shown = np.zeros(self.height * self.width, dtype=bool)
        if lead is not None:
            self._draw_car(layers, colours, px, py, yaw, lead, shown)
        size = (self.height, self.width)
        bgrx = layers.colour.view(np.uint8).reshape(*size, 4)
        bgr = np.asarray(cv2.cvtColor(bgrx, cv2.COLOR_BGRA2BGR), dtype=np.uint8)
        return Frame(
            bgr, layers.cls.reshape(size), layers.depth_m.reshape(size), shown.reshape(size)
        )

    def _set_ground(self, layer: NDArray[Any], values: NDArray[Any]) -> None:
        """Set a flat layer's ground pixels (row by row) to `values`."""
        layer[self.ground_scattered] = values[: self.ground_split]
        layer[self.ground_run] = values[self.ground_split :]

    def _colours(self, brightness: float) -> _Colours:
        """The packed colours at `brightness`, made once per brightness (a drive has one)."""
        if self._colours_at is None or self._colours_at[0] != brightness:
            sky = _pack(self.sky_image * brightness)
            shades = self.texture.reshape(-1) * 14.0
            ground = _pack((PALETTE[:, None, :] + shades[None, :, None]) * brightness)
            windows = np.array([0.0, -55.0])[:, None]
            blocks = np.arange(w.TILE)
            tint = self.grid.building_tint(blocks[:, None], blocks[None, :]).reshape(1, -1)
            facade = np.broadcast_to(
                PALETTE[w.BUILDING] + windows[..., None], (2, tint.size, 3)
            ).copy()
            facade[..., 0] += (tint - 0.5) * 70.0
            facade[..., 2] -= (tint - 0.5) * 50.0
            cars = _pack(np.array([PALETTE[w.VEHICLE], _REAR_FACE, _TAIL_LIGHT]) * brightness)
            self._colours_at = (
                brightness,
                _Colours(
                    sky.reshape(-1),
                    ground.reshape(-1),
                    _pack(facade * brightness).reshape(-1),
                    *cars,
                ),
            )
        return self._colours_at[1]

    def _draw_buildings(
        self, layers: _Layers, colours: _Colours, px: float, py: float, yaw: float
    ) -> None:
        """Building faces over the ground: one horizontal ray per column, then the rows its face
        covers, with a window pattern by storey."""
        wall_m, bi, bj, face = self.grid.cast_to_buildings(
            px, py, yaw + self.column_azimuth, MAX_RANGE_M
        )
        # No wall shows below the last row with ground beyond the nearest wall.
        beyond = np.flatnonzero(self.farthest_ground_m > wall_m.min())
        rows = int(beyond[-1]) + 1 if beyond.size else 0
        finite_wall = np.where(np.isfinite(wall_m), wall_m, MAX_RANGE_M)
        height_m = self.camera.height_m + self.elevation[:rows] * finite_wall
        tall = self.grid.building_height(bi, bj)
        at = np.flatnonzero((wall_m < self.ground_m[:rows]) & (height_m >= 0) & (height_m <= tall))
        column = np.take(self.column_of, at)
        height_m = height_m.reshape(-1)[at]
        windowed = np.flatnonzero(np.take(np.mod(face, 3.5) < 1.8, column) & (height_m > 2.0))
        storey = np.mod(height_m[windowed], 3.2)
        facade = np.take((bi & (w.TILE - 1)) * w.TILE + (bj & (w.TILE - 1)), column)
        facade[windowed[(storey > 1.0) & (storey < 2.2)]] += w.TILE * w.TILE  # a lit window
        layers.colour[at] = np.take(colours.facade, facade)
        layers.cls[at] = w.BUILDING
        distance = wall_m[column]
        layers.depth[at] = distance
        layers.depth_m[at] = _output_depth(distance, self.slant.reshape(-1)[at])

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
        layers: _Layers,
        colours: _Colours,
        px: float,
        py: float,
        yaw: float,
        rear: tuple[float, float, float],
        shown: NDArray[np.bool_] | None = None,
    ) -> None:
        """A car with its rear centre at `rear` (x, y, heading), drawn where it is nearer than
        what is there; `shown`, if given, gets the pixels it shows."""
        lx, ly, lyaw = rear
        distance = float(np.hypot(lx - px, ly - py))
        if distance > MAX_RANGE_M:
            return
        fwd = np.array([np.cos(lyaw), np.sin(lyaw)])
        side = np.array([-fwd[1], fwd[0]]) * 0.9
        corners = np.array([lx, ly]) + fwd * _CAR_ALONG[:, None] + side * _CAR_LATERAL[:, None]
        lights = np.array([lx, ly]) + side / 0.9 * _LIGHT_OFFSET[:, None]
        points = np.column_stack([np.vstack([corners, lights]), _CAR_UP])
        uv, forward = self._project(points, px, py, yaw)
        if (forward[:8] < 1.0).any():
            return
        lights_uv, uv = uv[8:], uv[:8]
        hull = cv2.convexHull(np.round(uv).astype(np.int32)).reshape(-1, 2)
        # Draw in the hull's box only: the polygons are the same, shifted by its corner.
        (x0, y0), (x1, y1) = np.maximum(hull.min(axis=0), 0), hull.max(axis=0) + 1
        x1, y1 = min(int(x1), self.width), min(int(y1), self.height)
        if x0 >= x1 or y0 >= y1:
            return
        box = (slice(y0, y1), slice(x0, x1))
        corner = np.array([x0, y0], dtype=np.int32)
        mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        cv2.fillConvexPoly(mask, hull - corner, 1)
        size = (self.height, self.width)
        depth = layers.depth.reshape(size)[box]
        body = (mask == 1) & (depth > distance)
        layers.cls.reshape(size)[box][body] = w.VEHICLE
        depth[body] = distance
        layers.depth_m.reshape(size)[box][body] = _output_depth(
            np.full(int(body.sum()), distance), self.slant[box][body]
        )
        colour = layers.colour.reshape(size)[box]
        colour[body] = colours.car
        # Rear face darker, with two tail lights near its top corners.
        rear_mask = np.zeros_like(mask)
        cv2.fillConvexPoly(rear_mask, cv2.convexHull(np.round(uv[:4]).astype(np.int32)) - corner, 1)
        colour[(rear_mask == 1) & body] = colours.rear_face
        radius = max(round(0.15 * self.focal / max(distance, 1.0)), 1)
        spot = np.zeros_like(mask)
        for light in np.round(lights_uv).astype(np.int64) - corner:
            cv2.circle(spot, (int(light[0]), int(light[1])), radius, 1, -1)
        colour[(spot == 1) & body] = colours.tail_light
        if shown is not None:
            shown.reshape(size)[box] |= body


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
