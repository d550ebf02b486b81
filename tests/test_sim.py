"""drivelog.sim: one simulator, the closed loop as a Gymnasium environment, the referee over it."""

from __future__ import annotations

import ast
import hashlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from drivelog.config import SynthConfig
from drivelog.drive.policies import ExpertPolicy
from drivelog.drive.referee import Referee, drive_attempt
from drivelog.routes import LEFT, RIGHT, STRAIGHT
from drivelog.sim import parked
from drivelog.sim.car import Plan
from drivelog.sim.driver import Expert
from drivelog.sim.env import ENV_ID, DrivingEnv, LoopConfig
from drivelog.sim.parked import ParkedCar, gap_ahead, park_cars
from drivelog.sim.render import RIG, CameraRenderer
from drivelog.sim.route import build_route, route_through
from drivelog.sim.safety import INTERVENTIONS, SafetyConfig, Situation, takeover
from drivelog.sim.town import Attempt, town_attempts
from drivelog.sim.world import StreetGrid
from drivelog.synth.log import SyntheticDrive
from pipelines.synth import run_synth

#: What `drivelog synth --minutes 0.5 --seed 0 --camera-size 64x36 --labels` wrote before the
#: simulator was drivelog.sim (commit c684298, the synth driver's inline lead car): neither the
#: move nor parked cars changed a byte of the log. The truth file gained the config's
#: `parked_cars_per_km` and the `parked_cars` list (c684298's was 7c52194e...). A change of the
#: renderer, the driver or the writer changes these on purpose; then say so in the commit, and
#: bump the format where readers must know.
#: The log's bytes are not the same on every machine this project has run on: the same code
#: (a8fbd37) wrote the first on the machine CI ran on then and the second on an AVX-512 Xeon,
#: with the same lock and the same truth file. The cause is not found (neither NumPy's nor
#: OpenCV's SIMD paths change it there); each machine's is held to its own.
PINNED_SYNTH_MCAP = (
    "cf0b8fab0ddbc4db1f43dc6b738f0b9b39419f49864635448b8b16f5bc57412b",
    "4fbaa00addb6c793fadad9c1cdf32383b72103c1504eda070515b9196e707343",
)
#: The truth's config gained `turn_share` (its default: the log's bytes as before); without
#: that key the file is what it was, 3eefb0eb..., and, before `camera_width` and
#: `camera_height` became `camera_size` (the log's bytes unchanged), b5e9cdc5...
PINNED_SYNTH_TRUTH = "4396a67c85e699f9c5672a46beaaa664b17e9a49cbe96abc73dac6a4dd6fd5e6"
#: What the renderer drew (image, classes, depth, pace-car pixels) for the views of
#: test_the_renderer_draws_what_it_drew_before_it_was_made_faster, at b260aee, the renderer
#: before issue 37 made it three times faster (on the machine CI runs on; another machine may
#: hold its own, as PINNED_SYNTH_MCAP's do).
PINNED_RENDER = ("32fd4dc75feb69580b718ad93af65618c05cf7c1c54913b8262dde8e7337b412",)

TURN = Attempt(
    "T", "forward", route_through(StreetGrid(seed=7), (0, 0), 0, [STRAIGHT, LEFT, STRAIGHT])
)


def run_episode(env: gymnasium.Env[Any, Any], policy: Any, **reset: Any) -> dict[str, Any]:
    observation, info = env.reset(**reset)
    steps, reward, events = 0, 0.0, []
    while True:
        observation, r, terminated, truncated, info = env.step(
            policy.plan(observation, info).action()
        )
        steps, reward = steps + 1, reward + r
        events += info.get("events", [])
        if terminated or truncated:
            return {"info": info, "steps": steps, "reward": reward, "events": events}


