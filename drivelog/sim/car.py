"""The car that the synth driver drives and that a policy drives closed loop: a kinematic
bicycle stepped at 100 Hz (the CAN rate), with the actuators' limits; and the low-level
controller that follows a policy's motion plan.

The driver (human-like, scripted or a policy's controller) asks for a road-wheel angle and an
acceleration; the car turns its wheels no faster than `steer_rate_rps`, never past
`max_steer_rad`, and reaches the asked acceleration through a first-order lag (drivetrain and
brakes), within `max_accel_mps2` and `max_brake_mps2`. It does not roll backwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

CAN_HZ = 100.0
WHEELBASE_M = 2.7
STEERING_RATIO = 15.0  # steering-wheel angle / road-wheel angle
#: The steering unit of synth logs and of a plan: 1 at this steering-wheel angle, + left.
STEERING_FULL_SCALE_DEG = 450.0


@dataclass(frozen=True)
class CarLimits:
    """What the actuators can do."""

    steer_rate_rps: float = 0.6  # road-wheel angle rate (9 degrees/s at the steering wheel x 15)
    max_steer_rad: float = 0.55  # road-wheel lock (a 4.4 m turning radius at 2.7 m wheelbase)
    max_accel_mps2: float = 1.5
    max_brake_mps2: float = 4.0
    accel_lag_s: float = 0.3  # time constant from asked to achieved acceleration


@dataclass
class Car:
    """The car's state: pose (rear axle, metres and radians), speed, acceleration, wheel angle."""

    x: float
    y: float
    yaw: float
    v: float = 0.0
    accel: float = 0.0
    delta: float = 0.0  # road-wheel angle, + left
    yaw_rate: float = 0.0

    def step(
        self,
        want_delta: float,
        want_accel: float,
        limits: CarLimits,
        dt: float,
        steer_noise: float = 0.0,
    ) -> float:
        """Advance by `dt` towards the asked wheel angle and acceleration; returns the
        acceleration asked of the drivetrain, after its limits. `steer_noise` is added to the
        wheel angle's change (a human hand's tremor)."""
        rate = limits.steer_rate_rps * dt
        self.delta += clamp(want_delta - self.delta, -rate, rate) + steer_noise
        self.delta = clamp(self.delta, -limits.max_steer_rad, limits.max_steer_rad)
        asked = clamp(want_accel, -limits.max_brake_mps2, limits.max_accel_mps2)
        self.accel += (asked - self.accel) * dt / limits.accel_lag_s
        self.v = max(self.v + self.accel * dt, 0.0)
        if self.v == 0.0:
            self.accel = max(self.accel, 0.0)
        self.yaw_rate = self.v / WHEELBASE_M * np.tan(self.delta)
        self.x += self.v * np.cos(self.yaw) * dt
        self.y += self.v * np.sin(self.yaw) * dt
        self.yaw += self.yaw_rate * dt
        return asked


def steering_to_wheel(steering: float) -> float:
    """Road-wheel angle (rad) of a steering value in the profile's unit."""
    return float(np.radians(steering * STEERING_FULL_SCALE_DEG / STEERING_RATIO))


def wheel_to_steering(delta: float) -> float:
    return float(np.degrees(delta) * STEERING_RATIO / STEERING_FULL_SCALE_DEG)


@dataclass(frozen=True)
class Plan:
    """A policy's motion plan at a frame: values and slopes per second of speed (m/s) and of
    steering (1 at `STEERING_FULL_SCALE_DEG` of steering wheel, + left). The model's output."""

    speed: float
    speed_slope: float
    steering: float
    steering_slope: float

    def action(self) -> NDArray[np.float64]:
        """The plan as the environment's action: its four numbers, in this order."""
        return np.array([self.speed, self.speed_slope, self.steering, self.steering_slope])


def track(plan: Plan, since_s: float, car: Car, gain: float) -> tuple[float, float]:
    """The low-level controller: (road-wheel angle, acceleration) that follow the plan's line
    `since_s` after its frame: the wheel to the plan's steering then, and the plan's speed slope
    plus `gain` times the gap between the plan's speed then and the car's."""
    steering = plan.steering + plan.steering_slope * since_s
    speed = plan.speed + plan.speed_slope * since_s
    return steering_to_wheel(steering), plan.speed_slope + gain * (speed - car.v)


def wrap(angle: float) -> float:
    """An angle in [-pi, pi)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def clamp(value: float, low: float, high: float) -> float:
    """np.clip of one number, the same value, without NumPy's per-call cost (the loops clamp
    several numbers every 100 Hz tick)."""
    return float(min(max(value, low), high))
