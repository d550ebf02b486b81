"""The pace car: the one other car on the road, ahead of the car on its route.

It drives the route's speed envelope up to its top speed, and now and then (on average every
25 s) brakes to a halt and stands there for 2 to 6 s. The synth driver follows one for stretches
of its drives (at up to 7.5 m/s); the traffic test of the closed loop puts one ahead for the
whole route (at up to 15 km/h, the paper's).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from drivelog.sim.car import clamp
from drivelog.sim.route import RoutePath

LENGTH_M = 4.5
STOP_EVERY_S = 25.0


class PaceCar:
    """Its rear is at route distance `s` (m), going `v` (m/s); `rng` draws its stops."""

    def __init__(
        self,
        path: RoutePath,
        envelope: NDArray[np.float64],
        s_m: float,
        v_mps: float,
        max_mps: float,
        rng: np.random.Generator,
        line: NDArray[np.float64] | None = None,
    ) -> None:
        self.path, self.envelope, self.max_mps, self.rng = path, envelope, max_mps, rng
        self.line = line  # its way around parked cars, as the expert's
        self.s, self.v, self.pause = s_m, v_mps, 0.0
        self.stops = 0  # stops begun

    def step(self, dt: float) -> None:
        target = min(float(self.envelope[self.path.index_of(self.s)]), self.max_mps)
        if self.pause > 0:
            target = 0.0
            if self.v < 0.05:
                self.pause -= dt
        elif self.rng.random() < dt / STOP_EVERY_S:
            self.pause = float(self.rng.uniform(2.0, 6.0))
            self.stops += 1
        self.v = max(self.v + clamp(target - self.v, -3.0, 1.2) * dt, 0.0)
        self.s += self.v * dt

    @property
    def stopping(self) -> bool:
        """From the moment it starts to slow for a stop until it drives on."""
        return self.pause > 0

    @property
    def standing(self) -> bool:
        return self.pause > 0 and self.v < 0.05

    @property
    def on_route(self) -> bool:
        return self.s < self.envelope.size * self.path.step_m

    def pose(self) -> tuple[float, float, float]:
        """Its rear's x, y and heading: on the route's lane, or around a parked car."""
        return line_pose(self.path, self.line, self.s)


def line_pose(
    path: RoutePath, line: NDArray[np.float64] | None, s_m: float
) -> tuple[float, float, float]:
    """x, y and heading at route distance `s_m` on `line` (+ left of the lane's centre)."""
    offset = 0.0 if line is None else float(line[path.index_of(s_m)])
    return path.pose_at(s_m, offset)