class SteerStraight:
    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        return Plan(7.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("cameras", [(), ("front",), ("front", "left", "right")])
def test_the_environment_passes_gymnasiums_own_checker(cameras: tuple[str, ...]) -> None:
    check_env(DrivingEnv(cameras=cameras, size=(64, 36)), skip_render_check=True)


def test_it_renders_the_front_camera_for_videos() -> None:
    env = DrivingEnv(cameras=(), render_mode="rgb_array")
    check_env(env)  # with the render checks
    env.reset(seed=0, options={"attempt": 0})
    frame = env.render()
    assert frame is not None and frame.shape == (180, 320, 3) and frame.dtype == np.uint8
    assert DrivingEnv(cameras=()).render() is None
    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array'"):
        DrivingEnv(render_mode="human")


def test_a_policy_sees_its_cameras_the_command_and_its_speed_and_nothing_else() -> None:
    env = DrivingEnv(cameras=("front", "left"), size=(64, 36))
    observation, info = env.reset(seed=0, options={"attempt": "A-forward"})
    assert set(observation) == {"cameras", "command", "speed"}
    assert observation["cameras"].shape == (2, 36, 64, 3)
    assert env.observation_space.contains(observation)
    for _ in range(30):
        observation, _, _, _, info = env.step(info["expert"].action())
        assert env.observation_space.contains(observation)
    assert observation["speed"][0] == pytest.approx(info["car"].v, abs=1e-6)
    assert info["car"].v > 0
    assert observation["cameras"].std() > 10  # rendered, not blank
    # The privileged state is in info only.
    assert {"route_s", "route_index", "car", "lead_gap_m", "expert"} <= set(info)


def test_a_step_is_one_front_camera_frame() -> None:
    env = DrivingEnv(cameras=())
    _, info = env.reset(seed=0, options={"attempt": 0})
    times = [info["t"]]
    for _ in range(45):
        _, _, _, _, info = env.step(info["expert"].action())
        times.append(info["t"])
    assert times[-1] == pytest.approx(3.0)  # 45 frames at 15 Hz
    assert set(np.round(np.diff(times), 2)) == {0.06, 0.07}  # 6 or 7 ticks at 100 Hz


def test_alone_the_environment_ends_the_episode_at_its_first_event() -> None:
    """Without a safety driver, the first event ends the episode, as a crash would: a car that
    holds its wheel straight at a left turn goes on straight (the paper's disobeyed navigation)."""
    episode = run_episode(DrivingEnv(cameras=()), SteerStraight(), options={"attempt": TURN})
    info = episode["info"]
    assert episode["events"] == ["disobeyed_navigation"] and not info["completed"]
    left = TURN.path.junctions[1]
    assert left.s_start - 15 < info["route_s"] < left.s_end


def test_the_expert_drives_every_attempt_to_its_end_without_an_event() -> None:
    env = DrivingEnv(cameras=())
    for attempt in town_attempts():
        episode = run_episode(env, ExpertPolicy(), seed=0, options={"attempt": attempt})
        assert episode["info"]["completed"] and episode["events"] == []
        # The reward is route progress: the whole route, less the last few metres.
        assert attempt.path.s[-1] - 5 < episode["reward"] <= attempt.path.s[-1]


def test_the_same_seed_gives_the_same_episode_and_the_seed_draws_the_attempt() -> None:
    env = DrivingEnv(cameras=("front",), size=(32, 18), cfg=LoopConfig(traffic=True))

    def start(seed: int) -> tuple[str, np.ndarray]:
        env.reset(seed=seed)
        observation, _, _, _, _ = env.step(np.array([5.0, 0.0, 0.0, 0.0]))
        assert env.attempt is not None
        return env.attempt.name, observation["cameras"]

    first, again = start(3), start(3)
    assert first[0] == again[0] and np.array_equal(first[1], again[1])
    assert len({start(seed)[0] for seed in range(12)}) > 1


def test_gymnasium_makes_it_by_name() -> None:
    env = gymnasium.make(ENV_ID, cameras=())
    episode = run_episode(env, SteerStraight(), seed=0, options={"attempt": TURN})
    assert episode["events"] == ["disobeyed_navigation"]


def test_the_referee_wraps_the_environment_and_drive_is_a_loop_over_it() -> None:
    """The referee's result through the wrapper, driven by hand, is drive_attempt's; with it the
    first event is a takeover, the expert drives on, and the attempt reaches the route's end."""
    env = Referee(gymnasium.make(ENV_ID, cameras=()))
    episode = run_episode(env, SteerStraight(), seed=0, options={"attempt": TURN})
    result, looped = env.result, drive_attempt(TURN, SteerStraight())
    assert replace(result, trace={}) == replace(looped, trace={})
    assert all(
        np.array_equal(result.trace[k], looped.trace[k], equal_nan=True) for k in looped.trace
    )
    assert (
        result.completed and INTERVENTIONS[result.interventions[0].kind] == "disobeyed_navigation"
    )
    assert episode["info"]["interventions"] == len(result.interventions)
    assert episode["events"] == []  # the referee took over instead
    with pytest.raises(TypeError, match="DrivingEnv"):
        Referee(gymnasium.make("CartPole-v1"))


def test_the_policy_sees_only_the_frames_it_drives_and_is_told_when_it_resumes() -> None:
    env = Referee(DrivingEnv(cameras=()))
    _, info = env.reset(seed=0, options={"attempt": TURN})
    resumed, gaps, last = [], [], info["t"]
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(SteerStraight().plan({}, info).action())
        done = terminated or truncated
        if not done:
            resumed.append(info["resumed"])
            gaps.append(info["t"] - last)
            last = info["t"]
    assert sum(resumed) == len(env.result.interventions) > 0  # each takeover, its hand-back
    assert max(gaps) > 2.0 and np.median(gaps) < 0.071  # 6 or 7 ticks, but across a takeover


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="cameras must be some of front, left, right"):
        DrivingEnv(cameras=("rear",))
    env = DrivingEnv(cameras=())
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="no attempt 'C-forward'; the world has A-forward"):
        env.reset(options={"attempt": "C-forward"})
    env.reset(seed=0, options={"attempt": TURN})
    while not env.step(np.array([7.0, 0.0, 0.0, 0.0]))[2]:
        pass
    with pytest.raises(RuntimeError, match="the episode is over"):
        env.step(np.zeros(4))


