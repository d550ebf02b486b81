"""The car of the synth driver and of closed-loop driving (drivelog.drive)."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivelog.config import RouteConfig
from drivelog.drive.referee import AttemptResult, Intervention, drive_attempt, turn_spans
from drivelog.drive.results import attempt_from_json, attempt_to_json, results_table
from drivelog.drive.scores import (
    m_per_intervention_figure,
    per_intervention,
    scores,
    success_rate,
)
from drivelog.routes import LEFT, RIGHT, STRAIGHT
from drivelog.sim.car import CAN_HZ, WHEELBASE_M, Car, CarLimits, Plan
from drivelog.sim.driver import Expert, nearest_index
from drivelog.sim.env import LoopConfig
from drivelog.sim.route import RoutePath, reverse_actions, route_through
from drivelog.sim.safety import INTERVENTIONS, SafetyConfig, Situation, takeover
from drivelog.sim.town import Attempt, route_commands, town_attempts
from drivelog.sim.world import StreetGrid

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


def test_a_towns_routes_turn_at_a_training_drives_odds_where_asked() -> None:
    def turning(share: float | None) -> float:
        junctions = [
            j
            for town in range(40)
            for a in town_attempts(town, turn_share=share)[::2]
            for j in a.path.junctions
        ]
        return sum(j.action != STRAIGHT for j in junctions) / len(junctions)

    # The test routes turn at 60 % of junctions, a training drive's (synth's 0.5) at half.
    assert turning(None) == pytest.approx(0.6, abs=0.04)
    assert turning(0.5) == pytest.approx(0.5, abs=0.04)
    assert turning(0.0) == 0.0
    assert town_attempts(turn_share=None)[0].path.s[-1] == town_attempts()[0].path.s[-1]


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


# The referee: the safety driver and the loop, before any policy's score means anything.


class ExpertPolicy:
    """The synth driver through the loop, as a policy (plans at 15 Hz, with the latency); on
    `path` if given, else on the attempt's route."""

    def __init__(
        self,
        path: RoutePath,
        own_path: bool = False,
        ignore_standing_car: bool = False,
        ignore_pace_car: bool = False,
    ):
        self.expert, self.path, self.own, self.i = Expert(path, 0), path, own_path, 0
        self.ignore_standing, self.ignore_all = ignore_standing_car, ignore_pace_car

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        car, i, gap, lead_v = (
            info["car"],
            info["route_index"],
            info["lead_gap_m"],
            info["lead_speed"],
        )
        if self.own:
            i = self.i = nearest_index(self.path, car.x, car.y, self.i)
        if self.ignore_all or (self.ignore_standing and lead_v < 0.05):
            gap = float("inf")
        return self.expert.plan(car, i, gap, lead_v)


class SteerStraight:
    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        return Plan(7.0, 0.0, 0.0, 0.0)


class Bias(ExpertPolicy):
    """The expert, with the steering wheel held `bias` to one side between two distances."""

    def __init__(self, path: RoutePath, between_m: tuple[float, float], bias: float) -> None:
        super().__init__(path)
        self.between, self.bias = between_m, bias

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        plan = super().plan(observation, info)
        inside = self.between[0] <= info["route_s"] <= self.between[1]
        return replace(plan, steering=plan.steering + self.bias) if inside else plan


class Switching:
    """One policy until the safety driver first takes over, then another."""

    def __init__(self, first: ExpertPolicy, then: ExpertPolicy) -> None:
        self.first, self.then, self.last_t = first, then, 0.0

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        if info["t"] - self.last_t > 0.2:  # frames stopped: the safety driver drove meanwhile
            self.first = self.then
        self.last_t = info["t"]
        return self.first.plan(observation, info)


@pytest.fixture(scope="module")
def expert_drives() -> dict[bool, list[AttemptResult]]:
    """The synth driver through the loop on every attempt of the test town, without the pace
    car and behind it."""
    return {
        traffic: [
            drive_attempt(a, ExpertPolicy(a.path), LoopConfig(traffic=traffic))
            for a in town_attempts()
        ]
        for traffic in (False, True)
    }


