"""A Manhattan-like street grid: streets every `block_m` along x and y, some gently bent.

Streets along x ("horizontal", index j) have centrelines y = j * block + bend; streets along y
("vertical", index i) have x = i * block + bend. A bend is a smooth bump of the centreline
between two junctions, zero within `junction_clear_m` of each, so junctions stay square. Each
block between streets holds a building set back from the street centrelines.
Everything is a pure function of the seed and world coordinates, so any camera can render it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Surface classes; also the values of the segmentation images.
SKY, ROAD, MARKING, KERB, SIDEWALK, TERRAIN, BUILDING, VEHICLE = range(8)


#: The town repeats every TILE blocks each way (5 km at 80 m blocks): per-block randomness
#: comes from tables of this size, one gather per pixel instead of a hash.
TILE = 64


@dataclass(frozen=True)
class StreetGrid:
    """Geometry of the synthetic town; all lengths in metres."""

    seed: int
    block_m: float = 80.0
    lane_width_m: float = 3.5  # one lane each way: the road's half width
    kerb_m: float = 0.25
    sidewalk_m: float = 4.0
    building_setback_m: float = 12.0  # building faces from the street centreline
    bend_share: float = 0.35  # share of street blocks that bend
    bend_amplitude_m: float = 3.0  # peak sideways shift of a bent block (about 10 degrees)
    junction_clear_m: float = 15.0
    # Per-tile tables, drawn from the seed in __post_init__.
    _bends: FloatArray = field(init=False, repr=False, compare=False)
    _heights: FloatArray = field(init=False, repr=False, compare=False)
    _tints: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng([self.seed, 0x5EED])
        sign = np.where(rng.random((2, TILE, TILE)) < 0.5, -1.0, 1.0)
        bent = rng.random((2, TILE, TILE)) < self.bend_share
        object.__setattr__(self, "_bends", np.where(bent, sign * self.bend_amplitude_m, 0.0))
        object.__setattr__(self, "_heights", 8.0 + 18.0 * rng.random((TILE, TILE)))
        object.__setattr__(self, "_tints", rng.random((TILE, TILE)))

    @property
    def road_half_m(self) -> float:
        return self.lane_width_m

    def bend_amplitude(self, axis: int, street: IntArray, block: IntArray) -> FloatArray:
        """Signed peak shift of street `street` (on `axis`) between junctions `block`, `block+1`."""
        shift: FloatArray = self._bends[axis][
            np.asarray(street) & (TILE - 1), np.asarray(block) & (TILE - 1)
        ]
        return shift

    def _bump(
        self, along: FloatArray, slope: bool = True
    ) -> tuple[IntArray, FloatArray, FloatArray | None]:
        """Block index, bump shape (0..1) and, with `slope`, its slope (per metre) at `along`."""
        block = np.floor(along / self.block_m).astype(np.int64)
        local = along - block * self.block_m - self.junction_clear_m
        span = self.block_m - 2 * self.junction_clear_m
        inside = (local > 0) & (local < span)
        phase = np.pi * np.clip(local, 0, span) / span
        shape = np.where(inside, np.sin(phase) ** 2, 0.0)
        if not slope:  # the renderer's many ground points need the shift only
            return block, shape, None
        return block, shape, np.where(inside, np.pi / span * np.sin(2 * phase), 0.0)

    def bend(self, axis: int, street: IntArray, along: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Centreline shift of a street at `along`, and its slope d(shift)/d(along)."""
        block, shape, slope = self._bump(np.asarray(along, dtype=np.float64))
        amplitude = self.bend_amplitude(axis, np.asarray(street), block)
        assert slope is not None
        return amplitude * shape, amplitude * slope

    def shift(self, axis: int, street: IntArray, along: FloatArray) -> FloatArray:
        """Centreline shift of a street at `along` (`bend` without the slope)."""
        block, shape, _ = self._bump(np.asarray(along, dtype=np.float64), slope=False)
        shifted: FloatArray = self.bend_amplitude(axis, np.asarray(street), block) * shape
        return shifted

    def lateral(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Signed distance of world points from the nearest horizontal and vertical centreline."""
        j = np.rint(y / self.block_m).astype(np.int64)
        i = np.rint(x / self.block_m).astype(np.int64)
        return (
            y - j * self.block_m - self.shift(0, j, x),
            x - i * self.block_m - self.shift(1, i, y),
        )

    def classify_ground(self, x: FloatArray, y: FloatArray) -> IntArray:
        """Surface class of ground points: road, lane marking, kerb, sidewalk or terrain."""
        lat_h, lat_v = self.lateral(x, y)
        d_h, d_v = np.abs(lat_h), np.abs(lat_v)
        half = self.road_half_m
        near = np.minimum(d_h, d_v)
        cls = np.full(x.shape, TERRAIN, dtype=np.int64)
        cls[near < half + self.kerb_m + self.sidewalk_m] = SIDEWALK
        cls[near < half + self.kerb_m] = KERB
        cls[near < half] = ROAD
        # Dashed centre line (3 m on, 3 m off) and solid edge lines, none inside a junction.
        in_junction = (d_h < half) & (d_v < half)
        dash_h = (np.mod(x, 6.0) < 3.0) & (d_h < 0.08)
        dash_v = (np.mod(y, 6.0) < 3.0) & (d_v < 0.08)
        edge_h = (d_h > half - 0.35) & (d_h < half - 0.2) & (d_v > half + self.kerb_m)
        edge_v = (d_v > half - 0.35) & (d_v < half - 0.2) & (d_h > half + self.kerb_m)
        marking = ((dash_h | edge_h) & (d_v > half)) | ((dash_v | edge_v) & (d_h > half))
        cls[marking & ~in_junction & (near < half)] = MARKING
        return cls

    def building_height(self, i: IntArray, j: IntArray) -> FloatArray:
        """Height of the building on block (i, j) (between streets i, i+1 and j, j+1)."""
        height: FloatArray = self._heights[i & (TILE - 1), j & (TILE - 1)]
        return height

    def building_tint(self, i: IntArray, j: IntArray) -> FloatArray:
        """A 0..1 tint per block, so that neighbouring buildings differ in colour."""
        tint: FloatArray = self._tints[i & (TILE - 1), j & (TILE - 1)]
        return tint

    def cast_to_buildings(
        self, px: float, py: float, angle: FloatArray, max_m: float
    ) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:
        """Horizontal rays from (px, py): distance to the first building face (inf if none).

        Walks the grid cells each ray crosses (a few per ray within `max_m`) and intersects the
        building box of each, like a DDA ray caster.

        Returns:
            Distance, block indices (i, j) of the building hit, and the coordinate along the
            face that was hit (for window patterns).
        """
        dx, dy = np.cos(angle), np.sin(angle)
        dx = np.where(np.abs(dx) < 1e-9, 1e-9, dx)
        dy = np.where(np.abs(dy) < 1e-9, 1e-9, dy)
        b, s = self.block_m, self.building_setback_m
        best = np.full(angle.shape, np.inf)
        hit_i = np.zeros(angle.shape, dtype=np.int64)
        hit_j = np.zeros(angle.shape, dtype=np.int64)
        face = np.zeros(angle.shape)
        ci = np.full(angle.shape, int(np.floor(px / b)), dtype=np.int64)
        cj = np.full(angle.shape, int(np.floor(py / b)), dtype=np.int64)
        step_i = np.where(dx > 0, 1, -1)
        step_j = np.where(dy > 0, 1, -1)
        for _ in range(int(max_m // b) * 2 + 3):
            x0, x1 = ci * b + s, (ci + 1) * b - s
            y0, y1 = cj * b + s, (cj + 1) * b - s
            tx0, tx1 = (x0 - px) / dx, (x1 - px) / dx
            ty0, ty1 = (y0 - py) / dy, (y1 - py) / dy
            t_enter = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
            t_exit = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
            hit = (t_enter <= t_exit) & (t_exit > 0) & (t_enter < best)
            t_hit = np.maximum(t_enter, 0.0)
            best = np.where(hit, t_hit, best)
            hit_i = np.where(hit, ci, hit_i)
            hit_j = np.where(hit, cj, hit_j)
            on_x_face = np.minimum(tx0, tx1) >= np.minimum(ty0, ty1)
            face = np.where(hit, np.where(on_x_face, py + t_hit * dy, px + t_hit * dx), face)
            # Step to the neighbouring cell whose boundary the ray crosses first.
            next_x = np.where(dx > 0, (ci + 1) * b, ci * b)
            next_y = np.where(dy > 0, (cj + 1) * b, cj * b)
            cross_x = (next_x - px) / dx < (next_y - py) / dy
            ci = np.where(cross_x, ci + step_i, ci)
            cj = np.where(cross_x, cj, cj + step_j)
        best = np.where(best <= max_m, best, np.inf)
        return best, hit_i, hit_j, face
