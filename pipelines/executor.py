"""Where a stage's tasks run: worker processes on this machine, or Ray tasks on a cluster.

Both executors give the same contract. Tasks run in any order and each result comes back
once, with its task's index. A task whose process dies (killed, out of memory, a crash in
native code) runs again, up to `retries` more times. A task that raises, or that dies every
time, comes back as a `Failure` carrying a one-line error. The other tasks go on either way.
Only the driver (the caller) writes records; tasks write nothing but their own files.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import select
import socket
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivelog.errors import DrivelogError

EXECUTORS = ("local", "ray")
log = logging.getLogger("drivelog.executor")


@dataclass(frozen=True)
class ExecutorConfig:
    """Which executor runs a stage's tasks, and how many at once."""

    kind: str = "local"  # "local" (processes here) or "ray"
    # Tasks at once. Local: worker processes, default one per core. Ray: default the cluster's CPUs.
    workers: int | None = None
    ray_address: str | None = None  # None: RAY_ADDRESS, the latest `ray start` here, or a new one
    retries: int = 3  # extra tries for a task whose process died


@dataclass(frozen=True)
class Failure:
    """A task that raised, or whose process died on every try.

    `error` is one line. A task that raised anything but a DrivelogError (bad input) or an
    OSError (a full disk, a file that went away) hit a bug: `traceback` keeps where (from a
    worker process, the worker's own traceback).
    """

    error: str
    traceback: str | None = None


def failure(err: BaseException, remote_traceback: str | None = None) -> Failure:
    """The Failure of a task that raised `err` (a Ray task's traceback comes as text)."""
    if isinstance(err, DrivelogError | OSError):
        return Failure(describe(err))
    text = remote_traceback or "".join(traceback.format_exception(err))
    return Failure(describe(err), text)


