"""One closed-loop attempt: a policy drives a route of the test town, a scripted safety driver
takes over when it must and hands back when the car is on its lane again.

Time runs at 100 Hz (the car, the pace car, the safety driver). The policy is asked for a plan at
each front-camera frame (15 Hz); a plan takes `latency_s` to reach the actuators. A plan is the
model's output: value and slope (per second) of speed (m/s) and of steering (the profile's unit,
1 at 450 degrees of steering wheel). The low-level controller follows the plan's line in time
from its frame: the steering wheel to the plan's steering, and the acceleration asked is the
plan's speed slope plus `speed_gain` times the gap between the plan's speed and the car's.

While the safety driver drives, it drives as the synth driver does (pure pursuit on the route's
lane, the speed envelope, the IDM behind the pace car), without the policy's latency. Distance
counts for the policy only while it drives. When the policy has kept the car within a metre for
`stall_s` with no standing pace car ahead, the safety driver takes over too (a `stall`: the car
would never get anywhere) and drives on as after any takeover. An attempt ends at the route's end
or at `max_interventions`, stalls included.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Protocol

import numpy as np

from drivelog.config import RouteConfig
from drivelog.drive.car import CAN_HZ, STEERING_RATIO, Car, CarLimits
from drivelog.drive.safety import STALL, SafetyConfig, Situation, junction_zone, takeover
from drivelog.drive.town import Attempt, route_commands
from drivelog.synth.drive import (
    LEAD_LENGTH_M,
    DriveConfig,
    DriveTrace,
    follow_accel,
    nearest_index,
    pedals,
    pursuit_angle,
    speed_envelope,
)
from drivelog.synth.log import STEERING_FULL_SCALE_DEG
from drivelog.synth.route import STRAIGHT, RoutePath

FRAME_HZ, TICK_HZ = 15, 100  # a frame on the ticks k with (15 k mod 100) < 15
DT = 1.0 / CAN_HZ
TRACED = tuple(DriveTrace.__dataclass_fields__)  # what the loop records, as the synth driver
PLANNED = ("t", "speed", "steering")
LABELLED = ("t", "speed", "speed_slope", "steering")
PACE_CAR_MAX_MPS = 15 / 3.6  # the paper's pace car: up to 15 km/h


@dataclass(frozen=True)
class LoopConfig:
    """The loop's settings (docs/drive.md)."""

    latency_s: float = 0.1  # from a frame to its plan reaching the actuators
    speed_gain: float = 1.2  # 1/s: the speed controller's proportional gain (the synth driver's)
    max_interventions: int = 5  # the paper ends an attempt at five
    stall_s: float = 30.0
    traffic: bool = False  # a pace car ahead, which stops now and then
    pace_car_gap_m: float = 20.0  # where it starts, ahead of the car
    # How far before each turn its command comes on: the policy's training data's own
    # (annotate-routes' lookahead_m), so that a command means in the loop what it meant there.
    command_onset_m: float = RouteConfig().lookahead_m
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    limits: CarLimits = field(default_factory=CarLimits)


@dataclass(frozen=True)
class Plan:
    """A policy's motion plan at a frame: values and slopes per second."""

    speed: float
    speed_slope: float
    steering: float
    steering_slope: float


@dataclass(frozen=True)
class View:
    """What a policy is given at a frame. A learned policy uses the command and what its cameras
    see at the car's pose; the baselines read the rest."""

    t: float
    command: int
    car: Car
    index: int  # the car's sample on the route
    lead_gap_m: float  # bumper to bumper to the pace car; inf without one
    lead_v: float
    lead_pose: tuple[float, float, float] | None  # the pace car's rear: x, y, heading


class Policy(Protocol):
    def plan(self, view: View) -> Plan: ...


@dataclass(frozen=True)
class Intervention:
    t: float
    s_m: float  # route distance where it happened
    kind: int  # drivelog.drive.safety's code
    x: float
    y: float
    command: int  # the route command there


