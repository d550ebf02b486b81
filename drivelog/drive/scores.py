"""Table 1's closed-loop columns from a policy's attempts, each rate with a 95 % interval.

- Distance: what the policy drove (the safety driver's metres do not count). *Manoeuvres* is
  all of it on the attempts without the pace car, *lane following* the part of that with the
  command straight, *traffic follow* all of it on the attempts with the pace car (the paper's
  "Manoeuvres (LF only)" and "Traffic follow").
- Metres per intervention: that distance over the interventions in it. A few kilometres give
  few interventions, so the interval is the exact (Garwood) Poisson interval of the count,
  turned into metres: [2D / chi2(0.975; 2N + 2), 2D / chi2(0.025; 2N)]. With no intervention
  the value and the upper end are None (JSON null): at least `low` metres per intervention.
- Success rates of left turns, right turns (a turn the policy drove some of, from its command's
  onset to its zone's end, with no takeover in that span) and stops behind the pace car (scored
  from the moment it starts to slow), each with its N and a Wilson interval; and the share of
  attempts completed (the route's end reached before the fifth intervention).
- Attempts per route, without and with the pace car, as Table 1's "Attempts".

Every score counts trials, not drives: an attempt without the pace car and without parked cars
meets what every other seed of its route direction meets (its seed draws only the expert's
speeds after a takeover; the loop is deterministic), so it drives as they do, turn for turn,
and counting it again would count one trial twice and narrow every interval by a factor of
about the square root of the attempts. Of those only the first of each route direction is
scored; the others are `repeats` (driven, kept, not counted). With the pace car or parked cars
each seed draws its own situation, and every attempt is a trial.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import chi2

from drivelog.drive.referee import AttemptResult
from drivelog.routes import COMMANDS, LEFT, RIGHT, STRAIGHT
from drivelog.sim.safety import INTERVENTIONS

Z95 = 1.959963984540054


def per_intervention(distance_m: float, count: int) -> dict[str, float | None]:
    """Metres per intervention with its 95 % interval."""
    if distance_m <= 0:
        return {"value": None, "low": None, "high": None}
    low = 2 * distance_m / float(chi2.ppf(0.975, 2 * count + 2))
    if count == 0:
        return {"value": None, "low": low, "high": None}
    high = 2 * distance_m / float(chi2.ppf(0.025, 2 * count))
    return {"value": distance_m / count, "low": low, "high": high}


def m_per_intervention_figure(score: dict[str, Any], key: str = "manoeuvres") -> float | None:
    """A policy's metres per intervention as one number (`scores`' output; `key` a distance
    kind): with no intervention the distance itself (the next metre might have brought one: a
    lower bound, so that seeds can be averaged, ratios taken and runs ranked); None where it
    drove nowhere."""
    distance = score["distance_m"][key]
    if distance <= 0:
        return None
    value = score["m_per_intervention"][key]["value"]
    return float(value) if value is not None else float(distance)


def success_rate(outcomes: list[bool]) -> dict[str, float | int | None]:
    """The share of successes, its N and its Wilson 95 % interval."""
    n = len(outcomes)
    if n == 0:
        return {"rate": None, "n": 0, "low": None, "high": None}
    p = sum(outcomes) / n
    centre = (p + Z95**2 / (2 * n)) / (1 + Z95**2 / n)
    half = Z95 * np.sqrt(p * (1 - p) / n + Z95**2 / (4 * n**2)) / (1 + Z95**2 / n)
    return {"rate": p, "n": n, "low": float(centre - half), "high": float(centre + half)}


def trials(results: list[AttemptResult]) -> list[AttemptResult]:
    """The attempts that are trials of their own, in order: all with the pace car or parked
    cars, and of the others the first of each route direction (later ones repeat it)."""
    seen: set[str] = set()
    kept = []
    for r in results:
        if not (r.traffic or r.parked_m):
            if r.name in seen:
                continue
            seen.add(r.name)
        kept.append(r)
    return kept


def scores(driven: list[AttemptResult]) -> dict[str, Any]:
    """The closed-loop scores of one policy's attempts, over its trials (`trials`)."""
    results = trials(driven)
    static = [r for r in results if not r.traffic]
    traffic = [r for r in results if r.traffic]
    groups = {"manoeuvres": static, "traffic_follow": traffic}
    distance = {
        "manoeuvres": sum(r.distance_m for r in static),
        "lane_following": sum(r.lane_following_m for r in static),
        "traffic_follow": sum(r.distance_m for r in traffic),
    }
    counts = {
        "manoeuvres": sum(len(r.interventions) for r in static),
        "lane_following": sum(sum(i.command == STRAIGHT for i in r.interventions) for r in static),
        "traffic_follow": sum(len(r.interventions) for r in traffic),
    }
    every = [i for r in results for i in r.interventions]
    turns = [t for r in results for t in r.turns]
    return {
        "attempts": {group: _per_route(attempts) for group, attempts in groups.items()},
        "repeats": len(driven) - len(results),
        "completed": {
            group: success_rate([r.completed for r in attempts])
            for group, attempts in groups.items()
        },
        "distance_m": distance,
        "m_per_intervention": {k: per_intervention(distance[k], counts[k]) for k in distance},
        "interventions": {
            "total": len(every),
            "by_type": {
                name: sum(i.kind == k for i in every) for k, name in enumerate(INTERVENTIONS)
            },
            # Where each happened: under which route command (a failed turn, or a turn taken
            # where the route went straight on), by type.
            "by_command": {
                command: {
                    name: sum(i.kind == k and i.command == c for i in every)
                    for k, name in enumerate(INTERVENTIONS)
                }
                for c, command in enumerate(COMMANDS)
            },
        },
        "success": {
            "left": success_rate([ok for action, ok in turns if action == LEFT]),
            "right": success_rate([ok for action, ok in turns if action == RIGHT]),
            "stop_car": success_rate([ok for r in traffic for ok in r.stops]),
        },
    }


def _per_route(results: list[AttemptResult]) -> dict[str, int]:
    """How many of the attempts drove each route (A, B: the name's first part)."""
    routes: dict[str, int] = {}
    for r in results:
        route = r.name.split("-")[0]
        routes[route] = routes.get(route, 0) + 1
    return routes
