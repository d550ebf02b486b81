"""Who drove, in the data: a closed-loop drive's log, and a fleet's log that marks only
"autonomy engaged", ingest into frames with `engaged` and `intervention`, which export and the
loader carry through; export relabels the frames the policy drove with the expert's plan, or
leaves them out, and weighs the frames around a takeover up (docs/dagger.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from drivelog import open_dataset
from drivelog.balance import balance_weights
from drivelog.config import ExportConfig, SynthConfig
from drivelog.drive.referee import drive_attempt
from drivelog.drive.results import PROFILE
from drivelog.errors import DrivelogError
from drivelog.export import expert_frames, near_takeover, takeovers
from drivelog.loader import ShardDataset
from drivelog.routes import LEFT, STRAIGHT
from drivelog.sim.car import Plan
from drivelog.sim.env import LoopConfig
from drivelog.sim.route import route_through
from drivelog.sim.safety import TAKEOVER
from drivelog.sim.town import Attempt
from drivelog.sim.world import StreetGrid
from drivelog.synth.log import (
    DBC_NAME,
    SyntheticDrive,
    dbc_path,
    profile_toml,
    start_time_ns,
    write_log,
)
from pipelines.balance import run_balance
from pipelines.drive import _write_log
from pipelines.export import run_export
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes


def test_a_takeover_is_where_engaged_turns_off_within_an_episode() -> None:
    frames = pd.DataFrame(
        {
            "episode": [0, 0, 0, 0, 0, 0, 1, 1, 1],
            "engaged": [1, 1, 0, 0, 1, 0, 0, 1, 0],
        }
    )
    expected = [-1, -1, TAKEOVER, -1, -1, TAKEOVER, -1, -1, TAKEOVER]
    assert takeovers(frames).tolist() == expected
    # A new episode that starts disengaged after one that ended engaged is no takeover.
    across = pd.DataFrame({"episode": [0, 1], "engaged": [1, 0]})
    assert takeovers(across).tolist() == [-1, -1]


def _frames_with_targets(window_s: float = 0.0) -> pd.DataFrame:
    """One episode at 1 Hz, 10 frames, with targets over n = 2 frames: a person drives 0 to 3 s,
    the policy 4 to 6 s, a takeover at 7 s, the person again to 9 s."""
    t = np.arange(10)
    engaged = (t >= 4) & (t <= 6)
    speed, steering = 5.0 + t, 0.01 * t
    frames = pd.DataFrame(
        {
            "episode": 0,
            "timestamp_ns": t * 1_000_000_000,
            "engaged": engaged.astype(float),
            "intervention": np.where(t == 7, 1, -1),
            "weight": 0.5,
            "speed": speed,
            "steering": steering,
            "expert_steering": -0.2,
            "expert_accel": 2.0,
            "speed_0": speed,
            "speed_1": speed + 1,
            "steering_0": steering,
            "steering_1": steering + 0.01,
            "delta_0": 0.0,
            "delta_1": 1.0,
        }
    )
    frames["near_takeover"] = near_takeover(frames, window_s)
    return frames


def test_the_frames_the_policy_drove_are_left_out_or_relabelled_by_the_expert() -> None:
    frames = _frames_with_targets()
    person = frames[frames["engaged"] == 0]
    kept, counts = expert_frames(frames, 2, "none", 1.0)
    assert kept["timestamp_ns"].tolist() == person["timestamp_ns"].tolist()
    assert counts == {"policy": 3, "relabelled": 0, "near_takeover": 1}

    relabelled, counts = expert_frames(frames, 2, "expert", 1.0)
    assert counts["relabelled"] == 3 and len(relabelled) == 10
    policy = relabelled[relabelled["engaged"] == 1]
    # The expert's plan from the frame's state: its steering held, its speed ramping at its
    # acceleration from the car's speed.
    assert (policy["steering_0"] == -0.2).all() and (policy["steering_1"] == -0.2).all()
    assert policy["speed_0"].tolist() == [9.0, 10.0, 11.0]
    assert policy["speed_1"].tolist() == [11.0, 12.0, 13.0]
    mine = relabelled["engaged"] == 0
    assert relabelled[mine].equals(frames[mine])  # a person's frames keep their own future


def test_the_frames_near_a_takeover_weigh_more() -> None:
    frames = _frames_with_targets(window_s=2.0)
    kept, counts = expert_frames(frames, 2, "none", 3.0)
    # Within 2 s of the takeover at 7 s: the person's 7, 8 and 9 s (5 and 6 s were the
    # policy's, left out); the others keep their balance weight.
    weights = dict(zip(kept["timestamp_ns"] // 1_000_000_000, kept["weight"], strict=True))
    assert weights == {0: 0.5, 1: 0.5, 2: 0.5, 3: 0.5, 7: 1.5, 8: 1.5, 9: 1.5}
    assert counts["near_takeover"] == 3
    relabelled, _ = expert_frames(frames, 2, "expert", 3.0)
    # Relabelled, the states the policy drove into before it carry the expert too.
    assert relabelled["weight"].tolist() == [0.5] * 5 + [1.5] * 5


def test_relabelling_needs_the_experts_labels() -> None:
    frames = _frames_with_targets().drop(columns=["expert_steering", "expert_accel"])
    with pytest.raises(DrivelogError, match="3 frames the policy drove have no expert label"):
        expert_frames(frames, 2, "expert", 1.0)
    gap = _frames_with_targets()
    gap.loc[5, "expert_accel"] = np.nan
    with pytest.raises(DrivelogError, match=r"^1 frames the policy drove"):
        expert_frames(gap, 2, "expert", 1.0)


def frames_weights(dataset: Path) -> np.ndarray:
    return open_dataset(dataset).frames()["weight"].to_numpy()


def keys(rows: pd.DataFrame) -> list[tuple[int, int]]:
    return list(zip(rows["episode"], rows["frame"], strict=True))


def _export(dataset: Path, shards: Path, **cfg: Any) -> pd.DataFrame:
    run_routes(dataset)
    run_balance(dataset)
    run_export([dataset], shards, cfg=ExportConfig(val_fraction=0, **cfg))
    rows = ShardDataset(shards, "train", cameras=[], weighted=False, shuffle=False)
    samples = list(rows)
    columns = ("episode", "frame", "engaged", "intervention")
    out = pd.DataFrame({name: [int(s[name]) for s in samples] for name in columns})
    out["weight"] = [float(s["weight"]) for s in samples]
    out["steering_targets"] = [s["targets"][1].numpy() for s in samples]
    return out


def test_a_drives_log_keeps_who_drove_through_ingest_export_and_the_loader(
    tmp_path: Path,
) -> None:
    class SteerStraight:  # off the road at the first turn: the safety driver takes over
        def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
            return Plan(7.0, 0.0, 0.0, 0.0)

    path = route_through(StreetGrid(seed=1000), (0, 0), 0, [STRAIGHT, LEFT, STRAIGHT])
    attempt = Attempt("T", "forward", path)
    result = drive_attempt(attempt, SteerStraight(), LoopConfig())
    assert result.interventions
    log = tmp_path / "attempts" / "T-forward.mcap"
    log.parent.mkdir()
    _write_log(result, attempt, 1000, (64, 36), log)
    run_ingest([log], log.parent / PROFILE, tmp_path / "ds", IngestConfig(workers=1))
    frames = open_dataset(tmp_path / "ds").frames()
    assert set(np.unique(frames["engaged"])) == {0.0, 1.0}
    codes = frames.loc[frames["intervention"] >= 0, "intervention"].astype(int).tolist()
    assert codes == [i.kind for i in result.interventions]
    # At each takeover the safety driver drives from that frame on.
    taken = frames.index[frames["intervention"] >= 0]
    assert (frames.loc[taken, "engaged"] == 0).all()

    # The expert's plan at each frame is the loop's, from the frame's state.
    expert = pd.Series(result.expert["steering"], index=result.expert["t"])
    seconds = (frames["timestamp_ns"] - start_time_ns(1000)) / 1e9
    nearest = expert.reindex(seconds.to_numpy(), method="ffill").to_numpy()
    assert frames["expert_steering"].to_numpy() == pytest.approx(nearest, abs=1e-6)

    rows = _export(tmp_path / "ds", tmp_path / "shards", relabel="expert")
    # Weighed on the labels it is trained on: the expert's steering where the policy drove.
    record = json.loads((tmp_path / "ds" / "balance.json").read_text())
    driven = frames["engaged"].to_numpy() > 0.5
    assert record["relabelled_frames"] == int(driven.sum()) > 0
    relabelled = np.where(driven, frames["expert_steering"], frames["steering"])
    expected = balance_weights(relabelled, frames["speed"].to_numpy()).weights
    assert frames_weights(tmp_path / "ds") == pytest.approx(expected)
    kept = frames.set_index(["episode", "frame"]).loc[keys(rows)]
    assert rows["engaged"].tolist() == kept["engaged"].astype(int).tolist()
    assert rows["intervention"].tolist() == kept["intervention"].astype(int).tolist()
    policy = (rows["engaged"] == 1).to_numpy()
    labels = kept["expert_steering"].to_numpy(dtype=np.float32)[policy]
    assert np.array([t[-1] for t in rows["steering_targets"][policy]]) == pytest.approx(labels)
    manifest = ShardDataset(tmp_path / "shards", "train", cameras=[]).manifest
    assert manifest.data["filled_defaults"]["train"]["engaged"] == 0
    assert manifest.data["policy_frames"]["train_and_val"]["relabelled"] == policy.sum() > 0


def test_a_log_of_an_attempts_first_seconds_holds_those_frames_as_the_whole_log_did(
    tmp_path: Path,
) -> None:
    """DAgger's control logs the expert's attempt for as long as the policy drove it."""

    class SteerStraight:  # off the road at the first turn, and again after each hand-back
        def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
            return Plan(7.0, 0.0, 0.0, 0.0)

    path = route_through(StreetGrid(seed=1000), (0, 0), 0, [STRAIGHT, LEFT, STRAIGHT, LEFT])
    attempt = Attempt("T", "forward", path)
    result = drive_attempt(attempt, SteerStraight(), LoopConfig())
    assert len(result.interventions) >= 2
    assert result.seconds == pytest.approx(result.trace["t"][-1], abs=0.011)
    cut = (result.interventions[0].t + result.interventions[1].t) / 2
    frames = {}
    for name, seconds in (("whole", None), ("first", cut)):
        log = tmp_path / name / "T-forward.mcap"
        log.parent.mkdir()
        _write_log(result, attempt, 1000, (64, 36), log, seconds)
        run_ingest([log], log.parent / PROFILE, tmp_path / f"ds-{name}", IngestConfig(workers=1))
        frames[name] = open_dataset(tmp_path / f"ds-{name}").frames()
    whole, first = frames["whole"], frames["first"]

    # As many frames as the whole log holds up to the cut (the cameras' timing is planned
    # for the log's length, so not the very same instants), none after it, and only the
    # takeovers before it.
    def seconds(frames: pd.DataFrame) -> pd.Series:
        return (frames["timestamp_ns"] - start_time_ns(1000)) / 1e9

    assert abs(len(first) - int((seconds(whole) <= cut).sum())) <= 5 and seconds(first).max() <= cut
    codes = first.loc[first["intervention"] >= 0, "intervention"].astype(int).tolist()
    assert codes == [i.kind for i in result.interventions if i.t <= cut]
    # The speed the log reports is the trace's: the same drive as far as it goes.
    speed = pd.Series(result.trace["speed"], index=result.trace["t"])
    assert first["speed"].to_numpy() == pytest.approx(
        speed.reindex(seconds(first).to_numpy(), method="ffill").to_numpy(), abs=0.2
    )


@pytest.fixture
def fleet_log(tmp_path: Path) -> tuple[Path, Path, SyntheticDrive]:
    """A synth drive as a fleet would log it: an "autonomy engaged" topic and nothing more,
    the car handed to its driver at 20 s and 40 s and back at 30 s."""
    cfg = SynthConfig(minutes=0.8, seed=3, camera_size=(64, 36))
    drive = SyntheticDrive(cfg)
    t = drive.front_t
    engaged = ((t < 20) | ((t >= 30) & (t < 40))).astype(float)
    log = tmp_path / "fleet.mcap"
    write_log(drive, log, "mcap", floats={"/autonomy/engaged": (t, engaged)})
    (tmp_path / DBC_NAME).write_bytes(dbc_path().read_bytes())
    profile = tmp_path / "fleet.profile.toml"
    engaged_table = '\n[signals.engaged]\ntopic = "/autonomy/engaged"\nfield = "data"\n'
    profile.write_text(profile_toml(cfg, DBC_NAME) + engaged_table)
    return log, profile, drive


def test_a_fleets_engaged_signal_marks_its_takeovers(
    fleet_log: tuple[Path, Path, SyntheticDrive], tmp_path: Path
) -> None:
    log, profile, drive = fleet_log
    run_ingest([log], profile, tmp_path / "ds", IngestConfig(workers=1))
    frames = open_dataset(tmp_path / "ds").frames()
    assert "intervention" not in frames
    rows = _export(tmp_path / "ds", tmp_path / "shards")
    # The frames the autonomy drove carry no expert: they are left out, and counted.
    assert set(rows["engaged"]) == {0}
    manifest = ShardDataset(tmp_path / "shards", "train", cameras=[]).manifest
    policy_frames = manifest.data["policy_frames"]["train_and_val"]
    assert policy_frames["policy"] == (frames["engaged"] == 1).sum()
    stamps = frames.set_index(["episode", "frame"])["timestamp_ns"]
    taken = rows[rows["intervention"] == TAKEOVER]
    handed = stamps.loc[keys(taken)].to_numpy()
    # At 20 s and at 40 s (the first frame after each), not at 30 s when it came back.
    expected = np.array([drive.stamp_ns(20.0), drive.stamp_ns(40.0)])
    assert handed / 1e9 == pytest.approx(expected / 1e9, abs=0.1)
    # The person's frames in the 3 s after each takeover weigh three times their balance weight.
    balance = open_dataset(tmp_path / "ds").frames().set_index(["episode", "frame"])["weight"]
    stamp = stamps.loc[keys(rows)].to_numpy()
    near = (np.abs(stamp[:, None] - handed[None, :]) <= 3e9).any(axis=1)
    factor = np.where(near, 3.0, 1.0)
    assert rows["weight"].to_numpy() == pytest.approx(balance.loc[keys(rows)] * factor, rel=1e-6)
    assert near.sum() == manifest.data["policy_frames"]["train_and_val"]["near_takeover"] > 0
    assert manifest.data["filled_defaults"]["train"]["engaged"] == 0
    assert manifest.data["filled_defaults"]["train"]["intervention"] == len(frames)


def test_a_demonstration_says_a_person_drove_every_frame(training_shards: Path) -> None:
    rows = ShardDataset(training_shards, "test", cameras=[], weighted=False, shuffle=False)
    sample = next(iter(rows))
    assert int(sample["engaged"]) == 0 and int(sample["intervention"]) == -1
    assert (
        rows.manifest.data["filled_defaults"]["test"]["engaged"]
        == rows.manifest.rows("test") + rows.manifest.data["dropped_without_horizon"]["test"]
    )
