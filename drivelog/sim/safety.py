"""The scripted safety driver: when it takes over, and what each takeover is called.

It watches the car at 100 Hz while the policy drives and takes over on the first of, in order:

- *Dynamic vehicle* (the paper's "acted poorly with other traffic"): the time to collision with
  the pace car, moving or standing, under `ttc_s`, or a gap under `min_gap_m`; or a gap over
  `max_follow_gap_m` while the pace car drives (the car fell too far behind it).
- *Obstacle* (the paper's static thing in the way): a parked car in the car's way (closer
  sideways than `obstacle_clearance_m` between the two sides) under `ttc_s` or `min_gap_m`
  ahead, or beside it that close (drivelog.sim.parked): a car that swerves too late is taken
  over for the parked car, not for the line.
- *Disobeyed navigation*: a wheel over the lane's edge at a junction, the car turning another way
  than the route (straight on a turn, a turn on straight, the other turn).
- *Failed manoeuvre*: the same, turning the route's way (the turn attempted, not completed).
- *Road position*: a wheel over the lane's edge anywhere else (the centre line or the kerb).

Around a parked car the lane is measured from the expert's line past it
(drivelog.sim.parked.passing_line), so that passing it is no road-position fault. One more
type comes from outside this function: *stall*, the referee's (drivelog.drive.referee): the
policy kept the car still with nothing ahead to wait for.

The lane is `lane_width_m` wide and the car `car_width_m`, so a wheel is over an edge when the
car's reference point is more than (lane - car) / 2 = 0.85 m off the route's lane centre.
docs/drive.md gives the reasons for each threshold.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from drivelog.routes import LEFT, RIGHT, STRAIGHT
from drivelog.sim.route import RoutePath


class InterventionKind(IntEnum):
    """The intervention types, as `drivelog drive` reports them and logs and shards code them:
    the paper's Fig. 5b, and the stall."""

    OBSTACLE = 0
    ROAD_POSITION = 1
    DISOBEYED_NAVIGATION = 2
    FAILED_MANOEUVRE = 3
    DYNAMIC_VEHICLE = 4
    STALL = 5


OBSTACLE, ROAD_POSITION, DISOBEYED_NAVIGATION, FAILED_MANOEUVRE, DYNAMIC_VEHICLE, STALL = (
    InterventionKind
)
#: Their names, by code.
INTERVENTIONS = tuple(kind.name.lower() for kind in InterventionKind)
#: The code of a takeover whose type the log does not say (a fleet's logs that mark only who
#: drove): what export gives the frame where `engaged` turns 0. Codes: INTERVENTIONS' indices,
#: then this (6; it was 5 before the stall had a code, shards format version 2); -1 for none.
TAKEOVER = len(INTERVENTIONS)


@dataclass(frozen=True)
class SafetyConfig:
    """The safety driver's thresholds (docs/drive.md)."""

    lane_width_m: float = 3.5  # the town's lane
    car_width_m: float = 1.8
    ttc_s: float = 1.5  # a driver brakes harder than comfort at about this time to collision
    min_gap_m: float = 1.0  # bumper to bumper
    obstacle_clearance_m: float = 0.2  # sideways, between the car's side and a parked car's
    max_follow_gap_m: float = 40.0  # beyond this, the car has stopped following
    stop_within_m: float = 30.0  # a pace car's stop this close ahead is one the car must make
    junction_zone_m: float = 12.0  # a junction's zone: its turn, and this far before and after
    turned_deg: float = 15.0  # a heading change that says which way the car is going
    back_on_lane_m: float = 0.3  # hand back once this close to the lane centre,
    back_heading_deg: float = 5.0  # this well aligned with it,
    hand_back_after_m: float = 20.0  # this far on from the takeover, and out of a junction zone

    @property
    def edge_m(self) -> float:
        """How far the car's centre may be from the lane centre before a wheel is over."""
        return (self.lane_width_m - self.car_width_m) / 2


@dataclass(frozen=True)
class Situation:
    """What the safety driver sees at an instant."""

    lateral_m: float  # the car's signed distance from the route's lane centre, + left
    heading_error_rad: float  # the car's heading minus the route's there
    turned_rad: float  # the car's heading change since it entered the junction zone it is in
    junction_action: int | None  # what the route does at the junction whose zone it is in
    gap_m: float  # bumper to bumper to the pace car; inf without one
    closing_mps: float  # the car's speed minus the pace car's
    lead_standing: bool
    obstacle_gap_m: float = np.inf  # from the car's front to a parked car in its way
    speed_mps: float = 0.0


def takeover(s: Situation, cfg: SafetyConfig) -> int | None:
    """The intervention this situation calls for, or None."""
    if np.isfinite(s.gap_m):
        ttc = s.gap_m / s.closing_mps if s.closing_mps > 0 else np.inf
        too_close = ttc < cfg.ttc_s or s.gap_m < cfg.min_gap_m
        fell_behind = s.gap_m > cfg.max_follow_gap_m and not s.lead_standing
        if too_close or fell_behind:
            return DYNAMIC_VEHICLE
    if np.isfinite(s.obstacle_gap_m):
        ttc = s.obstacle_gap_m / s.speed_mps if s.speed_mps > 0 else np.inf
        if ttc < cfg.ttc_s or s.obstacle_gap_m < cfg.min_gap_m:
            return OBSTACLE
    if abs(s.lateral_m) <= cfg.edge_m:
        return None
    if s.junction_action is None:
        return ROAD_POSITION
    turned = np.degrees(s.turned_rad)
    going = LEFT if turned > cfg.turned_deg else RIGHT if turned < -cfg.turned_deg else STRAIGHT
    wanted = s.junction_action
    if wanted == STRAIGHT:
        return ROAD_POSITION if going == STRAIGHT else DISOBEYED_NAVIGATION
    if going == wanted:
        return FAILED_MANOEUVRE
    if going != STRAIGHT:
        return DISOBEYED_NAVIGATION
    # Still heading straight at a turn: off to its outside is going on straight (disobeyed);
    # off to its inside is a turn begun too early or too tight (failed).
    inside = 1.0 if wanted == LEFT else -1.0
    return FAILED_MANOEUVRE if s.lateral_m * inside > 0 else DISOBEYED_NAVIGATION


def junction_zone(path: RoutePath, s: float, cfg: SafetyConfig) -> int | None:
    """The index of the junction whose zone holds path distance `s`, if any."""
    for k, junction in enumerate(path.junctions):
        if junction.s_start - cfg.junction_zone_m <= s <= junction.s_end + cfg.junction_zone_m:
            return k
    return None
