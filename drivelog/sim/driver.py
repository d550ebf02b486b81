"""A human-like driver on the route: pure-pursuit steering with weave, speed from curvature,
stops at some junctions, a lead car to follow and stop behind, starts from standstill.

The vehicle is drivelog.sim.car's kinematic bicycle at 100 Hz, the CAN rate: the car a
policy drives closed loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivelog.routes import STRAIGHT
from drivelog.sim.car import (
    CAN_HZ,
    STEERING_RATIO,
    WHEELBASE_M,
    Car,
    CarLimits,
    Plan,
    clamp,
    wheel_to_steering,
    wrap,
)
from drivelog.sim.route import RoutePath
from drivelog.sim.traffic import LENGTH_M as PACE_LENGTH_M
from drivelog.sim.traffic import PaceCar

FloatArray = NDArray[np.float64]

LEAD_MAX_MPS = 7.5  # the lead car of the training drives


@dataclass(frozen=True)
class DriveConfig:
    """The driver's habits."""

    cruise_mps: tuple[float, float] = (7.0, 12.0)  # cruise speed drawn per block
    lateral_accel_mps2: float = 1.8  # speed limit in curves: sqrt(a / curvature)
    brake_mps2: float = 1.6  # planned deceleration
    max_accel_mps2: float = 1.5
    junction_stop_share: float = 0.25  # share of junctions with a stop
    stop_dwell_s: tuple[float, float] = (1.5, 4.0)
    stop_before_centre_m: float = 9.0  # stop line distance before the junction centre
    lead_share: float = 0.3  # share of the time a lead car is ahead
    weave_m: float = 0.15  # standard deviation of the lateral weave in the lane
    weave_tau_s: float = 3.0


@dataclass(frozen=True)
class DriveTrace:
    """The simulated drive at 100 Hz."""

    t: FloatArray  # seconds from the start
    x: FloatArray
    y: FloatArray
    yaw: FloatArray
    speed: FloatArray  # m/s
    accel: FloatArray  # m/s^2
    yaw_rate: FloatArray  # rad/s
    steering_wheel_deg: FloatArray  # + left
    throttle: FloatArray  # 0..1
    brake: FloatArray  # 0..1
    s: FloatArray  # distance along the route path (projection of the car)
    lead_s: FloatArray  # route distance of the lead car's rear, NaN when there is none


def speed_envelope(path: RoutePath, cfg: DriveConfig, rng: np.random.Generator) -> FloatArray:
    """Speed the driver would like at each path sample, braking in time for every curve."""
    block = np.floor(path.s / 80.0).astype(np.int64)
    cruise = rng.uniform(*cfg.cruise_mps, size=block.max() + 1)[block]
    # Curvature looked at a few metres ahead and behind, as a driver sees the bend coming.
    k = np.abs(path.curvature)
    width = max(int(6.0 / path.step_m), 1)
    k = np.convolve(k, np.ones(2 * width + 1) / (2 * width + 1), mode="same")
    limit = np.minimum(cruise, np.sqrt(cfg.lateral_accel_mps2 / np.maximum(k, 1e-6)))
    limit = np.maximum(limit, 2.5)
    env = limit.copy()
    step = path.step_m
    for i in range(len(env) - 2, -1, -1):
        env[i] = min(env[i], np.sqrt(env[i + 1] ** 2 + 2 * cfg.brake_mps2 * step))
    envelope: FloatArray = env
    return envelope


def nearest_index(path: RoutePath, x: float, y: float, start: int, window_m: float = 4.0) -> int:
    """The path sample nearest (x, y) within `window_m` ahead of sample `start`: where a car
    that was at `start` a moment ago is now."""
    last = len(path.s) - 1
    window = slice(start, min(start + int(window_m / path.step_m), last + 1))
    d2 = (path.x[window] - x) ** 2 + (path.y[window] - y) ** 2
    return window.start + int(np.argmin(d2))


def pursuit_angle(
    path: RoutePath, i: int, car: Car, offset_m: float = 0.0, line: FloatArray | None = None
) -> float:
    """Pure pursuit: the road-wheel angle that arcs the car at path sample `i` onto the point
    3 m + 0.6 s x speed ahead, shifted `offset_m` to the left of the path, and `line` there
    (per path sample: the way around parked cars, drivelog.sim.parked.passing_line)."""
    look = 3.0 + 0.6 * car.v
    i_t = min(i + int(look / path.step_m), len(path.s) - 1)
    h_t = path.heading[i_t]
    if line is not None:
        offset_m += float(line[i_t])
    tx = path.x[i_t] - np.sin(h_t) * offset_m
    ty = path.y[i_t] + np.cos(h_t) * offset_m
    alpha = wrap(np.arctan2(ty - car.y, tx - car.x) - car.yaw)
    return float(np.arctan2(2 * WHEELBASE_M * np.sin(alpha), look))


def follow_accel(v: float, lead_v: float, gap_m: float, target: float, max_accel: float) -> float:
    """The intelligent driver model's acceleration behind a car `gap_m` ahead (bumper to
    bumper) going `lead_v`, for a wanted speed `target`: 3 m standstill gap, 1.4 s headway."""
    s_star = 3.0 + v * 1.4 + v * (v - lead_v) / (2 * np.sqrt(1.5 * 2.0))
    return float(
        max_accel * (1 - (v / max(target, 0.5)) ** 4 - (max(s_star, 0) / max(gap_m, 0.1)) ** 2)
    )


