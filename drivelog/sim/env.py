"""The closed loop as a Gymnasium environment: a policy drives a route of a world.

Time runs at 100 Hz (the car, the pace car). A step is one front-camera frame (15 Hz): the
action is the policy's motion plan at the frame (`drivelog.sim.car.Plan` as four numbers: value
and slope per second of speed, m/s, and of steering, 1 at 450 degrees of steering wheel), which
reaches the actuators `latency_s` later; the low-level controller follows the plan's line in time
from its frame (`drivelog.sim.car.track`). The observation is what a policy may see at the next
frame: the cameras' images, the route command and the car's speed. `info` holds what it may not:
the route distance and index, the car's pose, the pace car, the parked cars, the expert's plan
from this state (for baselines and for labelling, as DAgger does) and the events of the step.

An event is what a safety driver would take over for (drivelog.sim.safety.takeover: a close call
with another car, a wheel over the lane's edge, named by the paper's intervention types). Alone,
the environment ends an episode at its first event (`terminated`, as a crash would) or at the
route's end (`terminated`, `info["completed"]`), and cuts it at the time an attempt at 0.5 m/s
would take (`truncated`). A supervisor (drivelog.drive.referee.Referee) instead watches every
tick, takes over (`take_over`: the expert drives, the actions are ignored) and hands back.
"""

from __future__ import annotations

import zlib
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple, Protocol

import gymnasium
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from drivelog.config import RouteConfig
from drivelog.settings import CPU_IMAGE_SIZE
from drivelog.sim.cameras import Cameras, Pose
from drivelog.sim.car import CAN_HZ, Car, CarLimits, Plan, track, wrap
from drivelog.sim.driver import Expert, nearest_index
from drivelog.sim.parked import gap_ahead, near, park_cars, passing_line
from drivelog.sim.parked import poses as parked_poses
from drivelog.sim.safety import INTERVENTIONS, SafetyConfig, Situation, junction_zone, takeover
from drivelog.sim.town import Attempt, Town, World, route_commands
from drivelog.sim.traffic import LENGTH_M as PACE_LENGTH_M
from drivelog.sim.traffic import PaceCar

#: `gymnasium.make(ENV_ID, ...)` makes a DrivingEnv once this module is imported.
ENV_ID = "drivelog/Drive-v0"
FRAME_HZ, TICK_HZ = 15, 100  # a frame on the ticks k with (15 k mod 100) < 15
DT = 1.0 / CAN_HZ
PACE_CAR_MAX_MPS = 15 / 3.6  # the paper's pace car: up to 15 km/h
#: The action's bounds (speed, speed slope, steering, steering slope), wider than anything the
#: car can follow (steering 1.05 is the wheel's lock); actions are clipped to them.
ACTION_LOW = np.array([-50.0, -50.0, -2.0, -50.0], dtype=np.float32)
ACTION_HIGH = -ACTION_LOW
MAX_SPEED_MPS = 50.0  # the observation's bound
RENDER_SIZE = (320, 180)


@dataclass(frozen=True)
class LoopConfig:
    """The closed loop's settings (docs/drive.md); the referee's are the last two."""

    latency_s: float = 0.1  # from a frame to its plan reaching the actuators
    speed_gain: float = 1.2  # 1/s: the speed controller's proportional gain (the synth driver's)
    traffic: bool = False  # a pace car ahead, which stops now and then
    pace_car_gap_m: float = 20.0  # where it starts, ahead of the car
    # How far before each turn its command comes on: the policy's training data's own
    # (annotate-routes' lookahead_m), so that a command means in the loop what it meant there.
    command_onset_m: float = RouteConfig().lookahead_m
    # Parked cars at the kerb of the route's lane, on average this many per km (sim.parked).
    parked_cars_per_km: float = 0.0
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    limits: CarLimits = field(default_factory=CarLimits)
    max_interventions: int = 5  # the paper ends an attempt at five
    stall_s: float = 30.0  # a car kept within a metre this long has stalled


class Where(NamedTuple):
    """Where the car is against its lane, and which junction's zone it is in."""

    lateral_m: float  # + left of the lane's centre
    heading_error: float  # rad, the car's heading minus the route's
    action: int | None  # the route's action at the junction whose zone holds the car


@dataclass(frozen=True)
class Tick:
    """One 100 Hz step, as a supervisor sees it after the car and the pace car moved."""

    t: float
    moved_m: float
    asked_mps2: float  # the acceleration asked of the drivetrain, after its limits
    where: Where
    gap_m: float  # bumper to bumper to the pace car at the tick's start; inf without one
    lead_v: float
    event: int | None  # the takeover the situation calls for while the policy drives


class Supervisor(Protocol):
    def on_tick(self, env: DrivingEnv, tick: Tick) -> bool:
        """Called after every tick; False ends the episode."""
        ...


