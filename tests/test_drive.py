"""The car of the synth driver and of closed-loop driving (drivelog.drive)."""

from __future__ import annotations

import math

import pytest

from drivelog.drive.car import CAN_HZ, WHEELBASE_M, Car, CarLimits

DT = 1 / CAN_HZ
LIMITS = CarLimits()


def test_the_wheels_turn_no_faster_than_the_steering_rate_and_stop_at_the_lock() -> None:
    car = Car(0.0, 0.0, 0.0)
    car.step(1.0, 0.0, LIMITS, DT)
    assert car.delta == pytest.approx(LIMITS.steer_rate_rps * DT)
    for _ in range(int(2 * CAN_HZ)):
        car.step(1.0, 0.0, LIMITS, DT)
    assert car.delta == LIMITS.max_steer_rad
    car.step(-1.0, 0.0, LIMITS, DT)
    assert car.delta == pytest.approx(LIMITS.max_steer_rad - LIMITS.steer_rate_rps * DT)


def test_acceleration_follows_the_ask_with_its_lag_within_the_limits() -> None:
    car = Car(0.0, 0.0, 0.0)
    asked = car.step(0.0, 10.0, LIMITS, DT)
    assert asked == LIMITS.max_accel_mps2
    for _ in range(round(LIMITS.accel_lag_s * CAN_HZ) - 1):
        car.step(0.0, 10.0, LIMITS, DT)
    # A first-order lag reaches 1 - 1/e of a step after one time constant (here, discretely).
    assert car.accel == pytest.approx(LIMITS.max_accel_mps2 * (1 - 1 / math.e), rel=0.02)
    assert car.step(0.0, -99.0, LIMITS, DT) == -LIMITS.max_brake_mps2


def test_the_car_stops_and_does_not_roll_backwards() -> None:
    car = Car(0.0, 0.0, 0.0, v=1.0)
    for _ in range(int(5 * CAN_HZ)):
        car.step(0.0, -4.0, LIMITS, DT)
    assert car.v == 0.0 and car.accel >= 0.0
    assert 0.0 < car.x < 1.0


def test_a_held_wheel_angle_drives_the_bicycle_models_circle() -> None:
    delta = 0.2
    car = Car(0.0, 0.0, 0.0, v=5.0, delta=delta)
    for _ in range(int(20 * CAN_HZ)):
        car.step(delta, 0.0, LIMITS, DT)
    radius = WHEELBASE_M / math.tan(delta)
    centre = (0.0, radius)  # a left turn from the origin heading east
    assert math.hypot(car.x - centre[0], car.y - centre[1]) == pytest.approx(radius, rel=0.01)
    assert car.yaw_rate == pytest.approx(5.0 / radius)
