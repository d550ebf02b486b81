"""The referee's own check: the expert, made worse step by step in one way at a time, scores no
better at each step, and fails with the intervention type that its fault calls for.

Four faults: a drifting hand on the wheel (a slow random offset on the steering, growing in
size), a late driver (extra latency, growing), a driver who ignores a growing share of its turns
(the same turns and more at each step: it holds the wheel straight from the command's onset to
the junction zone's end), and a driver who does not brake for the pace car (first for the
standing car, then for the car at all). Each runs on route A both ways; a step is "no better"
when it has at least as many interventions per kilometre driven and, for the turn and the pace
car faults, no higher a turn or stop success rate.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from drivelog.drive.referee import Policy, drive_attempt, turn_spans
from drivelog.drive.scores import scores
from drivelog.sim.car import Plan
from drivelog.sim.env import LoopConfig
from drivelog.sim.route import RoutePath
from drivelog.sim.safety import INTERVENTIONS, SafetyConfig
from drivelog.sim.town import route_commands, town_attempts
from tests.test_drive import ExpertPolicy

FRAME_HZ = 15


class Drifting:
    """The expert with a slowly wandering offset on its steering: an Ornstein-Uhlenbeck
    process of standard deviation `sigma` (the profile's steering unit) and a 1 s time
    constant, seeded, so that each step scales the very same wander."""

    def __init__(self, path: RoutePath, sigma: float) -> None:
        self.sigma, self.offset = sigma, 0.0
        self.rng = np.random.default_rng(0)
        self.keep = float(np.exp(-1.0 / FRAME_HZ))

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        shock = float(self.rng.standard_normal()) * np.sqrt(1 - self.keep**2)
        self.offset = self.keep * self.offset + self.sigma * shock
        plan = info["expert"]
        return replace(plan, steering=plan.steering + self.offset)


class Late:
    """The expert's plan from `lag_s` earlier (whole frames), on top of the loop's latency."""

    def __init__(self, path: RoutePath, lag_s: float) -> None:
        self.plans: deque[Plan] = deque(maxlen=round(lag_s * FRAME_HZ) + 1)

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        self.plans.append(info["expert"])
        return self.plans[0]


class IgnoresTurns:
    """The expert, holding the wheel straight through a `share` of its turns: the first of a
    seeded order of the route's turns, so that a larger share ignores the same turns and more."""

    def __init__(self, path: RoutePath, share: float) -> None:
        spans = turn_spans(path, route_commands(path), SafetyConfig())
        order = np.random.default_rng(0).permutation(sorted(spans))
        self.ignored = [spans[int(k)] for k in order[: round(share * len(order))]]

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        plan = info["expert"]
        s = info["route_s"]
        if any(start <= s <= end for start, end in self.ignored):
            return replace(plan, steering=0.0, steering_slope=0.0)
        return plan


Make = Callable[[RoutePath], Policy]


def _drive(make: Make, traffic: bool = False) -> dict[str, Any]:
    attempts = town_attempts()[:2]  # route A, both ways
    return scores([drive_attempt(a, make(a.path), LoopConfig(traffic=traffic)) for a in attempts])


def _per_km(s: dict[str, Any], group: str) -> float:
    return 1000 * sum(s["interventions"]["by_type"].values()) / max(s["distance_m"][group], 1.0)


def _turn_rate(s: dict[str, Any]) -> float:
    left, right = s["success"]["left"], s["success"]["right"]
    taken = (left["rate"] or 0) * left["n"] + (right["rate"] or 0) * right["n"]
    return taken / max(left["n"] + right["n"], 1)


FAULTS: dict[str, tuple[list[Make], str]] = {
    "drift": (
        [lambda p, sigma=sigma: Drifting(p, sigma) for sigma in (0.0, 0.05, 0.1, 0.3)],
        "road_position",
    ),
    "latency": (
        [lambda p, lag=lag: Late(p, lag) for lag in (0.0, 0.3, 0.4, 0.6)],
        "road_position",
    ),
    "ignored turns": (
        [lambda p, share=share: IgnoresTurns(p, share) for share in (0.0, 0.25, 0.5, 1.0)],
        "disobeyed_navigation",
    ),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_the_expert_made_worse_scores_no_better_at_each_step(fault: str) -> None:
    makes, expected = FAULTS[fault]
    steps = [_drive(make) for make in makes]
    per_km = [_per_km(s, "manoeuvres") for s in steps]
    assert per_km[0] == 0.0 and per_km[-1] > 0.0, per_km  # the expert is perfect, the worst not
    assert all(b >= a for a, b in itertools.pairwise(per_km)), per_km
    if fault == "ignored turns":
        rates = [_turn_rate(s) for s in steps]
        assert rates[0] == 1.0 and rates[-1] == 0.0, rates
        assert all(b <= a for a, b in itertools.pairwise(rates)), rates
    worst = steps[-1]["interventions"]["by_type"]
    assert max(INTERVENTIONS, key=lambda kind: worst[kind]) == expected, worst


def test_the_expert_that_brakes_less_for_the_pace_car_scores_no_better() -> None:
    """Braking for the pace car, then not for the standing car, then not for the car at all:
    fewer stops made and more interventions behind it, each of them dynamic_vehicle."""
    flags: list[dict[str, bool]] = [
        {},
        {"ignore_standing_car": True},
        {"ignore_pace_car": True},
    ]
    steps = [_drive(lambda p, f=f: ExpertPolicy(p, **f), traffic=True) for f in flags]
    stops = [s["success"]["stop_car"] for s in steps]
    assert stops[0]["rate"] == 1.0 and stops[0]["n"] > 0
    assert stops[-1]["rate"] == 0.0 and stops[-1]["n"] > 0
    assert all(b["rate"] <= a["rate"] for a, b in itertools.pairwise(stops))
    per_km = [_per_km(s, "traffic_follow") for s in steps]
    assert per_km[0] == 0.0 and all(b >= a for a, b in itertools.pairwise(per_km)), per_km
    for s in steps[1:]:
        by_type = s["interventions"]["by_type"]
        assert by_type["dynamic_vehicle"] == s["interventions"]["total"] > 0, by_type