@pytest.fixture(scope="module")
def straight_drives() -> list[AttemptResult]:
    return [drive_attempt(a, SteerStraight()) for a in town_attempts()]


@pytest.mark.parametrize("traffic", [False, True], ids=["manoeuvres", "traffic"])
def test_the_synth_driver_through_the_loop_completes_every_attempt_untouched(
    traffic: bool, expert_drives: dict[bool, list[AttemptResult]]
) -> None:
    for attempt, result in zip(town_attempts(), expert_drives[traffic], strict=True):
        assert result.completed and result.interventions == [], attempt.name
        assert result.distance_m > 900
        turns = [j for j in attempt.path.junctions if j.action != STRAIGHT]
        assert result.turns == [(j.action, True) for j in turns]
        assert (len(result.stops) > 0 and all(result.stops)) if traffic else not result.stops


def test_steering_straight_fails_early_on_the_road_and_at_turns(
    straight_drives: list[AttemptResult],
) -> None:
    for attempt, result in zip(town_attempts(), straight_drives, strict=True):
        kinds = {INTERVENTIONS[i.kind] for i in result.interventions}
        assert len(result.interventions) == 5 and not result.completed, attempt.name
        assert kinds <= {"road_position", "disobeyed_navigation", "failed_manoeuvre"}
        assert result.distance_m < 300


TEST_ROUTE = [STRAIGHT, STRAIGHT, LEFT, STRAIGHT, STRAIGHT]


def test_a_car_steered_over_the_kerb_is_one_road_position_intervention() -> None:
    path = route_through(StreetGrid(seed=7), (0, 0), 0, TEST_ROUTE)
    between = (30.0, 40.0)  # in the first block, away from any junction
    result = drive_attempt(Attempt("T", "forward", path), Bias(path, between, -0.2))
    assert [INTERVENTIONS[i.kind] for i in result.interventions] == ["road_position"]
    assert 30 < result.interventions[0].s_m < 50 and result.completed


def test_a_right_turn_on_a_left_command_is_one_disobeyed_navigation() -> None:
    grid = StreetGrid(seed=7)
    path = route_through(grid, (0, 0), 0, TEST_ROUTE)
    wrong = route_through(grid, (0, 0), 0, [STRAIGHT, STRAIGHT, RIGHT, STRAIGHT, STRAIGHT])
    policy = Switching(ExpertPolicy(wrong, own_path=True), ExpertPolicy(path))
    result = drive_attempt(Attempt("T", "forward", path), policy)
    assert [INTERVENTIONS[i.kind] for i in result.interventions] == ["disobeyed_navigation"]
    left = path.junctions[2]
    assert left.s_start - 15 < result.interventions[0].s_m < left.s_end
    assert result.turns == [(LEFT, False)] and result.completed


def test_not_braking_behind_the_standing_pace_car_is_a_dynamic_vehicle_intervention() -> None:
    attempt = town_attempts()[0]
    policy = ExpertPolicy(attempt.path, ignore_standing_car=True)
    result = drive_attempt(attempt, policy, LoopConfig(traffic=True))
    kinds = [INTERVENTIONS[i.kind] for i in result.interventions]
    assert kinds and set(kinds) == {"dynamic_vehicle"}
    assert result.stops and not any(result.stops)


def test_a_car_that_never_brakes_for_the_pace_car_fails_every_stop_it_meets() -> None:
    """The stop is scored from the moment the pace car starts to slow: a car that does not
    slow with it is taken over before the pace car stands, and that stop counts as failed
    (scored only once the pace car stood, it was never counted)."""
    attempt = town_attempts()[0]
    policy = ExpertPolicy(attempt.path, ignore_pace_car=True)
    result = drive_attempt(attempt, policy, LoopConfig(traffic=True))
    kinds = [INTERVENTIONS[i.kind] for i in result.interventions]
    assert kinds and set(kinds) == {"dynamic_vehicle"}  # a moving car, too, is a vehicle
    assert len(result.stops) >= 2 and not any(result.stops)
    assert scores([result])["success"]["stop_car"]["rate"] == 0.0


