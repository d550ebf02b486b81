"""The ego route: a random walk over the grid's junctions, as a dense right-lane path.

Driving is on the right. At each junction the route goes straight, left or right; a turn is a
circular arc between the incoming and the outgoing lane lines (right turns tighter than left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivelog.routes import LEFT, RIGHT, STRAIGHT
from drivelog.sim.world import StreetGrid

FloatArray = NDArray[np.float64]

HEADINGS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # E, N, W, S
# A junction's action is the route command of its turn.


@dataclass(frozen=True)
class Junction:
    """One junction on the route, with what the route does there and where (path metres)."""

    index: int
    x: float
    y: float
    action: int  # STRAIGHT, LEFT or RIGHT
    s_start: float  # path distance where the turn arc begins (the junction centre if straight)
    s_end: float  # path distance where it ends
    angle_deg: float  # signed heading change: + left, - right, 0 straight


@dataclass(frozen=True)
class RoutePath:
    """A path sampled every `step_m`: position, heading, curvature and distance."""

    x: FloatArray
    y: FloatArray
    heading: FloatArray
    curvature: FloatArray
    s: FloatArray
    junctions: tuple[Junction, ...]
    step_m: float

    def index_at(self, s: float | FloatArray) -> NDArray[np.int64]:
        return np.clip(np.rint(np.asarray(s) / self.step_m).astype(np.int64), 0, len(self.s) - 1)

    def index_of(self, s: float) -> int:
        """`index_at` of one finite distance, without NumPy's per-call cost (the loops ask it
        every tick): round() rounds half to even as np.rint does, so the same index."""
        return min(max(round(s / self.step_m), 0), len(self.s) - 1)

    def pose_at(self, s: float, lateral_m: float = 0.0) -> tuple[float, float, float]:
        """x, y and heading at route distance `s`, `lateral_m` left of the lane's centre."""
        i = self.index_of(s)
        heading = float(self.heading[i])
        x = float(self.x[i]) - np.sin(heading) * lateral_m
        return float(x), float(self.y[i] + np.cos(heading) * lateral_m), heading


def _lane_side(heading: int, half_lane: float) -> float:
    # The right-hand lane: south of the centre going E, north going W, east going N, west going S.
    return {0: -half_lane, 1: half_lane, 2: half_lane, 3: -half_lane}[heading]


def _lane_points(
    grid: StreetGrid, jx: float, jy: float, heading: int, a0: float, a1: float, step: float
) -> FloatArray:
    """Points of the right lane leaving junction (jx, jy) along `heading`, from along a0 to a1."""
    along = np.arange(a0, a1, step)
    d = HEADINGS[heading]
    half = grid.lane_width_m / 2
    side = _lane_side(heading, half)
    if heading in (0, 2):  # along x, on horizontal street j
        j = round(jy / grid.block_m)
        xs = jx + d[0] * along
        bend, _ = grid.bend(0, np.full(xs.shape, j), xs)
        return np.stack([xs, jy + bend + side], axis=1)
    i = round(jx / grid.block_m)
    ys = jy + d[1] * along
    bend, _ = grid.bend(1, np.full(ys.shape, i), ys)
    return np.stack([jx + bend + side, ys], axis=1)


def _turn_geometry(action: int, half: float, radius: float) -> tuple[float, float]:
    """Along-distances from the junction centre where a turn arc starts (incoming) and ends."""
    if action == LEFT:
        return half - radius, radius - half
    return -half - radius, half + radius


def turn_odds(turn_share: float) -> tuple[float, float, float]:
    """Straight, left and right odds at a junction for routes that turn at `turn_share` of
    their junctions, as often left as right."""
    return (1 - turn_share, turn_share / 2, turn_share / 2)


def build_route(
    grid: StreetGrid,
    length_m: float,
    rng: np.random.Generator,
    step_m: float = 0.25,
    left_radius_m: float = 10.0,
    right_radius_m: float = 7.0,
    turn_share: float = 0.5,
) -> RoutePath:
    """A route of at least `length_m`, starting at junction (0, 0) heading east, that turns
    at `turn_share` of its junctions, as often left as right."""
    walk = _Walk(grid, step_m, left_radius_m, right_radius_m)
    odds = turn_odds(turn_share)
    while walk.total < length_m:
        walk.through(int(rng.choice(3, p=odds)))
    return walk.path()


def route_through(
    grid: StreetGrid,
    start: tuple[int, int],
    heading: int,
    actions: list[int],
    *,
    margin_m: float = 15.0,
    step_m: float = 0.25,
) -> RoutePath:
    """The route from junction `start` (grid indices) along `heading` (0 E, 1 N, 2 W, 3 S)
    that does `actions[k]` at the k-th junction it reaches, and ends on the street after the
    last one. It starts and ends `margin_m` away from a junction centre, so that
    `reverse_actions` gives the same streets driven the other way."""
    walk = _Walk(grid, step_m, 10.0, 7.0, start, heading, margin_m)
    for action in actions:
        walk.through(action)
    walk.leg(grid.block_m - margin_m)
    return walk.path()


