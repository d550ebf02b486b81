"""The closed-loop test town: two routes of about 1 km through dense junctions (the paper's routes
A and B), each driven in both directions, every direction one attempt.

A route is a walk over the town's junctions, seeded by the town: at every junction it goes
straight, left or right (by default turning more often than the training drives, so that a
kilometre holds many manoeuvres; `turn_share` gives a training drive's odds instead, as DAgger's
rounds drive), never back onto a street it has used and never into a junction it has passed.
The other direction is the same streets driven back, in the other lane, every left a right.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from drivelog.config import ClosedLoopConfig, RouteConfig
from drivelog.routes import LEFT, RIGHT, STRAIGHT, commands_for, detect_turns, heading_from_yaw
from drivelog.sim.render import daylight
from drivelog.sim.route import HEADINGS, RoutePath, reverse_actions, route_through, turn_odds
from drivelog.sim.world import StreetGrid

ROUTE_M = 1000.0
#: Straight, left, right at a junction of a test route.
TEST_ACTION_PROBABILITIES = (0.4, 0.3, 0.3)
#: The test town's seed, which no training drive of `drivelog synth` uses by default.
DEFAULT_TOWN = ClosedLoopConfig().town


@dataclass(frozen=True)
class Attempt:
    """One attempt: a route in one direction."""

    route: str  # "A" or "B"
    direction: str  # "forward" or "back"
    path: RoutePath

    @property
    def name(self) -> str:
        return f"{self.route}-{self.direction}"


class World(Protocol):
    """What the environment needs of a world: the streets its cameras see, the light, and the
    attempts (routes, each driven in one direction) a policy may be asked to drive."""

    @property
    def grid(self) -> StreetGrid: ...

    @property
    def brightness(self) -> float: ...

    def attempts(self) -> list[Attempt]: ...


@dataclass(frozen=True)
class Town:
    """The test town of a seed: routes A and B, each both ways (`town_attempts`)."""

    seed: int = DEFAULT_TOWN
    route_m: float = ROUTE_M
    turn_share: float | None = None  # None: TEST_ACTION_PROBABILITIES

    @cached_property
    def grid(self) -> StreetGrid:
        return StreetGrid(seed=self.seed)

    @property
    def brightness(self) -> float:
        return daylight(self.seed)

    def attempts(self) -> list[Attempt]:
        return town_attempts(self.seed, self.route_m, self.turn_share)


def town_attempts(
    town: int = DEFAULT_TOWN, route_m: float = ROUTE_M, turn_share: float | None = None
) -> list[Attempt]:
    """The attempts of a town: A forward, A back, B forward, B back. Their routes turn at a
    junction with TEST_ACTION_PROBABILITIES or, given `turn_share`, with a training drive's odds
    (`drivelog synth --turn-share`: that share of junctions, half of them left)."""
    grid = StreetGrid(seed=town)
    odds = TEST_ACTION_PROBABILITIES if turn_share is None else turn_odds(turn_share)
    attempts = []
    for k, route in enumerate("AB"):
        rng = np.random.default_rng([town, 0xD81E, k])
        start = (int(rng.integers(-8, 8)), int(rng.integers(-8, 8)))
        heading = int(rng.integers(4))
        actions = _walk(start, heading, route_m / grid.block_m, rng, odds)
        attempts.append(Attempt(route, "forward", route_through(grid, start, heading, actions)))
        back = reverse_actions(start, heading, actions)
        attempts.append(Attempt(route, "back", route_through(grid, *back)))
    return attempts


def _walk(
    start: tuple[int, int],
    heading: int,
    blocks: float,
    rng: np.random.Generator,
    odds: tuple[float, float, float],
) -> list[int]:
    """The actions of a self-avoiding walk of about `blocks` streets, choosing among the
    actions that keep it self-avoiding by their `odds` (straight, left, right)."""
    node, h = start, heading
    seen = {node}
    actions: list[int] = []
    while len(actions) + 1 < blocks:
        node = (node[0] + int(HEADINGS[h][0]), node[1] + int(HEADINGS[h][1]))
        seen.add(node)
        options = []
        for action in (STRAIGHT, LEFT, RIGHT):
            turned = h if action == STRAIGHT else (h + (1 if action == LEFT else -1)) % 4
            ahead = (node[0] + int(HEADINGS[turned][0]), node[1] + int(HEADINGS[turned][1]))
            if ahead not in seen:
                options.append((action, turned))
        if not options:
            break
        weights = np.array([odds[a] for a, _ in options])
        if not weights.sum():  # only the turns the odds rule out are left
            break
        action, h = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        actions.append(action)
    return actions


def route_commands(path: RoutePath, cfg: RouteConfig | None = None) -> NDArray[np.int8]:
    """The route command at every sample of `path`, by `annotate-routes`' own rule: the turns
    found in the path's heading, each commanded from `lookahead_m` before it to its end."""
    cfg = cfg or RouteConfig()
    turns = detect_turns(heading_from_yaw(path.s, path.heading, cfg), cfg)
    command, _ = commands_for(path.s, turns, cfg, 0)
    return command
