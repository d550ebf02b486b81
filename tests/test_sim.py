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
from drivelog.sim.car import Plan
from drivelog.sim.env import ENV_ID, DrivingEnv, LoopConfig
from drivelog.sim.route import LEFT, STRAIGHT, route_through
from drivelog.sim.safety import INTERVENTIONS
from drivelog.sim.town import Attempt, town_attempts
from drivelog.sim.world import StreetGrid
from pipelines.synth import run_synth

#: What `drivelog synth --minutes 0.5 --seed 0 --camera-size 64x36 --labels` wrote before the
#: simulator was drivelog.sim (commit c684298, the synth driver's inline lead car): the move
#: changed no byte. A change of the renderer, the driver or the writer changes these on purpose;
#: then say so in the commit, and bump the format where readers must know.
PINNED_SYNTH_MCAP = "cf0b8fab0ddbc4db1f43dc6b738f0b9b39419f49864635448b8b16f5bc57412b"
PINNED_SYNTH_TRUTH = "7c52194e41bce1727125789fa3d715a97e8fa755b433fd97edf276b7fd1c9038"

TURN = Attempt(
    "T", "forward", route_through(StreetGrid(seed=7), (0, 0), 0, [STRAIGHT, LEFT, STRAIGHT])
)


def as_action(plan: Plan) -> np.ndarray:
    return np.array([plan.speed, plan.speed_slope, plan.steering, plan.steering_slope])


def run_episode(env: gymnasium.Env[Any, Any], policy: Any, **reset: Any) -> dict[str, Any]:
    observation, info = env.reset(**reset)
    steps, reward, events = 0, 0.0, []
    while True:
        observation, r, terminated, truncated, info = env.step(
            as_action(policy.plan(observation, info))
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


def test_a_policy_sees_its_cameras_the_command_and_its_speed_and_nothing_else() -> None:
    env = DrivingEnv(cameras=("front", "left"), size=(64, 36))
    observation, info = env.reset(seed=0, options={"attempt": "A-forward"})
    assert set(observation) == {"cameras", "command", "speed"}
    assert observation["cameras"].shape == (2, 36, 64, 3)
    assert env.observation_space.contains(observation)
    for _ in range(30):
        observation, _, _, _, info = env.step(as_action(info["expert"]))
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
        _, _, _, _, info = env.step(as_action(info["expert"]))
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
        _, _, terminated, truncated, info = env.step(as_action(SteerStraight().plan({}, info)))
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
    cfg = SynthConfig(minutes=0.5, seed=0, camera_width=64, camera_height=36, labels=True)
    made = run_synth(tmp_path / "d.mcap", "mcap", cfg)
    assert hashlib.sha256(made.log.read_bytes()).hexdigest() == PINNED_SYNTH_MCAP
    assert hashlib.sha256(made.truth.read_bytes()).hexdigest() == PINNED_SYNTH_TRUTH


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