def test_the_loops_commands_come_on_at_the_configured_onset_before_each_turn() -> None:
    """A policy trained on commands that come on 5 m before a turn gets them 5 m before it."""
    path = route_through(StreetGrid(seed=7), (0, 0), 0, TEST_ROUTE)
    left = path.junctions[2]

    class Recording(ExpertPolicy):
        def __init__(self, path: RoutePath) -> None:
            super().__init__(path)
            self.seen: list[tuple[float, int]] = []

        def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
            self.seen.append((float(info["route_s"]), observation["command"]))
            return super().plan(observation, info)

    first = {}
    for onset in (20.0, 5.0):
        policy = Recording(path)
        drive_attempt(Attempt("T", "forward", path), policy, LoopConfig(command_onset_m=onset))
        first[onset] = min(s for s, command in policy.seen if command == LEFT)
    # Onsets count from the turn that annotate-routes finds (where a tenth of its heading change
    # is done, a little into the arc), so the two differ by 15 m wherever that lies.
    assert first[5.0] - first[20.0] == pytest.approx(15.0, abs=1.0)
    assert left.s_start - 5.0 < first[5.0] < left.s_end


def test_the_same_attempt_gives_the_same_result_bit_for_bit() -> None:
    attempt = town_attempts()[2]
    one, two = (drive_attempt(attempt, SteerStraight(), LoopConfig(traffic=True)) for _ in "ab")
    assert one == two


def test_without_traffic_or_parked_cars_every_seed_of_an_attempt_drives_alike() -> None:
    """The premise of scoring trials: until its first takeover a policy meets the same
    situation whatever the seed (which draws only the expert's speeds after a takeover, the
    pace car's stops and the parked cars), so it drives the same line, bit for bit; with
    parked cars each seed meets its own."""
    attempt = town_attempts()[2]

    def until_takeover(seed: int, cfg: LoopConfig) -> AttemptResult:
        result = drive_attempt(attempt, SteerStraight(), cfg, seed)
        engaged = np.asarray(result.trace["engaged"]) == 1
        first_off = int(np.argmin(engaged)) if not engaged.all() else engaged.size
        result.trace = {k: v[:first_off] for k, v in result.trace.items()}
        return result

    zero, one = (until_takeover(seed, LoopConfig()) for seed in (0, 1))
    assert len(zero.trace["y"]) > 100 and zero.trace.keys() == one.trace.keys()
    assert all(np.array_equal(zero.trace[k], one.trace[k], equal_nan=True) for k in zero.trace)
    parked = [until_takeover(seed, LoopConfig(parked_cars_per_km=20.0)) for seed in (0, 1)]
    assert parked[0].parked_m and parked[0].parked_m != parked[1].parked_m


def test_scores_count_trials_a_repeat_of_an_attempt_once() -> None:
    """Two seeds of A-forward without traffic or parked cars are one trial: scored once (the
    first), the second a repeat; behind the pace car, or among parked cars, each is a trial."""
    first = AttemptResult("A-forward", False, 100.0, 80.0, turns=[(LEFT, True), (RIGHT, False)])
    again = replace(first, turns=[(LEFT, True), (RIGHT, True)])
    back = replace(first, name="A-back", turns=[(LEFT, False)])
    s = scores([first, back, again])
    assert s["repeats"] == 1 and s["attempts"]["manoeuvres"] == {"A": 2}
    assert s["success"]["left"]["n"] == 2 and s["success"]["right"]["rate"] == 0.0
    assert s["distance_m"]["manoeuvres"] == 200.0
    for other in (replace(first, traffic=True), replace(first, parked_m=[50.0])):
        counted = scores([other, replace(other, turns=again.turns)])
        assert counted["repeats"] == 0 and counted["success"]["right"]["n"] == 2