def test_synth_logs_are_byte_for_byte_what_they_were_before_the_simulator_moved(
    tmp_path: Path,
) -> None:
    cfg = SynthConfig(minutes=0.5, seed=0, camera_size=(64, 36), labels=True)
    made = run_synth(tmp_path / "d.mcap", "mcap", cfg)
    assert hashlib.sha256(made.log.read_bytes()).hexdigest() in PINNED_SYNTH_MCAP
    assert hashlib.sha256(made.truth.read_bytes()).hexdigest() == PINNED_SYNTH_TRUTH


def test_the_renderer_draws_what_it_drew_before_it_was_made_faster() -> None:
    grid = StreetGrid(seed=4)
    views = [  # along a street with a parked car either side, at a junction close behind the
        # pace car, off the road among buildings, in a bend
        ((35.0, 1.7, 0.05), (50.0, 1.9, 0.0), [(70.0, 5.0, 0.0), (41.0, -5.5, np.pi)]),
        ((76.0, -1.5, 0.6), (79.0, 4.0, 1.4), []),
        ((120.0, 30.0, 2.5), None, [(100.0, 45.0, 1.0)]),
        ((1.5, 230.0, 1.5), (1.9, 236.0, 1.6), [(-3.5, 260.0, 1.57)]),
    ]
    drawn = hashlib.sha256()
    for size in ((320, 180), (97, 41)):
        for camera in RIG:
            renderer = CameraRenderer(grid, camera, *size)
            for pose, lead, parked_cars in views:
                frame = renderer.render(*pose, lead, 0.9, parked_cars)
                for layer in (frame.bgr, frame.segmentation, frame.depth_m, frame.lead):
                    drawn.update(np.ascontiguousarray(layer).tobytes())
    assert drawn.hexdigest() in PINNED_RENDER