def describe(err: BaseException) -> str:
    """One line for an exception: its type and its first line."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0]}" if text else type(err).__name__


@dataclass
class Executor:
    """An open executor: `workers` tasks run at once; `map` runs tasks and yields results."""

    cfg: ExecutorConfig
    workers: int
    preload: list[str] = field(default_factory=list)  # modules the local workers import once
    initializer: Callable[[], None] | None = None  # run once in each worker process

    def map(self, fn: Callable[[Any], Any], tasks: list[Any]) -> Iterator[tuple[int, Any]]:
        """Run fn on every task; yield (index, result or Failure) as each finishes."""
        if not tasks:
            return iter(())
        if self.cfg.kind == "ray":
            return self._map_ray(fn, tasks)
        if self.workers <= 1 or len(tasks) <= 1:
            return self._map_here(fn, tasks)
        return self._map_processes(fn, tasks)

    def _map_here(self, fn: Callable[[Any], Any], tasks: list[Any]) -> Iterator[tuple[int, Any]]:
        for index, task in enumerate(tasks):
            try:
                yield index, fn(task)
            except Exception as err:
                yield index, failure(err)

    def _map_processes(
        self, fn: Callable[[Any], Any], tasks: list[Any]
    ) -> Iterator[tuple[int, Any]]:
        # Workers fork from a server that has imported the stage once: no import cost per
        # worker, and none of the parent's threads are inherited.
        tries = [0] * len(tasks)
        left = set(range(len(tasks)))
        while left:
            # A worker that dies breaks the whole pool. The tasks that had started then each
            # count a try, and every unfinished task runs again in a fresh pool.
            started = multiprocessing.get_context("forkserver").Array("b", len(tasks), lock=False)
            with forkserver_pool(
                min(self.workers, len(left)),
                self.preload,
                initializer=_start_worker,
                initargs=(started, os.getpid(), self.initializer),
            ) as pool:
                futures: dict[Future[Any], int] = {
                    pool.submit(_tracked, fn, i, tasks[i]): i for i in sorted(left)
                }
                broken = False
                while futures:
                    done, _ = wait(futures, return_when=FIRST_COMPLETED)
                    for future in done:
                        index = futures.pop(future)
                        err = future.exception()
                        if isinstance(err, BrokenProcessPool):
                            broken = True
                            # None had started (the initializer failed): each counts a try.
                            tries[index] += 1 if started[index] or not any(started) else 0
                            if tries[index] <= self.cfg.retries:
                                continue
                            err = DrivelogError(
                                f"its worker process died {tries[index]} times; giving up"
                            )
                        left.discard(index)
                        # A task's own exception carries the worker's traceback as its cause.
                        yield index, (failure(err) if err else future.result())
                if broken:
                    log.warning("a worker process died; running its tasks again")

    def _map_ray(self, fn: Callable[[Any], Any], tasks: list[Any]) -> Iterator[tuple[int, Any]]:
        import ray

        remote = ray.remote(num_cpus=1, max_retries=self.cfg.retries, retry_exceptions=False)(
            _ray_task
        )
        pending: dict[Any, int] = {}
        queue = iter(enumerate(tasks))
        for index, task in queue:
            pending[remote.remote(self.initializer, fn, task)] = index
            if len(pending) >= self.workers:  # the rest are submitted as these finish
                break
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                index = pending.pop(ref)
                try:
                    yield index, ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    yield index, failure(err.cause or err, str(err))
                except ray.exceptions.RayError as err:
                    yield index, Failure(describe(err))
                for next_index, task in queue:
                    pending[remote.remote(self.initializer, fn, task)] = next_index
                    break


#: The preload of the forkserver that this process started (None: none yet), how many of this
#: process's pools are open, and the lock over both.
_served: list[str] | None = None
_open_pools = 0
_pools_lock = threading.Lock()


@contextmanager
def forkserver_pool(
    workers: int, preload: list[str], **options: Any
) -> Iterator[ProcessPoolExecutor]:
    """A process pool whose workers fork from a server that has imported `preload`.

    A process has one forkserver, and its preload is the one set when it starts: in a process
    that runs stage after stage (`drivelog demo`, `drivelog experiment`) the first pool's held
    for every later one, whose workers each imported their stage themselves (ingest after
    synth: 0.6 s of a 2.2-s ingest, docs/dataset.md). So a pool whose preload the running
    server lacks, while no other pool of this process is open, stops that server (its pools
    closed, their workers have exited, so it exits at once) and starts one that preloads both.
    """
    global _served, _open_pools
    with _pools_lock:
        if _served is not None and not set(preload) <= set(_served) and not _open_pools:
            from multiprocessing import forkserver

            forkserver._forkserver._stop()  # type: ignore[attr-defined]  # as CPython's tests do
            preload, _served = list(dict.fromkeys([*_served, *preload])), None
        context = multiprocessing.get_context("forkserver")
        if _served is None:
            context.set_forkserver_preload(preload)
            _start_forkserver()
            _served = list(preload)
        _open_pools += 1
    try:
        with ProcessPoolExecutor(workers, context, **options) as pool:
            yield pool
    finally:
        with _pools_lock:
            _open_pools -= 1


def _start_forkserver() -> None:
    """Start the forkserver (once per driver) without the working directory on its sys.path.

    It is started as `python -c ...`, which puts the working directory first on sys.path, and
    its preload imports the stages: a user's `concurrent.py` or `numpy/` in the folder where
    they run drivelog would be imported by every worker. PYTHONSAFEPATH (Python 3.11+) stops
    that; it is set only while the server starts.
    """
    from multiprocessing import forkserver

    saved = os.environ.get("PYTHONSAFEPATH")
    os.environ["PYTHONSAFEPATH"] = "1"
    try:
        forkserver.ensure_running()
    finally:
        if saved is None:
            del os.environ["PYTHONSAFEPATH"]
        else:
            os.environ["PYTHONSAFEPATH"] = saved


_STARTED: Any = None  # in a local worker: the pool's shared flags, one per task


def _exit_with(driver: int) -> None:
    """Make this worker exit the moment the driver process ends, however it ends.

    Nothing else would stop it: the pool's queues stay open in the worker itself, and the
    forkserver lives as long as any worker does. Without this, the workers of a killed
    driver go on writing their units' files into the output.
    """

    def watch() -> None:
        if hasattr(os, "pidfd_open"):  # Linux: wait on the driver itself, no polling
            with contextlib.suppress(OSError):  # an OSError: it had already ended
                select.select([os.pidfd_open(driver)], [], [])
        else:
            while _running(driver):
                time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="drivelog-driver-watch", daemon=True).start()


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _start_worker(started: Any, driver: int, initializer: Callable[[], None] | None) -> None:
    global _STARTED
    _STARTED = started
    _exit_with(driver)
    if initializer is not None:
        initializer()


def _tracked(fn: Callable[[Any], Any], index: int, task: Any) -> Any:
    """One task in a local worker; it flags itself started, so a death is put down to it."""
    _STARTED[index] = 1
    return fn(task)


_INITIALISED: set[Any] = set()


def _ray_task(initializer: Callable[[], None] | None, fn: Callable[[Any], Any], task: Any) -> Any:
    """One task in a Ray worker: the stage's initializer runs once per worker process."""
    if initializer is not None and initializer not in _INITIALISED:
        initializer()
        _INITIALISED.add(initializer)
    return fn(task)