class DrivingEnv(gymnasium.Env[dict[str, Any], NDArray[Any]]):
    """A policy drives an attempt of `world` (default: the test town), seen by `cameras` (some
    of front, left, right; none: no images) at `size` (width, height)."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": FRAME_HZ}  # noqa: RUF012

    def __init__(
        self,
        world: World | None = None,
        cfg: LoopConfig | None = None,
        cameras: Sequence[str] = ("front",),
        size: tuple[int, int] = CPU_IMAGE_SIZE,
        render_mode: str | None = None,
    ) -> None:
        self.world = world or Town()
        self.cfg = cfg or LoopConfig()
        self.sensor = (
            Cameras(self.world.grid, self.world.brightness, cameras, size) if cameras else None
        )
        observation: dict[str, spaces.Space[Any]] = {
            "command": spaces.Discrete(3),
            "speed": spaces.Box(0.0, MAX_SPEED_MPS, (1,), np.float32),
        }
        if self.sensor is not None:
            self.camera_shape = (len(self.sensor.names), size[1], size[0], 3)
            observation["cameras"] = spaces.Box(0, 255, self.camera_shape, np.uint8)
        self.observation_space = spaces.Dict(observation)
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self.render_mode = render_mode
        # What render() shows: the front camera at 320x180, whoever drives.
        self.viewer = (
            Cameras(self.world.grid, self.world.brightness, ("front",), RENDER_SIZE)
            if render_mode
            else None
        )
        self.supervisor: Supervisor | None = None
        self.attempt: Attempt | None = None
        self.over = True

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """A new episode. `options["attempt"]`: an Attempt, or the name or index of one of the
        world's (default: one drawn with the seed). The seed also draws the expert's speeds and
        the pace car's stops."""
        super().reset(seed=seed)
        attempt = self._attempt((options or {}).get("attempt"))
        run_seed = seed if seed is not None else int(self.np_random.integers(2**31))
        cfg, path = self.cfg, attempt.path
        self.attempt, self.path = attempt, path
        self.commands = route_commands(path, RouteConfig(lookahead_m=cfg.command_onset_m))
        self.parked = park_cars(
            path,
            cfg.parked_cars_per_km,
            np.random.default_rng([run_seed, 0x9A4C, zlib.crc32(attempt.name.encode())]),
        )
        self.line = passing_line(path, self.parked)
        self.parked_poses = parked_poses(path, self.parked)
        self.expert = Expert(path, run_seed, line=self.line)
        self.pace = (
            PaceCar(
                path,
                self.expert.envelope,
                cfg.pace_car_gap_m + PACE_LENGTH_M,
                0.0,
                PACE_CAR_MAX_MPS,
                np.random.default_rng([run_seed, 0x9ACE]),
                self.line,
            )
            if cfg.traffic
            else None
        )
        self.car = Car(float(path.x[0]), float(path.y[0]), float(path.heading[0]))
        self.pending: deque[tuple[float, float, Plan]] = deque()  # (applies at, frame t, plan)
        self.active: tuple[float, Plan] | None = None  # (frame t, plan) the controller tracks
        self.expert_drives = False
        self.zone: int | None = None  # the junction zone the car is in
        self.zone_yaw = 0.0  # the car's heading as it entered it
        self.lateral = 0.0  # the car's distance left of the lane's centre
        self.i = 0  # the car's sample on the route
        self.end_i = len(path.s) - 1 - int(4.0 / path.step_m)
        # However slow the policy, an attempt ends: at 0.5 m/s on average it has stalled.
        self.max_ticks = int(path.s[-1] / 0.5 * CAN_HZ)
        self.k, self.completed, self.over = 0, False, False
        self._locate()
        return self._observe(), self._info([])

    def step(
        self, action: NDArray[Any]
    ) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Drive to the next frame under `action` (ignored while the expert drives)."""
        if self.attempt is None:
            raise RuntimeError("reset the environment before stepping it")
        if self.over:
            raise RuntimeError("the episode is over; reset the environment")
        values = np.clip(np.asarray(action, dtype=np.float64), ACTION_LOW, ACTION_HIGH)
        t, start = self.t, self.route_s
        if not self.expert_drives:
            self.pending.append((t + self.cfg.latency_s, t, Plan(*map(float, values))))
        events: list[int] = []
        terminated = truncated = False
        while True:
            go_on = self._advance(events)
            self.k += 1
            if not go_on:
                terminated = True
                break
            if self.k >= self.max_ticks:
                truncated = True
                break
            self._locate()
            if self.completed:
                terminated = True
                break
            if self._frame():
                break
        self.over = terminated or truncated
        reward = self.route_s - start
        return self._observe(), reward, terminated, truncated, self._info(events)

    def render(self) -> NDArray[np.uint8] | None:
        """With render_mode "rgb_array": the front camera's RGB image now, at 320x180."""
        if self.viewer is None or self.attempt is None:
            return None
        return self.viewer.images(*self._scene())[0]

    def take_over(self) -> None:
        """The expert drives from now on; the plans on their way are dropped."""
        self.expert_drives, self.active = True, None
        self.pending.clear()

    def hand_back(self) -> None:
        """The policy drives again, from its next plan on."""
        self.expert_drives = False

    @property
    def t(self) -> float:
        return self.k * DT

    @property
    def route_s(self) -> float:
        return float(self.path.s[self.i])

    def _attempt(self, chosen: Attempt | str | int | None) -> Attempt:
        if isinstance(chosen, Attempt):
            return chosen
        attempts = self.world.attempts()
        if chosen is None:
            return attempts[int(self.np_random.integers(len(attempts)))]
        if isinstance(chosen, str):
            named = {a.name: a for a in attempts}
            if chosen not in named:
                raise ValueError(f"no attempt {chosen!r}; the world has {', '.join(named)}")
            return named[chosen]
        return attempts[chosen]

    def _frame(self) -> bool:
        return (self.k * FRAME_HZ) % TICK_HZ < FRAME_HZ

    def _locate(self) -> None:
        """Where the car is on its route at tick k, and the pace car ahead of it."""
        path, car = self.path, self.car
        self.i = nearest_index(path, car.x, car.y, self.i)
        self.completed = self.i >= self.end_i
        self.gap, self.lead_v = self._gap()

    def _gap(self) -> tuple[float, float]:
        """Bumper-to-bumper gap to the pace car and its speed; inf once it has left the route."""
        pace = self.pace
        if pace is None or not pace.on_route:
            return float("inf"), 0.0
        return pace.s - self.route_s - PACE_LENGTH_M, pace.v

    def _advance(self, events: list[int]) -> bool:
        """Tick k: the controller, the car, the pace car, then the event and the supervisor."""
        t, car = self.k * DT, self.car
        while self.pending and self.pending[0][0] <= t + 1e-9:
            _, frame_t, plan = self.pending.popleft()
            self.active = (frame_t, plan)
        if not self.expert_drives and self.active is not None:
            frame_t, plan = self.active
            delta, accel = track(plan, t - frame_t, car, self.cfg.speed_gain)
        else:
            delta, accel = self.expert.controls(car, self.i, self.gap, self.lead_v)
        before = (car.x, car.y)
        asked = car.step(delta, accel, self.cfg.limits, DT)
        moved = float(np.hypot(car.x - before[0], car.y - before[1]))
        if self.pace is not None:
            self.pace.step(DT)
        where = self._where()
        event = None if self.expert_drives else self._event(where)
        tick = Tick(t, moved, asked, where, self.gap, self.lead_v, event)
        if self.supervisor is not None:
            return self.supervisor.on_tick(self, tick)
        if event is not None:
            events.append(event)
            return False
        return True

    def _where(self) -> Where:
        car, path, i = self.car, self.path, self.i
        heading = path.heading[i]
        self.lateral = float(
            (car.y - path.y[i]) * np.cos(heading) - (car.x - path.x[i]) * np.sin(heading)
        )
        zone = junction_zone(path, float(path.s[i]), self.cfg.safety)
        if zone != self.zone:
            self.zone, self.zone_yaw = zone, car.yaw
        action = path.junctions[zone].action if zone is not None else None
        from_line = self.lateral - (float(self.line[i]) if self.line is not None else 0.0)
        return Where(from_line, wrap(car.yaw - heading), action)

    def _event(self, where: Where) -> int | None:
        standing = self.pace is not None and self.pace.standing
        clearance = self.cfg.safety.obstacle_clearance_m
        situation = Situation(
            where.lateral_m,
            where.heading_error,
            wrap(self.car.yaw - self.zone_yaw),
            where.action,
            self.gap,
            self.car.v - self.lead_v,
            standing,
            gap_ahead(self.parked, self.route_s, self.lateral, clearance),
            self.car.v,
        )
        return takeover(situation, self.cfg.safety)

    def _observe(self) -> dict[str, Any]:
        observation: dict[str, Any] = {
            "command": int(self.commands[self.i]),
            "speed": np.array([min(self.car.v, MAX_SPEED_MPS)], dtype=np.float32),
        }
        if self.sensor is not None:
            if self.expert_drives:  # no policy looks: not rendered
                observation["cameras"] = np.zeros(self.camera_shape, np.uint8)
            else:
                observation["cameras"] = np.stack(self.sensor.images(*self._scene()))
        return observation

    def _scene(self) -> tuple[Pose, Pose | None, list[Pose]]:
        """What the cameras see: the car's pose, the pace car's, the parked cars near."""
        pose = (self.car.x, self.car.y, self.car.yaw)
        lead = self.pace.pose() if self.pace is not None and self.pace.on_route else None
        return pose, lead, near(self.parked, self.parked_poses, self.route_s)

    def _info(self, events: list[int]) -> dict[str, Any]:
        car = replace(self.car)
        return {
            "t": self.t,
            "route_s": self.route_s,
            "route_index": self.i,
            "car": car,
            "lead_gap_m": self.gap,
            "lead_speed": self.lead_v,
            "parked_m": [parked.s_m for parked in self.parked],  # the parked cars' rears
            "expert": self.expert.plan(car, self.i, self.gap, self.lead_v),
            "expert_drives": self.expert_drives,
            "completed": self.completed,
            "events": [INTERVENTIONS[kind] for kind in events],
        }


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point=f"{__name__}:DrivingEnv")