def test_an_attempt_record_reads_back_as_its_result_without_the_series() -> None:
    """attempt_to_json keeps every field but the 100 Hz series and the plans, names each
    intervention's type beside its code, and attempt_from_json reads it back."""
    stop = Intervention(12.5, 140.0, INTERVENTIONS.index("failed_manoeuvre"), 3.0, 4.0, LEFT)
    result = AttemptResult(
        "B-back",
        True,
        300.0,
        250.0,
        [stop],
        [(LEFT, False)],
        [True],
        False,
        61.0,
        parked_m=[55.0],
        trace={"x": [0.0, 1.0]},
        plans={"speed": [1.0]},
        expert={"speed": [2.0]},
    )
    record = json.loads(json.dumps(attempt_to_json(result, seed=3)))
    assert record["seed"] == 3 and record["interventions"][0]["type"] == "failed_manoeuvre"
    assert not {"trace", "plans", "expert"} & record.keys()
    assert attempt_from_json(record) == replace(result, trace={}, plans={}, expert={})


@pytest.mark.parametrize(
    ("lateral", "turned_deg", "action", "expected"),
    [
        (0.5, 0.0, None, None),
        (-1.0, 0.0, None, "road_position"),  # a wheel over the kerb
        (1.0, 0.0, None, "road_position"),  # over the centre line
        (1.0, 0.0, STRAIGHT, "road_position"),  # through a junction, off the lane
        (1.0, 40.0, STRAIGHT, "disobeyed_navigation"),  # turned on straight
        (-1.0, -40.0, LEFT, "disobeyed_navigation"),  # right on left
        (-1.0, 0.0, LEFT, "disobeyed_navigation"),  # straight on at a left turn (outside)
        (1.0, 0.0, LEFT, "failed_manoeuvre"),  # cut the left turn's corner (inside)
        (-1.0, 50.0, LEFT, "failed_manoeuvre"),  # turned left, too wide
        (1.0, -30.0, RIGHT, "failed_manoeuvre"),
    ],
)
def test_each_situation_gets_its_intervention(
    lateral: float, turned_deg: float, action: int | None, expected: str | None
) -> None:
    s = Situation(lateral, 0.0, np.radians(turned_deg), action, float("inf"), 0.0, False)
    kind = takeover(s, SafetyConfig())
    assert (INTERVENTIONS[kind] if kind is not None else None) == expected


@pytest.mark.parametrize(
    ("gap", "closing", "standing", "expected"),
    [
        (10.0, 5.0, False, None),  # 2 s to collision
        (6.0, 5.0, False, "dynamic_vehicle"),  # 1.2 s to the moving car
        (6.0, 5.0, True, "dynamic_vehicle"),  # not stopping behind the standing car
        (0.5, 0.0, False, "dynamic_vehicle"),  # too close
        (45.0, 0.0, False, "dynamic_vehicle"),  # fell behind
        (45.0, 0.0, True, None),  # stopping well behind a standing car is fine
    ],
)
def test_a_close_call_with_the_pace_car_moving_or_standing_is_a_dynamic_vehicle(
    gap: float, closing: float, standing: bool, expected: str | None
) -> None:
    kind = takeover(Situation(0.0, 0.0, 0.0, None, gap, closing, standing), SafetyConfig())
    assert (INTERVENTIONS[kind] if kind is not None else None) == expected


def test_metres_per_intervention_and_its_interval_by_hand() -> None:
    ten = per_intervention(1000.0, 10)
    assert ten["value"] == 100.0
    assert ten["low"] == pytest.approx(2000 / 36.7807, rel=1e-4)  # chi2(0.975; 22)
    assert ten["high"] == pytest.approx(2000 / 9.59078, rel=1e-4)  # chi2(0.025; 20)
    none = per_intervention(1000.0, 0)
    assert none["value"] is None and none["high"] is None
    assert none["low"] == pytest.approx(1000 / 3.68888, rel=1e-4)  # the rule of three
    assert per_intervention(0.0, 0)["low"] is None


def test_m_per_intervention_as_one_number_is_the_distance_where_none_came() -> None:
    def score(distance: float, count: int) -> dict:
        figure = per_intervention(distance, count)
        return {
            "distance_m": {"manoeuvres": distance},
            "m_per_intervention": {"manoeuvres": figure},
        }

    assert m_per_intervention_figure(score(1000.0, 10)) == 100.0
    assert m_per_intervention_figure(score(1000.0, 0)) == 1000.0  # a lower bound
    assert m_per_intervention_figure(score(0.0, 0)) is None  # drove nowhere