@dataclass
class AttemptResult:
    """What one attempt did: distances driven by the policy, its interventions, its turns."""

    name: str
    traffic: bool
    distance_m: float = 0.0  # by the policy
    lane_following_m: float = 0.0  # the part with command straight
    interventions: list[Intervention] = field(default_factory=list)
    turns: list[tuple[int, bool]] = field(default_factory=list)  # (LEFT/RIGHT, succeeded)
    stops: list[bool] = field(default_factory=list)  # behind the stopping pace car: succeeded
    completed: bool = False  # reached the route's end
    stalled: bool = False  # a stall among the interventions: the policy kept the car still
    # At 100 Hz: drivelog.synth's DriveTrace fields, `engaged` (1 while the policy drives) and
    # `intervention` (its code at the tick the safety driver took over, else -1).
    trace: dict[str, list[float]] = field(default_factory=dict)
    # At each frame the policy was asked: its plan's speed and steering values.
    plans: dict[str, list[float]] = field(default_factory=dict)
    # At every front-camera frame, whoever drove: the expert's plan from that state (its speed
    # is the car's, its speed slope the acceleration it asks), the label that
    # `drivelog export --relabel expert` gives the frames the policy drove (DAgger).
    expert: dict[str, list[float]] = field(default_factory=dict)


def steering_to_wheel(steering: float) -> float:
    """Road-wheel angle (rad) of a steering value in the profile's unit."""
    return float(np.radians(steering * STEERING_FULL_SCALE_DEG / STEERING_RATIO))


def wheel_to_steering(delta: float) -> float:
    return float(np.degrees(delta) * STEERING_RATIO / STEERING_FULL_SCALE_DEG)


class Expert:
    """The synth driver's controls for a route, as a function of the moment (no weave, no
    junction stops): what the safety driver does, and the `expert` baseline's plan."""

    def __init__(self, path: RoutePath, seed: int, cfg: DriveConfig | None = None) -> None:
        self.path, self.cfg = path, cfg or DriveConfig()
        self.envelope = speed_envelope(path, self.cfg, np.random.default_rng([seed, 0xE7]))

    def controls(self, car: Car, i: int, gap_m: float, lead_v: float) -> tuple[float, float]:
        """(road-wheel angle, acceleration) wanted now."""
        target = float(self.envelope[i])
        accel = 1.2 * (target - car.v)
        if np.isfinite(gap_m):
            accel = min(accel, follow_accel(car.v, lead_v, gap_m, target, self.cfg.max_accel_mps2))
        return pursuit_angle(self.path, i, car), accel

    def plan(self, view: View) -> Plan:
        delta, accel = self.controls(view.car, view.index, view.lead_gap_m, view.lead_v)
        return Plan(view.car.v, accel, wheel_to_steering(delta), 0.0)


class PaceCar:
    """The car ahead in the traffic test: the route's speed envelope up to 15 km/h, stopping
    now and then for 2 to 6 s (on average every 25 s), gone at the route's end."""

    def __init__(self, s_m: float, envelope: np.ndarray, step_m: float, seed: int) -> None:
        self.s, self.v, self.pause = s_m, 0.0, 0.0
        self.envelope, self.step_m = envelope, step_m
        self.rng = np.random.default_rng([seed, 0x9ACE])
        self.stops = 0

    def step(self, dt: float) -> None:
        i = min(int(self.s / self.step_m), len(self.envelope) - 1)
        target = min(float(self.envelope[i]), PACE_CAR_MAX_MPS)
        if self.pause > 0:
            target = 0.0
            if self.v < 0.05:
                self.pause -= dt
        elif self.rng.random() < dt / 25.0:
            self.pause = float(self.rng.uniform(2.0, 6.0))
            self.stops += 1
        self.v = max(self.v + float(np.clip(target - self.v, -3.0, 1.2)) * dt, 0.0)
        self.s += self.v * dt

    @property
    def stopping(self) -> bool:
        """From the moment it starts to slow for a stop until it drives on."""
        return self.pause > 0

    @property
    def on_route(self) -> bool:
        return self.s < self.envelope.size * self.step_m

    @property
    def standing(self) -> bool:
        return self.pause > 0 and self.v < 0.05


