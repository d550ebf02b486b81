"""Damaged logs, as a hostile user or a failing disk makes them: `info` and `ingest` on each.

A seeded suite: one short synthetic drive in each format, copied and mutated (truncated, bits
flipped, a region zeroed, garbage appended, two blocks swapped), then read by the CLI. Every run
must end in one of three ways, never in a traceback or a hang:

- success: for ingest, every frame kept is the clean log's frame, image and signals alike;
- salvage: exit 0 with `warning:` lines that name the log;
- error: exit 1 with one `error:` line that names the log (or the profile that does not fit it).

ROS 1 bags and ROS 2 sqlite3 bags carry no checksum: a flipped or zeroed byte inside a message's
payload is read as it is, so for them a success whose frames differ after damage in place (a
flip, a zeroed region, a swap) is counted, not failed (docs/logs.md). MCAP checks its CRCs, so
there it fails the suite; after a truncation or appended garbage it fails it for every format.

The default run mutates each format once per kind; `-m slow` runs the count in docs/logs.md.
"""

from __future__ import annotations

import contextlib
import io
import random
import shutil
import signal
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

import pipelines.executor
from cli.main import main
from drivelog.config import SynthConfig
from drivelog.dataset import open_dataset
from pipelines.synth import SynthOutputs, run_synth

KINDS = ("truncate", "flip", "zero", "append", "swap")
IN_PLACE = ("flip", "zero", "swap")  # damage that can fall inside a payload, length unchanged
NAMES = {"mcap": "drive.mcap", "ros1": "drive.bag", "ros2": "drive_ros2"}
DRIVE = SynthConfig(minutes=0.2, seed=3, camera_width=32, camera_height=18)
SECONDS_PER_RUN = 120  # a run that takes longer is a hang


def mutate(data: bytes, kind: str, rng: random.Random) -> bytes:
    """One damage of `kind`, placed by `rng`."""
    out = bytearray(data)
    n = len(out)
    if kind == "truncate":
        return bytes(out[: rng.randrange(1, n)])
    if kind == "flip":
        for _ in range(rng.randrange(1, 8)):
            out[rng.randrange(n)] ^= 1 << rng.randrange(8)
    elif kind == "zero":
        at, size = rng.randrange(n), rng.randrange(1, 4096)
        out[at : at + size] = bytes(len(out[at : at + size]))
    elif kind == "append":
        out += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 2000)))
    else:  # swap two blocks of the same size
        size = rng.randrange(16, 4096)
        i, j = rng.randrange(n - size), rng.randrange(n - size)
        a, b = bytes(out[i : i + size]), bytes(out[j : j + size])
        out[i : i + size], out[j : j + size] = b, a
    return bytes(out)


@dataclass
class Outcome:
    code: int | str  # the exit code, or "traceback" / "hang"
    errors: list[str]  # the `drivelog X: error:` lines
    warnings: list[str]
    crashes: list[str]  # exceptions that were not drivelog's, caught inside a stage