def test_the_interval_covers_the_true_rate_95_times_in_100() -> None:
    rng = np.random.default_rng(0)
    true_m, distance = 150.0, 2000.0
    covered = []
    for count in rng.poisson(distance / true_m, size=4000):
        m = per_intervention(distance, int(count))
        covered.append(m["low"] <= true_m <= (m["high"] or np.inf))
    assert np.mean(covered) >= 0.95  # exact intervals are conservative


def test_success_rates_carry_their_n_and_wilson_interval() -> None:
    eight = success_rate([True] * 8 + [False] * 2)
    assert eight["rate"] == 0.8 and eight["n"] == 10
    assert eight["low"] == pytest.approx(0.4902, abs=1e-4)
    assert eight["high"] == pytest.approx(0.9433, abs=1e-4)
    assert success_rate([])["rate"] is None


def test_the_expert_scores_perfectly_and_steering_straight_badly(
    expert_drives: dict[bool, list[AttemptResult]], straight_drives: list[AttemptResult]
) -> None:
    expert = scores(expert_drives[False] + expert_drives[True])
    assert expert["attempts"] == {
        "manoeuvres": {"A": 2, "B": 2},
        "traffic_follow": {"A": 2, "B": 2},
    }
    assert all(c["rate"] == 1.0 and c["n"] == 4 for c in expert["completed"].values())
    assert expert["interventions"]["total"] == 0
    assert all(m["value"] is None for m in expert["m_per_intervention"].values())
    assert expert["m_per_intervention"]["manoeuvres"]["low"] > 1000
    assert all(s["rate"] == 1.0 and s["n"] > 5 for s in expert["success"].values())
    straight = scores(straight_drives)
    assert straight["interventions"]["total"] == 20
    assert straight["completed"]["manoeuvres"]["rate"] == 0.0
    assert straight["attempts"]["traffic_follow"] == {}
    assert straight["m_per_intervention"]["manoeuvres"]["value"] < 40
    assert straight["m_per_intervention"]["manoeuvres"]["high"] < 80


class Parked:
    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        return Plan(0.0, 0.0, 0.0, 0.0)


def test_a_policy_that_never_moves_the_car_stalls_and_each_stall_is_an_intervention() -> None:
    """A stall is the safety driver's takeover of its own type: it counts in metres per
    intervention and in the completion rate (before, it ended the attempt and counted nowhere)."""
    cfg = LoopConfig()
    result = drive_attempt(town_attempts()[0], Parked(), cfg)
    assert result.stalled and not result.completed
    kinds = [INTERVENTIONS[i.kind] for i in result.interventions]
    # Between stalls, a hand-back at speed with the wheels held straight may drift off the lane.
    assert (
        len(kinds) == 5 and kinds.count("stall") >= 4 and set(kinds) <= {"stall", "road_position"}
    )
    first = result.interventions[0]
    assert first.t == pytest.approx(cfg.stall_s, abs=0.1) and first.s_m < 1.0
    # The safety driver drives on after each: the next stall is farther along the route.
    assert all(b.s_m > a.s_m + 15 for a, b in itertools.pairwise(result.interventions))
    s = scores([result])
    assert s["interventions"]["by_type"]["stall"] == kinds.count("stall")
    # Each counted once more, under the route command where it happened.
    by_command = s["interventions"]["by_command"]
    assert set(by_command) == {"straight", "left", "right"}
    assert sum(c["stall"] for c in by_command.values()) == kinds.count("stall")
    assert sum(sum(c.values()) for c in by_command.values()) == len(kinds)
    assert by_command["straight"]["stall"] == sum(
        INTERVENTIONS[i.kind] == "stall" and i.command == 0 for i in result.interventions
    )
    table = results_table({"parked": s})
    assert "| parked | straight | " in table and "route command where they happened" in table
    assert s["m_per_intervention"]["manoeuvres"]["value"] < 20  # braking after each hand-back
    assert s["completed"]["manoeuvres"]["rate"] == 0.0


