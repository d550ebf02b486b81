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

KINDS = ("truncate", "flip", "zero", "append", "swap", "duplicate", "insert", "cut", "summary")
#: Damage to a ROS 2 bag's other files: its metadata.yaml, and a stray write-ahead log.
ROS2_KINDS = ("metadata", "wal")
IN_PLACE = ("flip", "zero", "swap")  # damage that can fall inside a payload, length unchanged
NAMES = {"mcap": "drive.mcap", "ros1": "drive.bag", "ros2": "drive_ros2"}
DRIVE = SynthConfig(minutes=0.2, seed=3, camera_size=(32, 18))
SECONDS_PER_RUN = 120  # a run that takes longer is a hang


def records(data: bytes, fmt: str) -> list[tuple[int, int]]:
    """(offset, opcode) of each top-level record: an MCAP file's records, a ROS 1 bag's (its op
    field), a sqlite3 database's pages (opcode 0)."""
    found = []
    if fmt == "mcap":
        at = 8
        while at + 9 <= len(data):
            found.append((at, data[at]))
            at += 9 + int.from_bytes(data[at + 1 : at + 9], "little")
    elif fmt == "ros1":
        at = len(b"#ROSBAG V2.0\n")
        while at + 4 <= len(data):
            size = int.from_bytes(data[at : at + 4], "little")
            header = data[at + 4 : at + 4 + size]
            op = header.find(b"op=")
            found.append((at, header[op + 3] if op >= 0 else -1))
            body = at + 4 + size
            at = body + 4 + int.from_bytes(data[body : body + 4], "little")
    else:
        found = [(at, 0) for at in range(0, len(data), 4096)]
    return found


#: Each format's chunk record, and where its summary lies.
CHUNK = {"mcap": 0x06, "ros1": 0x05, "ros2": 0}


def summary_range(data: bytes, fmt: str) -> tuple[int, int]:
    """The bytes of a log's summary: MCAP's summary section, a ROS 1 bag's index (from its
    index_pos on), a sqlite3 database's first page (its header and schema)."""
    if fmt == "mcap":
        footer = len(data) - 8 - 29  # the footer record, then the closing magic
        return int.from_bytes(data[footer + 9 : footer + 17], "little"), footer
    if fmt == "ros1":
        at = len(b"#ROSBAG V2.0\n")
        header = data[at + 4 : at + 4 + int.from_bytes(data[at : at + 4], "little")]
        field = header.find(b"index_pos=")
        return int.from_bytes(header[field + 10 : field + 18], "little"), len(data)
    return 0, 4096


def mutate(data: bytes, kind: str, rng: random.Random, fmt: str) -> bytes:
    """One damage of `kind`, placed by `rng`; `cut` and `summary` know the format's records."""
    out = bytearray(data)
    n = len(out)
    if kind == "truncate":
        return bytes(out[: rng.randrange(1, n)])
    if kind == "cut":  # at a record boundary: every record before it whole, none after
        chunks = [at for at, op in records(data, fmt) if op == CHUNK[fmt]][1:]
        return bytes(out[: rng.choice(chunks)])
    if kind == "summary":
        lo, hi = summary_range(data, fmt)
        out[lo:hi] = bytes(hi - lo)
    elif kind == "duplicate":  # a range written twice, as a retried write does
        at, size = rng.randrange(n), rng.randrange(1, 4096)
        out[at:at] = out[at : at + size]
    elif kind == "insert":
        at = rng.randrange(n)
        out[at:at] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 512)))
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


def kinds_of(fmt: str) -> tuple[str, ...]:
    return KINDS + ROS2_KINDS * (fmt == "ros2")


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


def _damaged_copy(synth: SynthOutputs, case: Path, kind: str, rng: random.Random, fmt: str) -> Path:
    """A copy of the log with one damage; a ROS 2 bag's database is the file damaged, or its
    metadata.yaml (cut short, garbage, or gone), or a write-ahead log of garbage beside it."""
    log = case / synth.log.name
    if synth.log.is_dir():
        shutil.copytree(synth.log, log)
        target = next(log.glob("*.db3"))
    else:
        shutil.copyfile(synth.log, log)
        target = log
    if kind == "metadata":
        metadata = log / "metadata.yaml"
        text = metadata.read_bytes()
        way = rng.choice(["cut", "garbage", "gone"])
        if way == "gone":
            metadata.unlink()
        else:
            garbage = bytes(rng.randrange(256) for _ in range(64))
            metadata.write_bytes(text[: rng.randrange(len(text))] + (garbage * (way == "garbage")))
    elif kind == "wal":
        wal = target.with_name(target.name + "-wal")
        wal.write_bytes(bytes(rng.randrange(256) for _ in range(rng.randrange(32, 8192))))
    else:
        target.write_bytes(mutate(target.read_bytes(), kind, rng, fmt))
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
        for kind in kinds_of(fmt):
            for k in range(per_kind):
                case = root / f"{fmt}-{kind}-{k}"
                case.mkdir()
                log = _damaged_copy(synth, case, kind, rng, fmt)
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
    assert sum(counts.values()) == 2 * sum(len(kinds_of(fmt)) for fmt in NAMES)