@contextlib.contextmanager
def _deadline(seconds: int) -> Iterator[None]:
    def expire(*_: Any) -> None:
        raise TimeoutError

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def run_cli(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> Outcome:
    crashes: list[str] = []
    failure = pipelines.executor.failure

    def failure_noted(err: BaseException, remote: str | None = None) -> Any:
        made = failure(err, remote)
        if made.traceback is not None:  # a task raised what is not a DrivelogError: a bug
            crashes.append(made.error)
        return made

    monkeypatch.setattr(pipelines.executor, "failure", failure_noted)
    err, out = io.StringIO(), io.StringIO()
    code: int | str
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            with _deadline(SECONDS_PER_RUN):
                code = main(argv)
        except TimeoutError:
            code = "hang"
        except Exception as exc:  # what the suite exists to catch
            code, crashes = "traceback", [*crashes, f"{type(exc).__name__}: {exc}"]
    lines = err.getvalue().splitlines()
    errors = [line for line in lines if line.startswith(f"drivelog {argv[0]}: error: ")]
    return Outcome(code, errors, [line for line in lines if line.startswith("warning: ")], crashes)


def frames_of(dataset: Path) -> dict[int, tuple[Any, ...]]:
    """Each kept frame by its time: its signals and the bytes of every image."""
    data = open_dataset(dataset)
    table = data.frames()
    signals = [c for c in ("speed", "steering", "throttle", "brake", "yaw_rate") if c in table]
    return {
        int(row.timestamp_ns): (
            tuple(getattr(row, c) for c in signals),
            tuple(data.image_bytes(cam, row.episode, row.frame) for cam in data.cameras),
        )
        for row in table.itertuples()
    }


def rechunk(path: Path, chunk_bytes: int) -> None:
    """Rewrite an MCAP file with mcap's own writer in small chunks, as recorders with a short
    chunk size write them: the suite's drive would otherwise fit in one chunk."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    out = path.with_name("rechunked.mcap")
    with path.open("rb") as src, out.open("wb") as dst:
        reader = make_reader(src)
        writer = Writer(dst, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in channels:
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                channels[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schemas[schema.id] if schema is not None else 0,
                    channel.metadata,
                )
            writer.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time
            )
        writer.finish()
    out.replace(path)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[SynthOutputs, dict]]:
    """Each format's clean drive, and the frames its ingest keeps."""
    root = tmp_path_factory.mktemp("fuzz-clean")
    out = {}
    for fmt, name in NAMES.items():
        synth = run_synth(root / fmt / name, fmt, DRIVE)
        if fmt == "mcap":
            rechunk(synth.log, 32 * 1024)
        dataset = root / fmt / "ds"
        argv = ["ingest", str(synth.log), "--profile", str(synth.profile), "--out", str(dataset)]
        assert main([*argv, "--workers", "1"]) == 0
        out[fmt] = (synth, frames_of(dataset))
    return out


def _damaged_copy(synth: SynthOutputs, case: Path, kind: str, rng: random.Random) -> Path:
    """A copy of the log with one damage; a ROS 2 bag's database is the file damaged."""
    log = case / synth.log.name
    if synth.log.is_dir():
        shutil.copytree(synth.log, log)
        target = next(log.glob("*.db3"))
    else:
        shutil.copyfile(synth.log, log)
        target = log
    target.write_bytes(mutate(target.read_bytes(), kind, rng))
    return log


def fuzz(
    clean: dict[str, tuple[SynthOutputs, dict]],
    root: Path,
    per_kind: int,
    seed: int,
    monkeypatch: pytest.MonkeyPatch,
) -> Counter[tuple[str, str]]:
    """Run the suite; count outcomes by (format, outcome); fail on any broken promise."""
    rng = random.Random(seed)
    counts: Counter[tuple[str, str]] = Counter()
    broken: list[str] = []
    for fmt, (synth, expected) in clean.items():
        for kind in KINDS:
            for k in range(per_kind):
                case = root / f"{fmt}-{kind}-{k}"
                case.mkdir()
                log = _damaged_copy(synth, case, kind, rng)
                dataset = case / "ds"
                for argv in (
                    ["info", str(log)],
                    ["ingest", str(log), "--profile", str(synth.profile), "--out", str(dataset)],
                ):
                    outcome = run_cli([*argv, *(["--workers", "1"] * (argv[0] == "ingest"))],
                                      monkeypatch)  # fmt: skip
                    verdict, problem = judge(outcome, argv[0], log, synth, dataset, expected)
                    counts[(fmt, f"{argv[0]} {verdict}")] += 1
                    unseeable = verdict == "silent" and fmt != "mcap" and kind in IN_PLACE
                    if problem and not unseeable:
                        broken.append(f"{case.name} {argv[0]}: {problem}")
    assert not broken, "\n".join(broken)
    return counts


def judge(
    outcome: Outcome, command: str, log: Path, synth: SynthOutputs, dataset: Path, expected: dict
) -> tuple[str, str | None]:
    """(outcome, what broke a promise or None)."""
    if outcome.code in ("traceback", "hang") or outcome.crashes:
        return "crash", f"{outcome.code}: {outcome.crashes}"
    if outcome.code == 0:
        if any(str(log) not in w for w in outcome.warnings):
            return "salvage", f"a warning that does not name the log: {outcome.warnings}"
        if outcome.warnings:
            return "salvage", None
        if command == "ingest":
            got = frames_of(dataset)
            changed = [t for t, frame in got.items() if expected.get(t) != frame]
            if changed or len(got) < len(expected):
                return "silent", f"{len(changed)} frames differ, {len(got)} of {len(expected)} kept"
        return "success", None
    if len(outcome.errors) != 1 or outcome.code != 1:
        return "error", f"exit {outcome.code} with error lines {outcome.errors}"
    if str(log) not in outcome.errors[0] and str(synth.profile) not in outcome.errors[0]:
        return "error", f"an error that names neither the log nor the profile: {outcome.errors}"
    if len(outcome.errors[0]) > 600:
        return "error", f"an error line of {len(outcome.errors[0])} characters"
    return "error", None


def test_every_damaged_log_ends_in_success_salvage_or_one_line(
    clean: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    counts = fuzz(clean, tmp_path, per_kind=1, seed=0, monkeypatch=monkeypatch)
    assert sum(counts.values()) == 2 * len(NAMES) * len(KINDS)


@pytest.mark.slow
def test_the_documented_fuzz_counts(
    clean: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """The counts in docs/logs.md: 8 of each kind per format, seed 1."""
    counts = fuzz(clean, tmp_path, per_kind=8, seed=1, monkeypatch=monkeypatch)
    with capsys.disabled():
        for (fmt, verdict), n in sorted(counts.items()):
            print(f"{fmt:5} {verdict:16} {n}")
    assert sum(counts.values()) == 2 * len(NAMES) * len(KINDS) * 8