def _check_reachable(address: str) -> None:
    """Fail fast on an address where nothing listens: Ray itself would wait for minutes."""
    host_port = address.removeprefix("ray://")
    if host_port in ("auto", "local") or ":" not in host_port:
        return
    host, port = host_port.rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except (OSError, ValueError) as err:
        raise DrivelogError(f"no Ray cluster at {address}: {describe(err)}") from None


def _token_source() -> str | None:
    """Where Ray takes this driver's authentication token from, in Ray's own order."""
    if os.environ.get("RAY_AUTH_TOKEN"):
        return "RAY_AUTH_TOKEN"
    if os.environ.get("RAY_AUTH_TOKEN_PATH"):
        return f"RAY_AUTH_TOKEN_PATH ({os.environ['RAY_AUTH_TOKEN_PATH']})"
    default = Path.home() / ".ray" / "auth_token"
    return str(default) if default.is_file() else None


def _token_refused(address: str) -> str:
    """The one line for a cluster that wants a token this driver lacks, or does not match."""
    source = _token_source()
    fix = (
        "the token is what `ray get-auth-token` prints on the cluster's head node; put it in "
        "~/.ray/auth_token here, or point RAY_AUTH_TOKEN_PATH at a file that holds it "
        "(docs/scale.md)"
    )
    if source is None:
        return f"the Ray cluster at {address} wants an authentication token and none is set: {fix}"
    return (
        f"the Ray cluster at {address} refused the authentication token from {source} "
        f"(not its token, or the cluster has token authentication off): {fix}"
    )


@contextmanager
def _native_stderr_held() -> Iterator[list[bytes]]:
    """Hold what is written to file descriptor 2 inside the block; the caller may replay it.

    Ray's core prints a warning of its own straight to fd 2 before it raises an
    authentication error, which drivelog reports as one line.
    """
    held: list[bytes] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield held
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            held.append(capture.read())


def _connect(ray: Any, address: str | None) -> None:
    """ray.init; a cluster that is not there, or that refuses this driver, is one line."""
    where = address or "the default address"
    refused, failure = False, None
    with _native_stderr_held() as held:
        try:
            ray.init(
                address=address,
                include_dashboard=False,
                logging_level=logging.WARNING,
                configure_logging=False,
            )
        except ray.exceptions.AuthenticationError:  # Ray >= 2.52, the least pyproject allows
            refused = True
        except (ConnectionError, RuntimeError, ValueError) as err:
            failure = describe(err)
    if refused:
        raise DrivelogError(_token_refused(where))
    os.write(2, held[0])  # what Ray said, for anything but a refused token
    if failure is not None:
        raise DrivelogError(f"no Ray cluster at {where}: {failure}")


@contextmanager
def open_executor(
    cfg: ExecutorConfig,
    preload: list[str] | None = None,
    initializer: Callable[[], None] | None = None,
) -> Iterator[Executor]:
    """Start the executor (connect to Ray for kind "ray"); stop what was started on exit.

    Raises:
        DrivelogError: an unknown kind, Ray not installed, or no cluster at the address.
    """
    if cfg.kind == "local":
        workers = cfg.workers or os.cpu_count() or 1
        yield Executor(cfg, max(workers, 1), preload or [], initializer)
        return
    if cfg.kind != "ray":
        raise DrivelogError(f"unknown executor '{cfg.kind}'; choose {' or '.join(EXECUTORS)}")
    try:
        import ray
    except ImportError:
        raise DrivelogError("--executor ray needs Ray: pip install 'drivelog[ray]'") from None
    started = not ray.is_initialized()
    if started:
        if cfg.ray_address:
            _check_reachable(cfg.ray_address)
        _connect(ray, cfg.ray_address)
    try:
        workers = cfg.workers or int(ray.cluster_resources().get("CPU", 1))
        yield Executor(cfg, max(workers, 1), preload or [], initializer)
    finally:
        if started:
            ray.shutdown()


__all__ = [
    "EXECUTORS",
    "Executor",
    "ExecutorConfig",
    "Failure",
    "describe",
    "failure",
    "open_executor",
]
