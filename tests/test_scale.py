"""Scale-out: the executors' contract (retries, failures), and ingest on a local Ray cluster."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivelog.config import SynthConfig
from drivelog.errors import DrivelogError
from pipelines import ingest as ingest_pipeline
from pipelines.executor import ExecutorConfig, Failure, forkserver_pool, open_executor
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.synth import run_synth
from tests.conftest import files
from tests.forkserver_probe import loaded

ray = pytest.importorskip("ray")
BIN = Path(sys.executable).parent
LOGS = 3
#: Short drives: each ingest unit takes a fraction of a second.
DRIVE = SynthConfig(minutes=0.4, camera_size=(64, 36))


def free_port() -> int:
    """A port that nothing listens on (bound once, then closed)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def ray_token(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A token from `ray get-auth-token --generate`, given to this process and the processes it
    starts by RAY_AUTH_TOKEN_PATH, as a user gives it to every node (token authentication on).
    """
    home = tmp_path_factory.mktemp("ray-home")  # Ray writes the token to HOME/.ray/auth_token
    env = {**os.environ, "HOME": str(home), "RAY_AUTH_MODE": "token"}
    subprocess.run(
        [BIN / "ray", "get-auth-token", "--generate"], env=env, check=True, capture_output=True
    )
    token = home / ".ray" / "auth_token"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RAY_AUTH_MODE", "token")
        patch.setenv("RAY_AUTH_TOKEN_PATH", str(token))
        patch.delenv("RAY_AUTH_TOKEN", raising=False)
        yield token


@pytest.fixture(scope="module")
def ray_address(ray_token: Path) -> Iterator[str]:
    """A local Ray cluster of 2 CPUs that wants the token, started with `ray start` as a user
    would."""
    port = free_port()
    start = ["start", "--head", f"--port={port}", "--num-cpus=2", "--node-ip-address=127.0.0.1"]
    subprocess.run(
        [BIN / "ray", *start, "--include-dashboard=false", "--disable-usage-stats"],
        check=True,
        capture_output=True,
    )
    # The test functions below run in the cluster's workers: send them by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([BIN / "ray", "stop", "--force"], capture_output=True)


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], Path]:
    root = tmp_path_factory.mktemp("drives")
    outputs = [
        run_synth(root / f"drive{i}.mcap", "mcap", SynthConfig(**{**DRIVE.__dict__, "seed": i}))
        for i in range(LOGS)
    ]
    return [o.log for o in outputs], outputs[0].profile


@pytest.fixture(scope="module")
def local_dataset(
    drives: tuple[list[Path], Path], tmp_path_factory: pytest.TempPathFactory
) -> Path:
    logs, profile = drives
    out = tmp_path_factory.mktemp("local") / "ds"
    run_ingest(logs, profile, out, IngestConfig(workers=2))
    return out


# Tasks for the executors. Each gets (marker folder, name) and returns its name.
def _double(task: tuple[str, int]) -> int:
    return task[1] * 2


def _raise_on_three(task: tuple[str, int]) -> int:
    if task[1] == 3:
        raise ValueError("three is not allowed\nsecond line")
    return task[1]


def _die_once_on_three(task: tuple[str, int]) -> int:
    marker = Path(task[0]) / f"died-{task[1]}"
    if task[1] == 3 and not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.05)
    return task[1]


def _always_die_on_three(task: tuple[str, int]) -> int:
    if task[1] == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    return task[1]


def _executor(kind: str, address: str | None, retries: int = 3) -> ExecutorConfig:
    return ExecutorConfig(kind, workers=2, ray_address=address, retries=retries)


@pytest.fixture(params=["local", "ray"])
def kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def address(kind: str, request: pytest.FixtureRequest) -> str | None:
    return request.getfixturevalue("ray_address") if kind == "ray" else None


def test_every_task_comes_back_once_with_its_index(
    kind: str, address: str | None, tmp_path: Path
) -> None:
    with open_executor(_executor(kind, address)) as executor:
        results = list(executor.map(_double, [(str(tmp_path), i) for i in range(8)]))
    assert sorted(results) == [(i, 2 * i) for i in range(8)]


def test_a_task_that_raises_fails_alone_with_a_one_line_error(
    kind: str, address: str | None, tmp_path: Path
) -> None:
    with open_executor(_executor(kind, address)) as executor:
        results = dict(executor.map(_raise_on_three, [(str(tmp_path), i) for i in range(6)]))
    failure = results[3]
    assert isinstance(failure, Failure) and failure.error == "ValueError: three is not allowed"
    # Not a DrivelogError: a bug, whose traceback comes back from the worker.
    assert failure.traceback is not None and "in _raise_on_three" in failure.traceback
    assert {i: r for i, r in results.items() if i != 3} == {0: 0, 1: 1, 2: 2, 4: 4, 5: 5}


def _bad_input_on_three(task: tuple[str, int]) -> int:
    if task[1] == 3:
        raise DrivelogError(f"{task[0]}: three is bad input")
    return task[1]


def test_a_task_that_meets_bad_input_fails_with_one_line_and_no_traceback(tmp_path: Path) -> None:
    with open_executor(_executor("local", None)) as executor:
        results = dict(executor.map(_bad_input_on_three, [(str(tmp_path), i) for i in range(6)]))
    assert results[3] == Failure(f"DrivelogError: {tmp_path}: three is bad input", None)


def test_a_task_whose_process_is_killed_runs_again(
    kind: str, address: str | None, tmp_path: Path
) -> None:
    with open_executor(_executor(kind, address)) as executor:
        results = list(executor.map(_die_once_on_three, [(str(tmp_path), i) for i in range(6)]))
    assert (tmp_path / "died-3").exists()  # it did die once
    assert sorted(results) == [(i, i) for i in range(6)]  # each result once, none lost


def test_a_task_that_always_dies_fails_after_its_retries_and_the_rest_finish(
    kind: str, address: str | None, tmp_path: Path
) -> None:
    with open_executor(_executor(kind, address, retries=1)) as executor:
        results = dict(executor.map(_always_die_on_three, [(str(tmp_path), i) for i in range(6)]))
    assert isinstance(results.pop(3), Failure)
    assert results == {0: 0, 1: 1, 2: 2, 4: 4, 5: 5}


def test_a_pool_after_another_forks_from_a_server_that_preloaded_what_it_asks() -> None:
    """A process has one forkserver, which imports its preload when it starts: a pool opened
    after another (ingest after synth, in a demo) forked workers from the first pool's server,
    without its own preload. It is started again with both, once the first pool is closed."""
    with forkserver_pool(1, ["xml.dom.minidom"]) as pool:  # modules no stage imports
        assert pool.submit(loaded, "xml.dom.minidom").result()
        assert not pool.submit(loaded, "email.mime.text").result()
    with forkserver_pool(1, ["email.mime.text"]) as pool:
        assert pool.submit(loaded, "email.mime.text").result()
        assert pool.submit(loaded, "xml.dom.minidom").result()  # and the first pool's


def test_ray_ingest_is_byte_for_byte_the_local_ingest(
    drives: tuple[list[Path], Path], local_dataset: Path, ray_address: str, tmp_path: Path
) -> None:
    logs, profile = drives
    cfg = IngestConfig(workers=2, executor="ray", ray_address=ray_address)
    record = run_ingest(logs, profile, tmp_path / "ds", cfg)
    assert record["counts"]["logs"] == LOGS and not record["failed"]
    assert files(tmp_path / "ds") == files(local_dataset)


def _ray_task_pids() -> list[int]:
    """Ray workers running a task now (Ray titles them ray::FUNCTION while they run it)."""
    pids = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if cmdline.read_bytes().split(b"\0")[0] == b"ray::_ray_task":
                pids.append(int(cmdline.parent.name))
        except OSError:
            continue
    return pids


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds Ray's workers through /proc")
def test_a_ray_worker_killed_mid_ingest_is_retried_with_no_duplicate(
    drives: tuple[list[Path], Path], local_dataset: Path, ray_address: str, tmp_path: Path
) -> None:
    logs, profile = drives
    out = tmp_path / "ds"
    command = [BIN / "drivelog", "ingest", *logs, "--profile", profile, "--out", out]
    command += ["--executor", "ray", "--ray-address", ray_address, "--workers", "2"]
    run = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    killed = None
    while killed is None and run.poll() is None:
        for pid in _ray_task_pids():
            os.kill(pid, signal.SIGKILL)
            killed = pid
            break
        time.sleep(0.002)
    _, stderr = run.communicate(timeout=300)
    assert killed is not None, "the ingest finished before a worker could be killed"
    assert run.returncode == 0, stderr.decode()
    assert files(out) == files(local_dataset)  # complete, no duplicate, no leftover partial file


def test_a_log_that_fails_for_good_is_reported_and_a_rerun_does_only_it(
    drives: tuple[list[Path], Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    logs, profile = drives
    out = tmp_path / "ds"
    run_task = ingest_pipeline._run_task
    bad = ingest_pipeline.log_key(logs[1])

    def failing(task: ingest_pipeline._Task) -> ingest_pipeline._TaskResult:
        if task.key == bad:
            raise OSError("the disk went away")
        return run_task(task)

    monkeypatch.setattr(ingest_pipeline, "_run_task", failing)
    record = run_ingest(logs, profile, out, IngestConfig(workers=1))
    assert record["failed"] == {bad: "OSError: the disk went away"}
    assert record["counts"]["logs"] == LOGS - 1
    assert not (out / "logs" / bad).exists()  # nothing half-done is left of it
    good = [out / "logs" / ingest_pipeline.log_key(p) / "record.json" for p in (logs[0], logs[2])]
    mtimes = [p.stat().st_mtime_ns for p in good]

    monkeypatch.setattr(ingest_pipeline, "_run_task", run_task)
    record = run_ingest(logs, profile, out, IngestConfig(workers=1))
    assert not record["failed"] and record["counts"]["logs"] == LOGS
    assert [p.stat().st_mtime_ns for p in good] == mtimes  # the finished logs were not redone


def test_ray_that_is_not_installed_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails
    with (
        pytest.raises(DrivelogError, match=r"needs Ray: pip install 'drivelog\[ray\]'"),
        open_executor(ExecutorConfig("ray")),
    ):
        pass


@pytest.mark.parametrize("stage", ["ingest", "experiment"])
def test_an_address_where_no_cluster_listens_fails_at_once(
    stage: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    """Before any work: the experiment checks the cluster before it makes its data."""
    if stage == "ingest":
        logs, profile = request.getfixturevalue("drives")
        given = [logs[0], "--profile", profile]
    else:
        given = [tmp_path / "study.toml"]
        given[0].write_text(STUDY)
    port = free_port()  # nothing listens there
    command = [BIN / "drivelog", stage, *given, "--out", tmp_path / "d"]
    done = subprocess.run(
        [*command, "--executor", "ray", "--ray-address", f"127.0.0.1:{port}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        f"drivelog {stage}: error: no Ray cluster at 127.0.0.1:{port}: "
        "ConnectionRefusedError: [Errno 111] Connection refused"
    ]
    assert not (tmp_path / "d").exists()
    wrong = subprocess.run(
        [*command, "--ray-address", f"127.0.0.1:{port}"], capture_output=True, text=True
    )
    assert wrong.returncode == 1 and "--ray-address needs --executor ray" in wrong.stderr


@pytest.mark.parametrize(
    ("token", "says"),
    [(None, "wants an authentication token and none is set"), ("not-the-token", "refused")],
)
def test_a_cluster_that_refuses_the_drivers_token_fails_at_once_with_one_line(
    drives: tuple[list[Path], Path],
    ray_address: str,
    tmp_path: Path,
    token: str | None,
    says: str,
) -> None:
    logs, profile = drives
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH_TOKEN")}
    env["HOME"] = str(tmp_path / "home")  # no ~/.ray/auth_token there
    if token is not None:
        env["RAY_AUTH_TOKEN"] = token
    command = [BIN / "drivelog", "ingest", logs[0], "--profile", profile, "--out", tmp_path / "d"]
    done = subprocess.run(
        [*command, "--executor", "ray", "--ray-address", ray_address],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"drivelog ingest: error: the Ray cluster at {ray_address} {says}")
    assert "RAY_AUTH_TOKEN_PATH" in lines[0] and "docs/scale.md" in lines[0]
    if token is not None:
        assert "from RAY_AUTH_TOKEN " in lines[0]
    assert not (tmp_path / "d").exists()


def _exit_at_start() -> None:
    os._exit(3)  # a worker that cannot start: a stage whose initializer crashes


def test_local_workers_that_cannot_start_fail_every_task_instead_of_looping(
    tmp_path: Path,
) -> None:
    cfg = ExecutorConfig("local", workers=2, retries=1)
    with open_executor(cfg, initializer=_exit_at_start) as executor:
        results = dict(executor.map(_double, [(str(tmp_path), i) for i in range(4)]))
    assert sorted(results) == [0, 1, 2, 3]
    assert all(isinstance(r, Failure) and "died 2 times" in r.error for r in results.values())


@pytest.mark.slow  # a minute: eight attempts, each with its recording and map
def test_attempts_driven_as_ray_tasks_are_the_local_ones(ray_address: str, tmp_path: Path) -> None:
    """`drivelog drive --executor ray`: each attempt a Ray task, driven and written there; the
    scores and every attempt's record are the local run's."""
    from drivelog.config import ClosedLoopConfig
    from drivelog.drive.results import ATTEMPTS
    from pipelines.drive import run_drive

    cfg = ClosedLoopConfig(attempts=1)
    where = ExecutorConfig("ray", workers=2, ray_address=ray_address)
    scored = {
        "local": run_drive(["expert"], tmp_path / "local", cfg, echo=lambda _: None),
        "ray": run_drive(["expert"], tmp_path / "ray", cfg, echo=lambda _: None, executor=where),
    }
    assert scored["local"] == scored["ray"]
    records = {
        kind: {
            p.relative_to(tmp_path / kind): p.read_bytes()
            for p in (tmp_path / kind / ATTEMPTS).rglob("*.json")
        }
        for kind in scored
    }
    assert records["local"] == records["ray"] and len(records["ray"]) == 4


#: Two seeds of SV and SV25 (independent runs), and SVE2EFT, which starts from SV's seed 0;
#: every run driven once each way of each route.
STUDY = """
variants = ["SV", "SV25", "SVE2EFT"]
[data.synth]
train_seeds = [0, 2]
test_seed = 1
minutes = 0.3
test_minutes = 0.3
camera_size = [64, 36]
[training]
steps = 4
batch_size = 8
channel_scale = 0.125
pretrain_steps = 2
fine_tune_steps = 2
[trend]
seeds = [0, 1]
[drive]
traffic = []
"""


@pytest.mark.slow  # two minutes: the micro study's data and five runs, trained and driven twice
def test_a_study_trained_and_driven_as_ray_tasks_is_the_local_one(
    ray_address: str, tmp_path: Path
) -> None:
    """`drivelog experiment --executor ray`: each run a Ray task (SVE2EFT after the SV it
    starts from), each attempt too; every model, metric and drive is the local run's to the
    bit. The Ray run starts from a copy of the local one's data, shards and perception, which
    runs nowhere else."""
    from pipelines.experiment import run_experiment

    plan = tmp_path / "study.toml"
    plan.write_text(STUDY)
    local = run_experiment(plan, tmp_path / "local", lambda _: None)
    shutil.copytree(tmp_path / "local", tmp_path / "ray")
    for made in ("runs", "drives", "report.md", "table1.json"):
        target = tmp_path / "ray" / made
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    where = ExecutorConfig("ray", workers=2, ray_address=ray_address)
    lines: list[str] = []
    on_ray = run_experiment(plan, tmp_path / "ray", lines.append, executor=where)
    trained = sorted(line.split()[-1] for line in lines if "] trained " in line)
    runs = [f"{v}-seed{s}" for v in ("SV", "SV25") for s in (0, 1)]
    assert trained == [*sorted(runs), "SVE2EFT-seed0"], lines
    same = [
        json.dumps(r).replace(str(tmp_path / k), "OUT")
        for r, k in ((local, "local"), (on_ray, "ray"))
    ]
    assert same[0] == same[1]
    made = {
        where: {
            p.relative_to(tmp_path / where): _timeless(p)
            for pattern in ("runs/**/*.safetensors", "runs/*/metrics.jsonl", "drives/**/*.json")
            for p in (tmp_path / where).glob(pattern)
            if p.name != "drive.json"  # the runs' paths
        }
        for where in ("local", "ray")
    }
    assert made["local"] == made["ray"] and len(made["ray"]) > 30


def _timeless(path: Path) -> bytes:
    """A file's bytes, but for the training speed that a metrics row also keeps."""
    if path.suffix != ".jsonl":
        return path.read_bytes()
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    return json.dumps(
        [{k: v for k, v in row.items() if k != "samples_per_s"} for row in rows]
    ).encode()