def test_a_policy_that_stops_for_good_after_a_while_is_taken_over_as_a_stall() -> None:
    """The policy that stops before a hard junction loses what it would have lost there."""
    attempt = town_attempts()[0]
    policy = Switching(ExpertPolicy(attempt.path), ExpertPolicy(attempt.path))

    class StopsAt:
        def __init__(self, s_m: float) -> None:
            self.s_m = s_m

        def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
            if info["route_s"] < self.s_m:
                return policy.plan(observation, info)
            return Plan(0.0, -3.0, 0.0, 0.0)

    result = drive_attempt(attempt, StopsAt(200.0), LoopConfig(max_interventions=1))
    assert [INTERVENTIONS[i.kind] for i in result.interventions] == ["stall"]
    assert 190 < result.interventions[0].s_m < 220 and not result.completed


def test_a_takeover_under_a_turns_command_before_its_zone_fails_that_turn() -> None:
    """The turn is judged from the moment its command comes on: a takeover between the
    command's onset and the junction's zone fails it (before, the turn left N)."""
    path = route_through(StreetGrid(seed=7), (0, 0), 0, TEST_ROUTE)
    left = path.junctions[2]
    cfg = LoopConfig()
    onset, zone = turn_spans(path, route_commands(path), cfg.safety)[2][0], left.s_start - 12
    assert onset < zone - 5
    between = (onset - 4.0, onset + 1.0)
    result = drive_attempt(Attempt("T", "forward", path), Bias(path, between, -0.3), cfg)
    assert [INTERVENTIONS[i.kind] for i in result.interventions] == ["road_position"]
    assert onset <= result.interventions[0].s_m < zone
    assert result.interventions[0].command == LEFT
    assert result.turns == [(LEFT, False)] and result.completed


def test_the_last_intervention_inside_a_turn_fails_the_turn() -> None:
    """A turn the attempt ends in is a failed turn, not one left out of N: steering straight
    on the left turn ends an attempt of one intervention there."""
    path = route_through(StreetGrid(seed=7), (0, 0), 0, TEST_ROUTE)
    left = path.junctions[2]
    one = LoopConfig(max_interventions=1)
    result = drive_attempt(Attempt("T", "forward", path), SteerStraight(), one)
    [intervention] = result.interventions
    assert INTERVENTIONS[intervention.kind] == "disobeyed_navigation"
    assert left.s_start <= intervention.s_m <= left.s_end and not result.completed
    assert result.turns == [(LEFT, False)]


def test_an_attempts_map_and_the_summary_figure_draw_from_plain_numbers(tmp_path: Path) -> None:
    """The closed loop's pictures (issue 36, item 7) from hand-made numbers: a map with both
    drivers and two intervention types, and a summary with and without interventions."""
    from drivelog.sim.safety import INTERVENTIONS
    from pipelines.figures import attempt_map, drive_summary

    t = np.linspace(0, 1, 200)
    trace = {"x": 100 * t, "y": 10 * np.sin(6 * t), "engaged": (t < 0.5) | (t > 0.7)}
    marks = [(50.0, 1.0, 1), (80.0, -2.0, 3)]
    attempt_map((100 * t, 0 * t), trace, marks, INTERVENTIONS, "A-forward", tmp_path / "a.png")
    assert (tmp_path / "a.png").read_bytes().startswith(b"\x89PNG")
    interval = {"value": 120.0, "low": 60.0, "high": 240.0}
    none = {"value": None, "low": 300.0, "high": None}
    results = {
        name: {
            "m_per_intervention": {
                "manoeuvres": interval,
                "lane_following": none,
                "traffic_follow": {"value": None, "low": None, "high": None},
            },
            "interventions": {"by_type": {k: n for k in INTERVENTIONS}},
        }
        for name, n in (("expert", 0), ("sv", 2))
    }
    drive_summary(results, INTERVENTIONS, tmp_path / "summary.png")
    assert (tmp_path / "summary.png").read_bytes().startswith(b"\x89PNG")
