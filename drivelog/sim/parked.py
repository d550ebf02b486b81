"""Parked cars: the paper's static obstacles, at the kerb of the route's lane.

A parked car stands in the lane, `KERB_GAP_M` from the kerb, so that a car passing it must
swing out over the centre line (the test town's streets have one lane each way and no oncoming
traffic). They are placed along the route at random (on average `per_km` per kilometre of the
kerb where they may stand, at least `MIN_SPACING_M` apart): never within `JUNCTION_CLEAR_M`
before a junction's box or `AFTER_JUNCTION_M` after it, so that some stand just past a turn.
The expert passes each on a line `PASS_OFFSET_M` left of the lane's centre, swinging out from
`RAMP_OUT_M` before the car's rear (fully out `OUT_BEFORE_M` before it) and back in over
`RAMP_IN_M` from `HOLD_AFTER_M` past its front; the referee measures the lane from that line.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivelog.sim.render import MAX_RANGE_M
from drivelog.sim.route import RoutePath

LENGTH_M, WIDTH_M = 4.5, 1.8  # as the pace car
LANE_WIDTH_M = 3.5
KERB_GAP_M = 0.1
#: The parked car's centre, + left of the lane's centre.
LATERAL_M = -(LANE_WIDTH_M / 2 - KERB_GAP_M - WIDTH_M / 2)
PASS_OFFSET_M = 1.5  # the passing line: 0.45 m of clearance for a 1.8 m car
RAMP_OUT_M, OUT_BEFORE_M = 50.0, 25.0  # at 12 m/s the expert is out 2 s before the car
HOLD_AFTER_M, RAMP_IN_M = 8.0, 15.0  # out until its rear has passed, with pursuit's lookahead
MIN_SPACING_M = 45.0
JUNCTION_CLEAR_M = 15.0  # before a junction's box
AFTER_JUNCTION_M = 25.0  # after it: room to swing out on leaving a turn
END_CLEAR_M = 40.0  # none in the route's first and last metres
#: The car's extent from its reference point (the rear axle): 2.7 m wheelbase, 1 m overhangs.
CAR_FRONT_M, CAR_REAR_M = 3.7, 1.0


@dataclass(frozen=True)
class ParkedCar:
    s_m: float  # route distance of its rear
    lateral_m: float = LATERAL_M


def park_cars(path: RoutePath, per_km: float, rng: np.random.Generator) -> list[ParkedCar]:
    """Parked cars along `path`, on the kerb where parking is allowed (not within
    JUNCTION_CLEAR_M before a junction's box or AFTER_JUNCTION_M after it, nor in the route's
    first and last END_CLEAR_M): on average `per_km` per kilometre of that kerb, at least
    MIN_SPACING_M apart."""
    if per_km <= 0:
        return []
    clear, end = JUNCTION_CLEAR_M, float(path.s[-1]) - END_CLEAR_M - LENGTH_M
    blocked = sorted(
        (j.s_start - clear - LENGTH_M, j.s_end + AFTER_JUNCTION_M) for j in path.junctions
    )
    free: list[tuple[float, float]] = []
    start = END_CLEAR_M
    for stop, resume in [*blocked, (end, end)]:
        if min(stop, end) > start:
            free.append((start, min(stop, end)))
        start = max(start, resume)
    # Gaps along the free kerb laid end to end, then each point back onto the route.
    cars: list[ParkedCar] = []
    lengths = np.array([hi - lo for lo, hi in free])
    starts = np.concatenate([[0.0], np.cumsum(lengths)])
    u = 0.0
    while True:
        u += MIN_SPACING_M + float(rng.exponential(max(1000.0 / per_km - MIN_SPACING_M, 1.0)))
        if u >= starts[-1]:
            return cars
        k = int(np.searchsorted(starts, u, side="right")) - 1
        cars.append(ParkedCar(free[k][0] + u - float(starts[k])))


def passing_line(path: RoutePath, cars: Sequence[ParkedCar]) -> NDArray[np.float64] | None:
    """The expert's line at every path sample, + left of the lane's centre: 0 but around the
    parked cars; None without any (the lane's centre)."""
    if not cars:
        return None
    line = np.zeros(len(path.s))
    for car in cars:
        rear, front = car.s_m, car.s_m + LENGTH_M
        out = _smoothstep((path.s - (rear - RAMP_OUT_M)) / (RAMP_OUT_M - OUT_BEFORE_M))
        back = 1.0 - _smoothstep((path.s - front - HOLD_AFTER_M) / RAMP_IN_M)
        line = np.maximum(line, PASS_OFFSET_M * np.minimum(out, back))
    return line


def gap_ahead(cars: Sequence[ParkedCar], s_m: float, lateral_m: float, clearance_m: float) -> float:
    """Metres from the car's front (the car at route distance `s_m`, `lateral_m` left of the
    lane's centre) to the nearest parked car in its way (closer sideways than `clearance_m`
    between the two sides); 0 when one is beside it that close; inf when none."""
    gap = np.inf
    for car in cars:
        if abs(lateral_m - car.lateral_m) >= WIDTH_M + clearance_m:
            continue
        if s_m - CAR_REAR_M > car.s_m + LENGTH_M:
            continue  # passed
        gap = min(gap, max(car.s_m - (s_m + CAR_FRONT_M), 0.0))
    return float(gap)


def poses(path: RoutePath, cars: Sequence[ParkedCar]) -> list[tuple[float, float, float]]:
    """Each parked car's rear centre and heading, as the renderer draws a car."""
    return [path.pose_at(car.s_m, car.lateral_m) for car in cars]


def near(
    cars: Sequence[ParkedCar], car_poses: Sequence[tuple[float, float, float]], s_m: float
) -> list[tuple[float, float, float]]:
    """The poses of the parked cars a camera at route distance `s_m` may see: from just behind
    it to the renderer's range ahead."""
    return [
        pose
        for car, pose in zip(cars, car_poses, strict=True)
        if -20.0 < car.s_m - s_m < MAX_RANGE_M
    ]


def _smoothstep(u: NDArray[np.float64]) -> NDArray[np.float64]:
    u = np.clip(u, 0.0, 1.0)
    out: NDArray[np.float64] = u * u * (3 - 2 * u)
    return out
