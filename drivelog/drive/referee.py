"""The referee: a scripted safety driver over the simulator's environment, and what it counts.

`Referee` wraps a drivelog.sim.env.DrivingEnv and watches every 100 Hz tick. While the policy
drives, it counts the policy's metres (all, and those with command straight: lane following),
the turns it drives and the stops it makes behind the pace car, and takes over at the first event
the environment reports (drivelog.sim.safety) or when the policy has kept the car within a metre
for `stall_s` with no standing pace car ahead (a `stall`: the car would never get anywhere).
After a takeover the expert drives (pure pursuit on the route's lane, the speed envelope, the IDM
behind the pace car, without the policy's latency) until the car is on its lane again, out of a
junction's zone and `hand_back_after_m` on; then the policy drives from its next plan. The
policy sees only the frames it drives: `step` goes on through the safety driver's frames and says
so (`info["resumed"]`). An attempt ends at the route's end or at `max_interventions`, stalls
included; an attempt cut at the time limit ends with a stall.

`drive_attempt` is the loop of `drivelog drive`: a policy, the environment and the referee.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import gymnasium
import numpy as np
from numpy.typing import NDArray

from drivelog.routes import STRAIGHT
from drivelog.settings import CPU_IMAGE_SIZE
from drivelog.sim.car import STEERING_RATIO, Plan
from drivelog.sim.driver import DriveTrace, pedals
from drivelog.sim.env import DrivingEnv, LoopConfig, Tick, Where
from drivelog.sim.route import RoutePath
from drivelog.sim.safety import STALL, SafetyConfig
from drivelog.sim.town import Attempt, World

TRACED = tuple(DriveTrace.__dataclass_fields__)  # what the referee records, as the synth driver
PLANNED = ("t", "speed", "steering")
LABELLED = ("t", "speed", "speed_slope", "steering")


class Policy(Protocol):
    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        """The plan at a frame. A learned policy reads the observation only; `info` holds the
        privileged state (the expert's plan, the route distance), for baselines and tests."""
        ...


@dataclass(frozen=True)
class Intervention:
    t: float
    s_m: float  # route distance where it happened
    kind: int  # drivelog.sim.safety's code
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
    seconds: float = 0.0  # how long the attempt took, whoever drove
    stalled: bool = False  # a stall among the interventions: the policy kept the car still
    parked_m: list[float] = field(default_factory=list)  # the parked cars' rears on the route
    # At 100 Hz: drivelog.sim's DriveTrace fields, `engaged` (1 while the policy drives) and
    # `intervention` (its code at the tick the safety driver took over, else -1).
    trace: dict[str, list[float]] = field(default_factory=dict)
    # At each frame the policy was asked: its plan's speed and steering values.
    plans: dict[str, list[float]] = field(default_factory=dict)
    # At every front-camera frame, whoever drove: the expert's plan from that state (its speed
    # is the car's, its speed slope the acceleration it asks), the label that
    # `drivelog export --relabel expert` gives the frames the policy drove (DAgger).
    expert: dict[str, list[float]] = field(default_factory=dict)


class Referee(gymnasium.Wrapper[dict[str, Any], NDArray[Any], dict[str, Any], NDArray[Any]]):
    """The safety driver and the scores over `env`; `result` is the episode's so far."""

    def __init__(self, env: gymnasium.Env[dict[str, Any], NDArray[Any]]) -> None:
        super().__init__(env)
        sim = env.unwrapped
        if not isinstance(sim, DrivingEnv):
            raise TypeError(f"the referee watches a DrivingEnv, not {type(sim).__name__}")
        self.sim = sim
        sim.supervisor = self

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        sim = self.sim
        assert sim.attempt is not None
        self.result = AttemptResult(sim.attempt.name, sim.pace is not None)
        self.result.parked_m = info["parked_m"]
        self.result.trace = {name: [] for name in (*TRACED, "engaged", "intervention")}
        self.result.plans = {name: [] for name in PLANNED}
        self.result.expert = {name: [] for name in LABELLED}
        self.takeover_s = 0.0
        self.turn_spans = turn_spans(sim.path, sim.commands, sim.cfg.safety)
        self.turn_failed: dict[int, bool] = {}  # per turn the policy drove some of its span
        self.stop: int | None = None  # the stop behind the pace car being scored
        self.stops_seen = 0  # the pace car's stops that were scored or passed unscored
        self.anchor = (sim.car.x, sim.car.y, 0.0)  # where it was a metre from, and when
        self._label(info)
        return observation, {**info, "resumed": False}

    def step(
        self, action: NDArray[Any]
    ) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """The policy's plan at this frame; returns at the next frame the policy drives (or at
        the attempt's end), with the metres the policy drove as the reward."""
        result, sim = self.result, self.sim
        plan = np.asarray(action, dtype=np.float64)
        for name, value in zip(PLANNED, (sim.t, plan[0], plan[2]), strict=True):
            result.plans[name].append(float(value))
        driven = result.distance_m
        resumed = False
        while True:
            observation, _, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                break
            self._label(info)
            if not sim.expert_drives:
                break
            resumed = True
        if truncated:
            self.take_over(sim.t, STALL)
        if terminated or truncated:
            self._finish()
        info = {**info, "resumed": resumed, "interventions": len(result.interventions)}
        return observation, result.distance_m - driven, terminated, truncated, info

    def on_tick(self, env: DrivingEnv, tick: Tick) -> bool:
        result = self.result
        taken = len(result.interventions)
        self._record(tick)
        if env.pace is not None:
            self._score_stop(tick.gap_m)
        if not env.expert_drives:
            self._watch(tick)
        elif self._may_hand_back(tick.where, tick.gap_m):
            env.hand_back()
        if not env.expert_drives and self._stalled(tick.t, tick.gap_m):
            self.take_over(tick.t, STALL)
        if len(result.interventions) > taken:
            result.trace["intervention"][-1] = result.interventions[-1].kind
        return len(result.interventions) < env.cfg.max_interventions

    def take_over(self, t: float, kind: int) -> None:
        """The safety driver takes over: an intervention of `kind`, which fails the turn whose
        command or zone the car is in, and the stop being scored."""
        sim, result = self.sim, self.result
        car, s_m = sim.car, sim.route_s
        command = int(sim.commands[sim.i])
        result.interventions.append(Intervention(t, s_m, kind, car.x, car.y, command))
        result.stalled = result.stalled or kind == STALL
        self.takeover_s = s_m
        sim.take_over()
        for k in self._turns_here():
            self.turn_failed[k] = True
        if self.stop is not None:
            result.stops[self.stop] = False

    def _label(self, info: dict[str, Any]) -> None:
        expert: Plan = info["expert"]
        values = (info["t"], expert.speed, expert.speed_slope, expert.steering)
        for name, value in zip(LABELLED, values, strict=True):
            self.result.expert[name].append(float(value))

    def _record(self, tick: Tick) -> None:
        sim, trace = self.sim, self.result.trace
        car = sim.car
        throttle, brake = pedals(tick.asked_mps2, car.v)
        lead_s = sim.pace.s if sim.pace is not None else float("nan")
        values = (
            tick.t,
            car.x,
            car.y,
            car.yaw,
            car.v,
            car.accel,
            car.yaw_rate,
            np.degrees(car.delta) * STEERING_RATIO,
            throttle,
            brake,
            sim.route_s,
            lead_s,
            not sim.expert_drives,
            -1,
        )
        for name, value in zip(trace, values, strict=True):
            trace[name].append(float(value))

    def _watch(self, tick: Tick) -> None:
        """The policy drove this tick: count its metres and the turns it drives, and take over
        at the environment's event."""
        result, sim = self.result, self.sim
        result.distance_m += tick.moved_m
        if sim.commands[sim.i] == STRAIGHT:
            result.lane_following_m += tick.moved_m
        for k in self._turns_here():
            self.turn_failed.setdefault(k, False)
        if tick.event is not None:
            self.take_over(tick.t, tick.event)

    def _turns_here(self) -> list[int]:
        """The turns whose span holds the car: from their command's onset to their zone's end."""
        s = self.sim.route_s
        return [k for k, (start, end) in self.turn_spans.items() if start <= s <= end]

    def _may_hand_back(self, where: Where, gap: float) -> bool:
        sim = self.sim
        safety, pace = sim.cfg.safety, sim.pace
        return (
            abs(where.lateral_m) < safety.back_on_lane_m
            and abs(np.degrees(where.heading_error)) < safety.back_heading_deg
            and sim.route_s >= self.takeover_s + safety.hand_back_after_m
            and sim.zone is None
            and not (pace is not None and pace.standing and gap < safety.max_follow_gap_m)
        )

    def _stalled(self, t: float, gap: float) -> bool:
        """The policy has kept the car within a metre for `stall_s`, with no reason to (waiting
        behind the standing pace car is a reason, and restarts the clock)."""
        sim = self.sim
        car = sim.car
        blocked = sim.pace is not None and sim.pace.standing
        blocked = blocked and gap < sim.cfg.safety.stop_within_m
        if blocked or np.hypot(car.x - self.anchor[0], car.y - self.anchor[1]) > 1.0:
            self.anchor = (car.x, car.y, t)
        return t - self.anchor[2] > sim.cfg.stall_s

    def _score_stop(self, gap: float) -> None:
        """The stops behind the pace car: one is scored when the pace car starts to slow for a
        stop within `stop_within_m` ahead of the car while the policy drives (or comes that
        close while it slows or stands), a success unless a takeover comes before the pace car
        drives on."""
        sim = self.sim
        pace = sim.pace
        assert pace is not None
        if not pace.stopping:
            self.stop = None
            self.stops_seen = pace.stops
            return
        unscored = self.stop is None and self.stops_seen < pace.stops
        if unscored and not sim.expert_drives and gap < sim.cfg.safety.stop_within_m:
            self.result.stops.append(True)
            self.stop, self.stops_seen = len(self.result.stops) - 1, pace.stops

    def _finish(self) -> None:
        # A turn counts where the policy drove some of its span, and failed or got past its end.
        sim = self.sim
        self.result.completed = sim.completed
        self.result.seconds = sim.t
        reached = sim.route_s
        self.result.turns = [
            (sim.path.junctions[k].action, not failed)
            for k, failed in sorted(self.turn_failed.items())
            if failed or reached > sim.path.junctions[k].s_end
        ]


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


def drive_attempt(
    attempt: Attempt,
    policy: Policy,
    cfg: LoopConfig | None = None,
    seed: int = 0,
    *,
    world: World | None = None,
    cameras: Sequence[str] = (),
    size: tuple[int, int] = CPU_IMAGE_SIZE,
) -> AttemptResult:
    """Drive one attempt with `policy`, seen by `cameras` of `world` (default: the test town)
    at `size`; the same inputs give the same result, bit for bit."""
    env = Referee(DrivingEnv(world, cfg, cameras, size))
    observation, info = env.reset(seed=seed, options={"attempt": attempt})
    done = False
    while not done:
        action = policy.plan(observation, info).action()
        observation, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    return env.result