def drive_attempt(
    attempt: Attempt, policy: Policy, cfg: LoopConfig | None = None, seed: int = 0
) -> AttemptResult:
    """Drive one attempt with `policy`; the same inputs give the same result, bit for bit."""
    run = _Run(attempt, policy, cfg or LoopConfig(), seed)
    # However slow the policy, the attempt ends: at 0.5 m/s on average it has stalled.
    ticks = int(attempt.path.s[-1] / 0.5 * CAN_HZ)
    for k in range(ticks):
        if not run.tick(k):
            break
    else:
        run.take_over(ticks * DT, STALL)
    return run.finish()


class _Where(NamedTuple):
    """Where the car is against its lane, and which junction's zone it is in."""

    lateral_m: float
    heading_error: float
    action: int | None  # the route's action at that junction


class _Run:
    """One attempt as it is driven, tick by tick at 100 Hz."""

    def __init__(self, attempt: Attempt, policy: Policy, cfg: LoopConfig, seed: int) -> None:
        path = self.path = attempt.path
        self.policy, self.cfg = policy, cfg
        self.commands = route_commands(path, RouteConfig(lookahead_m=cfg.command_onset_m))
        self.expert = Expert(path, seed)
        self.pace = (
            PaceCar(cfg.pace_car_gap_m + LEAD_LENGTH_M, self.expert.envelope, path.step_m, seed)
            if cfg.traffic
            else None
        )
        self.car = Car(float(path.x[0]), float(path.y[0]), float(path.heading[0]))
        self.result = AttemptResult(attempt.name, cfg.traffic)
        self.result.trace = {name: [] for name in (*TRACED, "engaged", "intervention")}
        self.result.plans = {name: [] for name in PLANNED}
        self.result.expert = {name: [] for name in LABELLED}
        self.pending: deque[tuple[float, float, Plan]] = deque()  # (applies at, frame t, plan)
        self.active: tuple[float, Plan] | None = None  # (frame t, plan) the controller tracks
        self.engaged, self.takeover_s = True, 0.0
        self.zone: int | None = None  # the junction zone the car is in
        self.zone_yaw = 0.0  # the car's heading as it entered it
        self.turn_spans = turn_spans(path, self.commands, cfg.safety)
        self.turn_failed: dict[int, bool] = {}  # per turn the policy drove some of its span
        self.stop: int | None = None  # the stop behind the pace car being scored
        self.stops_seen = 0  # the pace car's stops that were scored or passed unscored
        self.i = 0  # the car's sample on the route
        self.end_i = len(path.s) - 1 - int(4.0 / path.step_m)
        self.anchor = (self.car.x, self.car.y, 0.0)  # where it was a metre from, and when

    def tick(self, k: int) -> bool:
        """One 100 Hz step; False once the attempt is over."""
        t, car, path = k * DT, self.car, self.path
        self.i = nearest_index(path, car.x, car.y, self.i)
        if self.i >= self.end_i:
            self.result.completed = True
            return False
        gap, lead_v = _gap(self.pace, path.s[self.i])
        if (k * FRAME_HZ) % TICK_HZ < FRAME_HZ:  # a front-camera frame
            self._frame(t, gap, lead_v)
        while self.pending and self.pending[0][0] <= t + 1e-9:
            _, frame_t, plan = self.pending.popleft()
            self.active = (frame_t, plan)
        if self.engaged and self.active is not None:
            delta, accel = _track(self.active, t, car, self.cfg.speed_gain)
        else:
            delta, accel = self.expert.controls(car, self.i, gap, lead_v)
        before = (car.x, car.y)
        asked = car.step(delta, accel, self.cfg.limits, DT)
        moved = float(np.hypot(car.x - before[0], car.y - before[1]))
        if self.pace is not None:
            self.pace.step(DT)
        where = self._where()
        taken = len(self.result.interventions)
        self._record(t, asked)
        if self.pace is not None:
            self._score_stop(gap)
        if self.engaged:
            self._watch(t, moved, where, gap, lead_v)
        elif self._may_hand_back(where, gap):
            self.engaged = True
        if self.engaged and self._stalled(t, gap):
            self.take_over(t, STALL)
        if len(self.result.interventions) > taken:
            self.result.trace["intervention"][-1] = self.result.interventions[-1].kind
        return len(self.result.interventions) < self.cfg.max_interventions

    def _record(self, t: float, asked: float) -> None:
        car, trace = self.car, self.result.trace
        throttle, brake = pedals(asked, car.v)
        lead_s = self.pace.s if self.pace is not None else float("nan")
        values = (
            t,
            car.x,
            car.y,
            car.yaw,
            car.v,
            car.accel,
            car.yaw_rate,
            np.degrees(car.delta) * STEERING_RATIO,
            throttle,
            brake,
            self.path.s[self.i],
            lead_s,
            self.engaged,
            -1,
        )
        for name, value in zip(trace, values, strict=True):
            trace[name].append(float(value))

    def _frame(self, t: float, gap: float, lead_v: float) -> None:
        """A front-camera frame: the expert's plan from here, and while the policy drives its
        plan, to reach the actuators after the latency."""
        car, i = self.car, self.i
        pose = _pose(self.pace, self.path)
        view = View(t, int(self.commands[i]), replace(car), i, gap, lead_v, pose)
        expert = self.expert.plan(view)
        values = (t, expert.speed, expert.speed_slope, expert.steering)
        for name, value in zip(LABELLED, values, strict=True):
            self.result.expert[name].append(float(value))
        if not self.engaged:
            return
        plan = self.policy.plan(view)
        self.pending.append((t + self.cfg.latency_s, t, plan))
        for name, value in zip(PLANNED, (t, plan.speed, plan.steering), strict=True):
            self.result.plans[name].append(float(value))

    def _where(self) -> _Where:
        car, path, i = self.car, self.path, self.i
        heading = path.heading[i]
        lateral = float(
            (car.y - path.y[i]) * np.cos(heading) - (car.x - path.x[i]) * np.sin(heading)
        )
        zone = junction_zone(path, float(path.s[i]), self.cfg.safety)
        if zone != self.zone:
            self.zone, self.zone_yaw = zone, car.yaw
        action = path.junctions[zone].action if zone is not None else None
        return _Where(lateral, _wrap(car.yaw - heading), action)

    def _watch(self, t: float, moved: float, where: _Where, gap: float, lead_v: float) -> None:
        """The policy drove this tick: count its metres and the turns it drives, and let the
        safety driver judge."""
        result, car, i = self.result, self.car, self.i
        result.distance_m += moved
        if self.commands[i] == STRAIGHT:
            result.lane_following_m += moved
        for k in self._turns_here():
            self.turn_failed.setdefault(k, False)
        standing = self.pace is not None and self.pace.standing
        turned = _wrap(car.yaw - self.zone_yaw)
        situation = Situation(
            where.lateral_m,
            where.heading_error,
            turned,
            where.action,
            gap,
            car.v - lead_v,
            standing,
        )
        kind = takeover(situation, self.cfg.safety)
        if kind is not None:
            self.take_over(t, kind)

    def _turns_here(self) -> list[int]:
        """The turns whose span holds the car: from their command's onset to their zone's end."""
        s = self.path.s[self.i]
        return [k for k, (start, end) in self.turn_spans.items() if start <= s <= end]

    def take_over(self, t: float, kind: int) -> None:
        """The safety driver takes over: an intervention of `kind`, which fails the turn whose
        command or zone the car is in, and the stop being scored."""
        car, i, result = self.car, self.i, self.result
        s_m = float(self.path.s[i])
        result.interventions.append(Intervention(t, s_m, kind, car.x, car.y, int(self.commands[i])))
        result.stalled = result.stalled or kind == STALL
        self.engaged, self.takeover_s, self.active = False, s_m, None
        self.pending.clear()
        for k in self._turns_here():
            self.turn_failed[k] = True
        if self.stop is not None:
            result.stops[self.stop] = False

    def _may_hand_back(self, where: _Where, gap: float) -> bool:
        safety, pace = self.cfg.safety, self.pace
        return (
            abs(where.lateral_m) < safety.back_on_lane_m
            and abs(np.degrees(where.heading_error)) < safety.back_heading_deg
            and self.path.s[self.i] >= self.takeover_s + safety.hand_back_after_m
            and self.zone is None
            and not (pace is not None and pace.standing and gap < safety.max_follow_gap_m)
        )

    def _stalled(self, t: float, gap: float) -> bool:
        """The policy has kept the car within a metre for `stall_s`, with no reason to (waiting
        behind the standing pace car is a reason, and restarts the clock)."""
        car = self.car
        blocked = self.pace is not None and self.pace.standing
        blocked = blocked and gap < self.cfg.safety.stop_within_m
        if blocked or np.hypot(car.x - self.anchor[0], car.y - self.anchor[1]) > 1.0:
            self.anchor = (car.x, car.y, t)
        return t - self.anchor[2] > self.cfg.stall_s

    def _score_stop(self, gap: float) -> None:
        """The stops behind the pace car: one is scored when the pace car starts to slow for a
        stop within `stop_within_m` ahead of the car while the policy drives (or comes that
        close while it slows or stands), a success unless a takeover comes before the pace car
        drives on."""
        pace = self.pace
        assert pace is not None
        if not pace.stopping:
            self.stop = None
            self.stops_seen = pace.stops
            return
        unscored = self.stop is None and self.stops_seen < pace.stops
        if unscored and self.engaged and gap < self.cfg.safety.stop_within_m:
            self.result.stops.append(True)
            self.stop, self.stops_seen = len(self.result.stops) - 1, pace.stops

    def finish(self) -> AttemptResult:
        # A turn counts where the policy drove some of its span, and failed or got past its end.
        reached = self.path.s[self.i]
        self.result.turns = [
            (self.path.junctions[k].action, not failed)
            for k, failed in sorted(self.turn_failed.items())
            if failed or reached > self.path.junctions[k].s_end
        ]
        return self.result