def reverse_actions(
    start: tuple[int, int], heading: int, actions: list[int]
) -> tuple[tuple[int, int], int, list[int]]:
    """(start, heading, actions) of the route that `route_through` makes from these, driven
    the other way: from its last junction back to its first, every left a right."""
    i, j = start
    h = heading
    for action in actions:
        i, j = i + int(HEADINGS[h][0]), j + int(HEADINGS[h][1])
        h = _turned(h, action)
    i, j = i + int(HEADINGS[h][0]), j + int(HEADINGS[h][1])
    mirrored: dict[int, int] = {STRAIGHT: STRAIGHT, LEFT: RIGHT, RIGHT: LEFT}
    return (i, j), (h + 2) % 4, [mirrored[a] for a in reversed(actions)]


def _turned(heading: int, action: int) -> int:
    return heading if action == STRAIGHT else (heading + (1 if action == LEFT else -1)) % 4


class _Walk:
    """A lane path built junction by junction: the leg to the next junction, then its arc."""

    def __init__(
        self,
        grid: StreetGrid,
        step_m: float,
        left_radius_m: float,
        right_radius_m: float,
        start: tuple[int, int] = (0, 0),
        heading: int = 0,
        start_along: float = 0.0,
    ) -> None:
        self.grid, self.step = grid, step_m
        self.radius: dict[int, float] = {LEFT: left_radius_m, RIGHT: right_radius_m}
        self.heading = heading
        self.jx, self.jy = start[0] * grid.block_m, start[1] * grid.block_m
        self.start_along = start_along
        self.pieces: list[FloatArray] = []
        self.junctions: list[Junction] = []
        self.total = 0.0

    def leg(self, end_along: float) -> None:
        """The lane from the last junction (past its arc) to `end_along` along the heading."""
        leg = _lane_points(
            self.grid, self.jx, self.jy, self.heading, self.start_along, end_along, self.step
        )
        self.pieces.append(leg)
        self.total += len(leg) * self.step

    def through(self, action: int) -> None:
        """On to the next junction, and through it doing `action`."""
        half, b = self.grid.lane_width_m / 2, self.grid.block_m
        nx, ny = self.jx + HEADINGS[self.heading][0] * b, self.jy + HEADINGS[self.heading][1] * b
        entry, exit_along = (
            (0.0, 0.0) if action == STRAIGHT else _turn_geometry(action, half, self.radius[action])
        )
        self.leg(b + entry)
        s_start = self.total
        if action != STRAIGHT:
            arc = _arc_points(nx, ny, self.heading, action, half, self.radius[action], self.step)
            self.pieces.append(arc)
            self.total += len(arc) * self.step
        self.junctions.append(
            Junction(
                len(self.junctions),
                nx,
                ny,
                action,
                s_start,
                self.total,
                {0: 0.0, 1: 90.0, 2: -90.0}[action],
            )
        )
        self.heading, self.jx, self.jy = _turned(self.heading, action), nx, ny
        self.start_along = exit_along

    def path(self) -> RoutePath:
        return _resample(np.concatenate(self.pieces), self.junctions, self.step)


def _arc_points(
    jx: float, jy: float, heading: int, action: int, half: float, radius: float, step: float
) -> FloatArray:
    """A quarter circle from the incoming to the outgoing right lane of junction (jx, jy)."""
    d = HEADINGS[heading]
    left = np.array([-d[1], d[0]])
    sign = 1.0 if action == LEFT else -1.0
    entry, _ = _turn_geometry(action, half, radius)
    start = np.array([jx, jy]) + d * entry - left * half
    centre = start + sign * left * radius
    n = max(int(np.ceil(radius * np.pi / 2 / step)), 2)
    theta = np.linspace(0.0, np.pi / 2, n, endpoint=False)
    # Rotate the centre-to-start vector about the centre, counter-clockwise for a left turn.
    r0 = start - centre
    cos, sin = np.cos(sign * theta), np.sin(sign * theta)
    pts = np.stack([r0[0] * cos - r0[1] * sin, r0[0] * sin + r0[1] * cos], axis=1)
    arc: FloatArray = centre + pts
    return arc


def _resample(points: FloatArray, junctions: list[Junction], step: float) -> RoutePath:
    """Resample to an even arc-length step, keeping junction distances consistent."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    raw_s = np.concatenate([[0.0], np.cumsum(seg)])
    # Junction distances were counted in samples of the input; map them to true arc length.
    counted = np.arange(len(points)) * step
    s = np.arange(0.0, raw_s[-1], step)
    x = np.interp(s, raw_s, points[:, 0])
    y = np.interp(s, raw_s, points[:, 1])
    heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    curvature = np.gradient(heading) / step
    fixed = tuple(
        Junction(
            j.index,
            j.x,
            j.y,
            j.action,
            float(np.interp(j.s_start, counted, raw_s)),
            float(np.interp(j.s_end, counted, raw_s)),
            j.angle_deg,
        )
        for j in junctions
    )
    return RoutePath(x, y, heading, curvature, s, fixed, step)