@pytest.mark.slow
def test_the_documented_fuzz_counts(
    clean: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """The counts in docs/logs.md: 8 of each kind per format, seed 1."""
    counts = fuzz(clean, tmp_path, per_kind=8, seed=1, monkeypatch=monkeypatch)
    with capsys.disabled():
        for (fmt, verdict), n in sorted(counts.items()):
            print(f"{fmt:5} {verdict:16} {n}")
    assert sum(counts.values()) == 2 * sum(len(kinds_of(fmt)) for fmt in NAMES) * 8


# -- damaged times: messages rewritten in their own format with one time moved ---------------

TIME_KINDS = ("far_can", "far_front", "gnss_at_zero", "front_at_1ns", "shuffled", "swapped")
#: Kinds whose damage drops front frames, and the reason their record gives.
DROPPING = {
    "far_front": "far_off_time",
    "front_at_1ns": "far_off_time",
    "shuffled": "out_of_order",
    "swapped": "out_of_order",
}
CENTURY_NS = 100 * 365 * 86_400 * 10**9
LATEST_NS = {"mcap": 2**64 - 1, "ros1": (2**32 - 1) * 10**9, "ros2": 2**63 - 1}


def retimed(synth: SynthOutputs, case: Path, fmt: str, kind: str, rng: random.Random) -> Path:
    """The log rewritten message by message in its own format with one time damaged: a CAN
    frame at the format's last time, a front frame a century on or at 1 ns, a GNSS fix at 0,
    30 front frames' log times shuffled, or two front frames' header stamps swapped."""
    from drivelog.logs import open_log
    from drivelog.logs.write import RosLogWriter
    from drivelog.synth.log import CAMERA_TOPICS, CAN_TOPIC, GNSS_TOPIC

    with open_log(synth.log) as log:
        types = {topic: info.msgtype for topic, info in log.topics().items()}
        messages = [[m.topic, m.log_time_ns, bytes(m.message)] for m in log.messages(decode=False)]
    front = [m for m in messages if m[0] == CAMERA_TOPICS["front"]]
    middle = front[len(front) // 2]
    if kind == "far_can":
        next(m for m in messages if m[0] == CAN_TOPIC)[1] = LATEST_NS[fmt]
    elif kind == "far_front":
        middle[1] = min(middle[1] + CENTURY_NS, LATEST_NS[fmt])
    elif kind == "gnss_at_zero":
        next(m for m in messages if m[0] == GNSS_TOPIC)[1] = 0
    elif kind == "front_at_1ns":
        middle[1] = 1
    elif kind == "shuffled":
        times = [m[1] for m in front[10:40]]
        rng.shuffle(times)
        for m, t in zip(front[10:40], times, strict=True):
            m[1] = t
    else:  # a header stamp sits at bytes 4 to 12 of a ROS 1 message and of a CDR one alike
        a, b = front[20], front[50]
        a[2], b[2] = a[2][:4] + b[2][4:12] + a[2][12:], b[2][:4] + a[2][4:12] + b[2][12:]
    messages.sort(key=lambda m: m[1])  # a recorder logs in arrival order
    out = case / synth.log.name
    with RosLogWriter(out, fmt) as writer:  # type: ignore[arg-type]
        for topic, msgtype in types.items():
            writer.add_topic(topic, msgtype)
        for topic, t, data in messages:
            writer.write_serialized(topic, t, data)
    return out


@pytest.mark.parametrize("kind", TIME_KINDS)
@pytest.mark.parametrize("fmt", list(NAMES))
def test_a_far_off_or_out_of_order_time_is_dropped_counted_and_said(
    fmt: str, kind: str, clean: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ingest hung on one message at a far-off time (the units covered the whole span), and
    took frames whose times ran backwards without a word (issue 34, item 4). Now: no hang,
    every kept frame is the clean log's, a dropped frame is counted with its reason, and a
    warning names the log."""
    synth, expected = clean[fmt]
    log = retimed(synth, tmp_path, fmt, kind, random.Random(0))
    assert run_cli(["info", str(log)], monkeypatch).code == 0
    dataset = tmp_path / "ds"
    argv = ["ingest", str(log), "--profile", str(synth.profile), "--out", str(dataset)]
    outcome = run_cli([*argv, "--workers", "1"], monkeypatch)
    assert outcome.code == 0 and not outcome.crashes, outcome
    assert outcome.warnings and all(str(log) in w for w in outcome.warnings), outcome.warnings
    got = frames_of(dataset)
    assert all(expected.get(t) == frame for t, frame in got.items())
    (record,) = open_dataset(dataset).record["logs"].values()
    far = kind in ("far_can", "far_front", "gnss_at_zero", "front_at_1ns")
    assert record["far_off_messages"] == int(far), record  # counted, and never read
    if kind in DROPPING:
        assert record["dropped"].get(DROPPING[kind], 0) >= 1, record["dropped"]
        assert len(got) < len(expected)
    else:
        assert len(got) == len(expected)