def pedals(asked_mps2: float, v: float) -> tuple[float, float]:
    """(throttle, brake), each 0..1, of an asked acceleration at speed v: the throttle also
    overcomes the drag; a standing car holds the brake."""
    drag = 0.04 + 0.012 * v
    throttle = clamp((asked_mps2 + drag * 2.0) / 3.0, 0.0, 1.0) if asked_mps2 > -0.2 else 0.0
    brake = clamp(-asked_mps2 / 4.0, 0.0, 1.0) if asked_mps2 < -0.2 or v == 0.0 else 0.0
    if v == 0.0:
        brake = max(brake, 0.3)
    return float(throttle), float(brake)


def simulate_drive(
    path: RoutePath,
    duration_s: float,
    rng: np.random.Generator,
    cfg: DriveConfig | None = None,
    line: FloatArray | None = None,
) -> DriveTrace:
    """Drive `path` for `duration_s` seconds from standstill, on `line` around parked cars."""
    cfg = cfg or DriveConfig()
    dt = 1.0 / CAN_HZ
    n = round(duration_s * CAN_HZ)
    env = speed_envelope(path, cfg, rng)
    # Stop lines: before the junction box; a turn's arc already begins about there.
    stops = [
        (
            j.s_start - (cfg.stop_before_centre_m if j.action == STRAIGHT else 1.0),
            rng.uniform(*cfg.stop_dwell_s),
        )
        for j in path.junctions
        if rng.random() < cfg.junction_stop_share
    ]
    out = {name: np.zeros(n) for name in DriveTrace.__dataclass_fields__}
    car = Car(float(path.x[0]), float(path.y[0]), float(path.heading[0]))
    limits = CarLimits(max_accel_mps2=cfg.max_accel_mps2)
    s_idx = 0
    weave = 0.0
    stop_k, dwell = 0, 0.0
    lead: PaceCar | None = None
    lead_until = 0.0
    next_lead_t = rng.exponential(40.0)
    search = int(4.0 / path.step_m)
    last = len(path.s) - 1
    for k in range(n):
        t = k * dt
        v = car.v
        s_idx = nearest_index(path, car.x, car.y, s_idx)
        s = path.s[s_idx]
        # Steering: pure pursuit to a point ahead, offset by a slow human weave.
        weave += (
            -weave / cfg.weave_tau_s * dt
            + cfg.weave_m * np.sqrt(2 * dt / cfg.weave_tau_s) * rng.normal()
        )
        want = pursuit_angle(path, s_idx, car, weave, line)
        tremor = 0.0004 * rng.normal()
        # Speed: the envelope, the next stop line, and the lead car.
        target = env[s_idx]
        if stop_k < len(stops):
            s_stop, dwell_s = stops[stop_k]
            gap = s_stop - s
            target = min(target, np.sqrt(2 * cfg.brake_mps2 * max(gap - 0.3, 0.0)))
            if gap < 1.0 and v < 0.3:
                dwell += dt
                target = 0.0
                if dwell >= dwell_s:
                    stop_k, dwell = stop_k + 1, 0.0
            elif gap < -2.0:  # passed it (e.g. at standstill behind the lead)
                stop_k, dwell = stop_k + 1, 0.0
        a_cmd = 1.2 * (target - v)
        if lead is None and t >= next_lead_t:
            lead = PaceCar(path, env, s + 25.0, max(v, 4.0), LEAD_MAX_MPS, rng, line)
            lead_until = t + rng.uniform(40.0, 90.0)
        if lead is not None:
            lead.step(dt)
            gap = lead.s - s - PACE_LENGTH_M
            a_cmd = min(a_cmd, follow_accel(v, lead.v, gap, target, cfg.max_accel_mps2))
            if (t > lead_until and gap > 35.0) or lead.s > path.s[-1]:
                lead = None
                next_lead_t = t + rng.exponential(40.0 * (1 - cfg.lead_share) / cfg.lead_share)
        a_cmd = car.step(want, a_cmd, limits, dt, tremor)
        v = car.v
        out["throttle"][k], out["brake"][k] = pedals(a_cmd, v)
        out["t"][k] = t
        out["x"][k], out["y"][k], out["yaw"][k] = car.x, car.y, car.yaw
        out["speed"][k], out["accel"][k], out["yaw_rate"][k] = v, car.accel, car.yaw_rate
        out["steering_wheel_deg"][k] = np.degrees(car.delta) * STEERING_RATIO
        out["s"][k] = s
        out["lead_s"][k] = lead.s if lead is not None else np.nan
        if s_idx >= last - search:
            raise ValueError("the route is too short for the drive; build a longer one")
    return DriveTrace(**out)


class Expert:
    """The synth driver's controls for a route, as a function of the moment (no weave, no
    junction stops): what the safety driver does, and the plan the `expert` baseline drives."""

    def __init__(
        self,
        path: RoutePath,
        seed: int,
        cfg: DriveConfig | None = None,
        line: FloatArray | None = None,
    ) -> None:
        self.path, self.cfg, self.line = path, cfg or DriveConfig(), line
        self.envelope = speed_envelope(path, self.cfg, np.random.default_rng([seed, 0xE7]))

    def controls(self, car: Car, i: int, gap_m: float, lead_v: float) -> tuple[float, float]:
        """(road-wheel angle, acceleration) wanted now, at the route's sample `i`, `gap_m`
        bumper to bumper behind a car going `lead_v` (inf: none)."""
        target = float(self.envelope[i])
        accel = 1.2 * (target - car.v)
        if np.isfinite(gap_m):
            accel = min(accel, follow_accel(car.v, lead_v, gap_m, target, self.cfg.max_accel_mps2))
        return pursuit_angle(self.path, i, car, line=self.line), accel

    def plan(self, car: Car, i: int, gap_m: float, lead_v: float) -> Plan:
        """The same as a plan: the car's speed with the acceleration as its slope."""
        delta, accel = self.controls(car, i, gap_m, lead_v)
        return Plan(car.v, accel, wheel_to_steering(delta), 0.0)