def _gap(pace: PaceCar | None, s_m: float) -> tuple[float, float]:
    """Bumper-to-bumper gap to the pace car and its speed; inf once it has left the route."""
    if pace is None or not pace.on_route:
        return float("inf"), 0.0
    return pace.s - s_m - LEAD_LENGTH_M, pace.v


def _pose(pace: PaceCar | None, path: RoutePath) -> tuple[float, float, float] | None:
    if pace is None or not pace.on_route:
        return None
    j = int(path.index_at(pace.s))
    return float(path.x[j]), float(path.y[j]), float(path.heading[j])


def turn_spans(
    path: RoutePath, commands: np.ndarray, cfg: SafetyConfig
) -> dict[int, tuple[float, float]]:
    """Per turning junction, the route distances over which it is judged: from where its
    command comes on (or its zone begins, if earlier) to its zone's end."""
    spans = {}
    for k, junction in enumerate(path.junctions):
        if junction.action == STRAIGHT:
            continue
        start = junction.s_start - cfg.junction_zone_m
        i = int(path.index_at((junction.s_start + junction.s_end) / 2))
        while i > 0 and commands[i - 1] == junction.action:
            i -= 1
        spans[k] = (min(start, float(path.s[i])), junction.s_end + cfg.junction_zone_m)
    return spans


def _track(active: tuple[float, Plan], t: float, car: Car, gain: float) -> tuple[float, float]:
    frame_t, plan = active
    since = t - frame_t
    steering = plan.steering + plan.steering_slope * since
    speed = plan.speed + plan.speed_slope * since
    return steering_to_wheel(steering), plan.speed_slope + gain * (speed - car.v)


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)
