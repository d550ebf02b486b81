"""Who drove, in the data: a closed-loop drive's log, and a fleet's log that marks only
"autonomy engaged", ingest into frames with `engaged` and `intervention`, which export and the
loader carry through (the first part of learning from interventions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drivelog import open_dataset
from drivelog.config import ExportConfig, SynthConfig
from drivelog.drive.loop import LoopConfig, Plan, View, drive_attempt
from drivelog.drive.safety import TAKEOVER
from drivelog.drive.town import Attempt
from drivelog.export import takeovers
from drivelog.loader import ShardDataset
from drivelog.synth.log import DBC_NAME, SyntheticDrive, dbc_path, profile_toml, write_log
from drivelog.synth.route import LEFT, STRAIGHT, route_through
from drivelog.synth.world import StreetGrid
from pipelines.balance import run_balance
from pipelines.drive import PROFILE, _write_log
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


def keys(rows: pd.DataFrame) -> list[tuple[int, int]]:
    return list(zip(rows["episode"], rows["frame"], strict=True))


def _export(dataset: Path, shards: Path) -> pd.DataFrame:
    run_routes(dataset)
    run_balance(dataset)
    run_export([dataset], shards, cfg=ExportConfig(val_fraction=0))
    rows = ShardDataset(shards, "train", cameras=[], weighted=False, shuffle=False)
    samples = list(rows)
    columns = ("episode", "frame", "engaged", "intervention")
    return pd.DataFrame({name: [int(s[name]) for s in samples] for name in columns})


def test_a_drives_log_keeps_who_drove_through_ingest_export_and_the_loader(
    tmp_path: Path,
) -> None:
    class SteerStraight:  # off the road at the first turn: the safety driver takes over
        def plan(self, view: View) -> Plan:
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

    rows = _export(tmp_path / "ds", tmp_path / "shards")
    kept = frames.set_index(["episode", "frame"]).loc[keys(rows)]
    assert rows["engaged"].tolist() == kept["engaged"].astype(int).tolist()
    assert rows["intervention"].tolist() == kept["intervention"].astype(int).tolist()
    manifest = ShardDataset(tmp_path / "shards", "train", cameras=[]).manifest
    assert manifest["filled_defaults"]["train"]["engaged"] == 0


@pytest.fixture
def fleet_log(tmp_path: Path) -> tuple[Path, Path, SyntheticDrive]:
    """A synth drive as a fleet would log it: an "autonomy engaged" topic and nothing more,
    the car handed to its driver at 20 s and 40 s and back at 30 s."""
    cfg = SynthConfig(minutes=0.8, seed=3, camera_width=64, camera_height=36)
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
    assert set(rows["engaged"]) == {0, 1}
    stamps = frames.set_index(["episode", "frame"])["timestamp_ns"]
    taken = rows[rows["intervention"] == TAKEOVER]
    handed = stamps.loc[keys(taken)].to_numpy()
    # At 20 s and at 40 s (the first frame after each), not at 30 s when it came back.
    expected = [drive.stamp_ns(20.0), drive.stamp_ns(40.0)]
    assert handed / 1e9 == pytest.approx(np.array(expected) / 1e9, abs=0.1)
    manifest = ShardDataset(tmp_path / "shards", "train", cameras=[]).manifest
    assert manifest["filled_defaults"]["train"]["engaged"] == 0
    assert manifest["filled_defaults"]["train"]["intervention"] == len(frames)


def test_a_demonstration_says_a_person_drove_every_frame(training_shards: Path) -> None:
    rows = ShardDataset(training_shards, "test", cameras=[], weighted=False, shuffle=False)
    sample = next(iter(rows))
    assert int(sample["engaged"]) == 0 and int(sample["intervention"]) == -1
    assert (
        rows.manifest["filled_defaults"]["test"]["engaged"]
        == rows.manifest["splits"]["test"]["rows"]
        + rows.manifest["dropped_without_horizon"]["test"]
    )
