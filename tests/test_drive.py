"""The car of the synth driver and of closed-loop driving (drivelog.drive)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivelog.config import RouteConfig
from drivelog.drive.car import CAN_HZ, WHEELBASE_M, Car, CarLimits
from drivelog.drive.town import route_commands, town_attempts
from drivelog.synth.route import LEFT, RIGHT, STRAIGHT, reverse_actions, route_through
from drivelog.synth.world import StreetGrid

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


def test_a_route_through_given_turns_makes_them_and_comes_back_on_the_other_lane() -> None:
    grid = StreetGrid(seed=7)
    actions = [STRAIGHT, LEFT, RIGHT, RIGHT, STRAIGHT]
    path = route_through(grid, (0, 0), 0, actions)
    assert [j.action for j in path.junctions] == actions
    turned = np.degrees(path.heading[-1] - path.heading[0])
    assert turned == pytest.approx(sum(j.angle_deg for j in path.junctions), abs=3)
    back = route_through(grid, *reverse_actions((0, 0), 0, actions))
    assert [j.action for j in back.junctions] == [STRAIGHT, LEFT, LEFT, RIGHT, STRAIGHT]
    assert reverse_actions(*reverse_actions((0, 0), 0, actions)) == ((0, 0), 0, actions)
    # Driving on the right: away from junctions, each way is 1.75 m (half a lane) right of the
    # street's centre line, so the two are one lane width apart.
    for p in (path, back):
        lat_h, lat_v = grid.lateral(p.x, p.y)
        on_street = np.minimum(np.abs(lat_h), np.abs(lat_v))
        away = np.ones(len(p.s), dtype=bool)
        for j in p.junctions:
            away &= np.hypot(p.x - j.x, p.y - j.y) > 15
        assert np.allclose(on_street[away], grid.lane_width_m / 2, atol=0.01)
    nearest = np.min(np.hypot(back.x[::40, None] - path.x, back.y[::40, None] - path.y), axis=1)
    assert np.median(nearest) == pytest.approx(grid.lane_width_m, abs=0.05)


def test_the_town_has_two_routes_of_a_kilometre_each_way_with_many_turns() -> None:
    attempts = town_attempts()
    assert [a.name for a in attempts] == ["A-forward", "A-back", "B-forward", "B-back"]
    for attempt in attempts:
        assert 900 < attempt.path.s[-1] < 1200
        assert sum(j.action != STRAIGHT for j in attempt.path.junctions) >= 4
    assert town_attempts()[0].path.s[-1] == attempts[0].path.s[-1]  # seeded


def test_route_commands_follow_annotate_routes_rule_on_the_routes_turns() -> None:
    cfg = RouteConfig()
    path = route_through(StreetGrid(seed=7), (0, 0), 0, [STRAIGHT, LEFT, STRAIGHT, RIGHT])
    command = route_commands(path, cfg)
    for junction in (j for j in path.junctions if j.action != STRAIGHT):
        arc = (path.s >= junction.s_start) & (path.s <= junction.s_end)
        middle = path.s == path.s[arc][len(path.s[arc]) // 2]
        assert command[middle] == junction.action  # inside every turn: its command
        before = np.abs(path.s - (junction.s_start - cfg.lookahead_m + 3)).argmin()
        assert command[before] == junction.action  # and from its look-ahead on
    assert command[0] == command[-1] == STRAIGHT