def test_a_route_turns_at_its_turn_share_of_junctions_as_often_left_as_right() -> None:
    grid = StreetGrid(3)
    counts = {}
    for share in (0.0, 0.5, 0.9, 1.0):
        route = build_route(grid, 60_000.0, np.random.default_rng(0), turn_share=share)
        actions = np.array([j.action for j in route.junctions])
        counts[share] = [int((actions == a).sum()) for a in (STRAIGHT, LEFT, RIGHT)]
        turned = (actions != STRAIGHT).mean()
        assert abs(turned - share) < 0.04, (share, turned)
        if share > 0:
            left, right = counts[share][1:]
            assert abs(left - right) < 0.15 * (left + right), (share, left, right)
    assert counts[0.0][1:] == [0, 0] and counts[1.0][0] == 0


def test_the_simulator_imports_neither_synth_nor_drive() -> None:
    """synth (a recorder) and drive (a referee) build on the simulator, never the reverse."""
    package = Path(__file__).parents[1] / "drivelog" / "sim"
    for module in package.glob("*.py"):
        for node in ast.walk(ast.parse(module.read_text())):
            names = (
                [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else [alias.name for alias in node.names]
                if isinstance(node, ast.Import)
                else []
            )
            for name in names:
                assert not name.startswith(("drivelog.synth", "drivelog.drive")), (module, name)


def parked_episode(
    policy: Any, attempt: Attempt | int, per_km: float = 15.0, traffic: bool = False
) -> Referee:
    cfg = LoopConfig(parked_cars_per_km=per_km, traffic=traffic)
    env = Referee(DrivingEnv(cfg=cfg, cameras=()))
    run_episode(env, policy, seed=0, options={"attempt": attempt})
    return env


class LaneCentre:
    """The expert on the lane's centre, blind to parked cars."""

    def __init__(self, attempt: Attempt) -> None:
        self.blind = Expert(attempt.path, 0)

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        car, i = info["car"], info["route_index"]
        return self.blind.plan(car, i, info["lead_gap_m"], info["lead_speed"])


def test_parked_cars_stand_at_the_kerb_clear_of_junctions_seeded_and_only_when_asked() -> None:
    path = town_attempts()[0].path
    assert park_cars(path, 0.0, np.random.default_rng(0)) == []
    cars = park_cars(path, 15.0, np.random.default_rng(0))
    assert cars == park_cars(path, 15.0, np.random.default_rng(0))
    assert cars != park_cars(path, 15.0, np.random.default_rng(1))
    assert len(cars) >= 3
    assert np.all(np.diff([car.s_m for car in cars]) >= parked.MIN_SPACING_M)
    kerb_side = -(3.5 / 2 - parked.KERB_GAP_M - parked.WIDTH_M / 2)
    for car in cars:
        assert car.lateral_m == pytest.approx(kerb_side)
        for j in path.junctions:
            before = car.s_m + parked.LENGTH_M <= j.s_start - parked.JUNCTION_CLEAR_M
            assert before or car.s_m >= j.s_end + parked.AFTER_JUNCTION_M


@pytest.mark.parametrize("traffic", [False, True])
def test_the_expert_passes_every_parked_car_without_an_event(traffic: bool) -> None:
    """Every attempt of the test town; behind the pace car (three times slower to simulate)
    one route, both ways."""
    attempts = town_attempts()
    for k, attempt in enumerate(attempts[:2] if traffic else attempts):
        env = parked_episode(ExpertPolicy(), k, traffic=traffic)
        assert env.result.completed and not env.result.interventions, attempt.name
        assert len(env.result.parked_m) >= 2


def test_a_car_that_keeps_to_the_lane_centre_is_taken_over_for_the_parked_car() -> None:
    """The paper's obstacle: the static thing in the way. Each takeover for it comes just
    before a parked car; the expert then swings out and the attempt goes on."""
    attempt = town_attempts()[0]
    result = parked_episode(LaneCentre(attempt), attempt).result
    obstacles = [i for i in result.interventions if INTERVENTIONS[i.kind] == "obstacle"]
    assert obstacles
    for taken in obstacles:
        ahead = [s - taken.s_m for s in result.parked_m if s > taken.s_m - 5]
        assert 0 < min(ahead) < 30
    # Without parked cars the same driver is the expert: no intervention.
    assert not parked_episode(LaneCentre(attempt), attempt, per_km=0.0).result.interventions


def test_the_safety_rule_names_a_parked_car_in_the_way_an_obstacle() -> None:
    cfg = SafetyConfig()
    calm = Situation(0.0, 0.0, 0.0, None, float("inf"), 0.0, False)
    assert takeover(calm, cfg) is None
    assert takeover(replace(calm, obstacle_gap_m=30.0, speed_mps=10.0), cfg) is None  # 3 s
    ahead = replace(calm, obstacle_gap_m=12.0, speed_mps=10.0)  # 1.2 s
    assert INTERVENTIONS[takeover(ahead, cfg) or 0] == "obstacle"
    beside = replace(calm, obstacle_gap_m=0.0, speed_mps=0.0)
    assert INTERVENTIONS[takeover(beside, cfg) or 0] == "obstacle"
    close_to_the_pace_car = replace(ahead, gap_m=0.5)  # the moving car first
    assert INTERVENTIONS[takeover(close_to_the_pace_car, cfg) or 0] == "dynamic_vehicle"
    # Sideways: in the way only closer than the two half widths and the clearance.
    lateral = parked.LATERAL_M + parked.WIDTH_M + cfg.obstacle_clearance_m
    car = ParkedCar(20.0)
    assert gap_ahead([car], 0.0, lateral - 0.01, cfg.obstacle_clearance_m) == pytest.approx(16.3)
    assert gap_ahead([car], 0.0, lateral + 0.01, cfg.obstacle_clearance_m) == float("inf")
    assert gap_ahead([car], 30.0, 0.0, cfg.obstacle_clearance_m) == float("inf")  # passed


def test_the_cameras_see_the_parked_cars() -> None:
    env = DrivingEnv(cfg=LoopConfig(parked_cars_per_km=15.0), cameras=("front",), size=(160, 90))
    observation, info = env.reset(seed=0, options={"attempt": 0})
    first = info["parked_m"][0]
    red = 0
    while info["route_s"] < first - 8:
        observation, _, _, _, info = env.step(info["expert"].action())
        image = observation["cameras"][0].astype(int)
        red = int(((image[..., 0] > 120) & (image[..., 1] < 70) & (image[..., 2] < 70)).sum())
    assert red > 50  # the parked car's body, in PALETTE's vehicle red


def test_synth_puts_parked_cars_into_training_drives_and_swings_out_around_them() -> None:
    cfg = SynthConfig(minutes=1, seed=3, camera_size=(64, 36), parked_cars_per_km=15)
    drive = SyntheticDrive(cfg)
    assert drive.ground_truth()["parked_cars"][0]["s_m"] == drive.parked[0].s_m
    trace, path = drive.trace, drive.route
    i = path.index_at(trace.s)
    lateral = (trace.y - path.y[i]) * np.cos(path.heading[i]) - (trace.x - path.x[i]) * np.sin(
        path.heading[i]
    )
    passed = [car for car in drive.parked if car.s_m + parked.LENGTH_M < trace.s[-1]]
    assert passed
    for car in passed:
        beside = (trace.s > car.s_m - parked.CAR_FRONT_M) & (trace.s < car.s_m + parked.LENGTH_M)
        clearance = np.abs(lateral[beside] - car.lateral_m) - parked.WIDTH_M
        assert clearance.min() > 0.2
    plain = SyntheticDrive(replace(cfg, parked_cars_per_km=0.0))
    assert not plain.parked and plain.ground_truth()["parked_cars"] == []
