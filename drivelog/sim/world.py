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
#: Ground classes by how many of the road, kerb and sidewalk edges a point lies within.
_SURFACE_BY_BAND = np.array([TERRAIN, SIDEWALK, KERB, ROAD], dtype=np.uint8)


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

    @property
    def _bump_span_m(self) -> float:
        """The length of a block's bump: between its junctions, clear of both."""
        return self.block_m - 2 * self.junction_clear_m

    def _in_block(self, along: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The block index (whole, as a float) at `along`, and the distance past its bump's
        start (negative before it)."""
        block = np.floor(along / self.block_m)
        return block, along - block * self.block_m - self.junction_clear_m

    def _bump(self, along: FloatArray) -> tuple[IntArray, FloatArray, FloatArray]:
        """Block index, bump shape (0..1) and its slope (per metre) at `along`."""
        block, local = self._in_block(along)
        span = self._bump_span_m
        inside = (local > 0) & (local < span)
        phase = np.pi * np.clip(local, 0, span) / span
        shape = np.where(inside, np.sin(phase) ** 2, 0.0)
        slope = np.where(inside, np.pi / span * np.sin(2 * phase), 0.0)
        return block.astype(np.int64), shape, slope

    def bend(self, axis: int, street: IntArray, along: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Centreline shift of a street at `along`, and its slope d(shift)/d(along)."""
        block, shape, slope = self._bump(np.asarray(along, dtype=np.float64))
        amplitude = self.bend_amplitude(axis, np.asarray(street), block)
        return amplitude * shape, amplitude * slope

    def _offset(
        self, axis: int, across: FloatArray, along: FloatArray, bent_within: float = np.inf
    ) -> FloatArray:
        """Signed distance of points from the nearest centreline of the streets on `axis`
        (0: along x; 1: along y), given their coordinates across and along those streets.

        The same values as centreline minus `bend`'s shift, but only the points beside a bent
        block's bump pay for its sine: everywhere else the shift is exactly zero. Points
        `bent_within` or more from the unbent centreline keep that distance (they are a bend
        amplitude nearer at most).
        """
        street = np.rint(across / self.block_m)
        offset: FloatArray = across - street * self.block_m
        block, local = self._in_block(along)
        span = self._bump_span_m
        inside = np.flatnonzero((local > 0) & (local < span) & (np.abs(offset) < bent_within))
        amplitude = self.bend_amplitude(
            axis, street[inside].astype(np.int64), block[inside].astype(np.int64)
        )
        bent = amplitude != 0
        at = inside[bent]
        offset[at] -= amplitude[bent] * np.sin(np.pi * local[at] / span) ** 2
        return offset

    def lateral(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Signed distance of world points from the nearest horizontal and vertical centreline."""
        x, y = np.atleast_1d(np.asarray(x, np.float64)), np.atleast_1d(np.asarray(y, np.float64))
        return self._offset(0, y, x), self._offset(1, x, y)

    def classify_ground(self, x: FloatArray, y: FloatArray) -> NDArray[np.uint8]:
        """Surface class of ground points: road, lane marking, kerb, sidewalk or terrain."""
        half, kerb = self.road_half_m, self.kerb_m
        # Beyond the sidewalk's edge by more than a bend, a point is terrain whatever the bend:
        # its distance from that street is never compared with anything nearer.
        beyond = half + kerb + self.sidewalk_m + self.bend_amplitude_m + 0.25
        d_h, d_v = (np.abs(self._offset(a, u, v, beyond)) for a, u, v in ((0, y, x), (1, x, y)))
        near = np.minimum(d_h, d_v)
        band = (near < half + kerb + self.sidewalk_m).view(np.uint8) + (near < half + kerb)
        cls: NDArray[np.uint8] = np.take(_SURFACE_BY_BAND, band + (near < half))
        # A dashed centre line (3 m on, 3 m off) and solid edge lines on each street, drawn where
        # the crossing street's road is not (so none inside a junction).
        for lines, crossing, along in ((d_h, d_v, x), (d_v, d_h, y)):
            near_line = np.flatnonzero(
                (lines < 0.08) | ((lines > half - 0.35) & (lines < half - 0.2))
            )
            d, other = lines[near_line], crossing[near_line]
            dash = (d < 0.08) & (other > half) & (np.mod(along[near_line], 6.0) < 3.0)
            edge = (d > half - 0.35) & (other > half + kerb)
            cls[near_line[dash | edge]] = MARKING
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
        building box of each, like a DDA ray caster, every ray's cells at once: the k-th cell is
        k boundary crossings from the camera's, in the order the crossings come along the ray
        (a tie crosses y first). The first box a ray hits is its answer: a later cell's box
        starts beyond the cell before it, so it is never nearer.

        Returns:
            Distance, block indices (i, j) of the building hit, and the coordinate along the
            face that was hit (for window patterns).
        """
        dx, dy = np.cos(angle), np.sin(angle)
        dx = np.where(np.abs(dx) < 1e-9, 1e-9, dx)
        dy = np.where(np.abs(dy) < 1e-9, 1e-9, dy)
        b, s = self.block_m, self.building_setback_m
        cells = np.arange(int(max_m // b) * 2 + 3)[:, None]  # (cell, ray) arrays below
        steps = cells[:-1]
        step_i, step_j = np.where(dx > 0, 1.0, -1.0), np.where(dy > 0, 1.0, -1.0)
        i0, j0 = float(np.floor(px / b)), float(np.floor(py / b))
        # When each ray crosses its n-th x and y cell boundary; then how many of its first k
        # crossings are in x (a crossing's rank: its place among its own kind, plus the
        # crossings of the other kind before it).
        ci, cj = i0 + steps * step_i, j0 + steps * step_j
        cross_x = (np.where(dx > 0, ci + 1, ci) * b - px) / dx
        cross_y = (np.where(dy > 0, cj + 1, cj) * b - py) / dy
        rank_x = steps + sum(y <= cross_x for y in cross_y)
        in_x = sum(rank < cells for rank in rank_x)
        ci, cj = i0 + in_x * step_i, j0 + (cells - in_x) * step_j
        x0, x1 = ci * b + s, (ci + 1) * b - s
        y0, y1 = cj * b + s, (cj + 1) * b - s
        tx0, tx1 = (x0 - px) / dx, (x1 - px) / dx
        ty0, ty1 = (y0 - py) / dy, (y1 - py) / dy
        near_x, near_y = np.minimum(tx0, tx1), np.minimum(ty0, ty1)
        t_enter = np.maximum(near_x, near_y)
        t_exit = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
        hit = (t_enter <= t_exit) & (t_exit > 0)
        first = np.argmax(hit, axis=0) * angle.size + np.arange(angle.size)  # flat (cell, ray)
        any_hit = np.take(hit, first)
        t_hit = np.maximum(np.take(t_enter, first), 0.0)
        face = np.where(np.take(near_x >= near_y, first), py + t_hit * dy, px + t_hit * dx)
        best = np.where(any_hit & (t_hit <= max_m), t_hit, np.inf)
        hit_i = np.where(any_hit, np.take(ci, first), 0).astype(np.int64)
        hit_j = np.where(any_hit, np.take(cj, first), 0).astype(np.int64)
        return best, hit_i, hit_j, np.where(any_hit, face, 0.0)
