"""The machine itself: what two processes get done against one, in pure Python, in this run.

Every two-process figure in the table (ingest and its bare loop, synth's workers, Ray's, the
loader's) assumes two cores that each run at full speed at once. On this development machine
they do not always: on 2026-12-24 two processes that each spin through the same loop took 0.22
s each where one alone took 0.115, at other hours of the same day nearly twice one's work (the
synth workers' gain went from 1.9x to 1.3x between two runs of `make bench` an hour apart).
This measures it, at the point of `make bench` where it runs: the same CPU-bound loop in one
process, then in two at once, by turns (`--pairs`), the figure the median of the pairs'
throughput ratios (two's work a second over one's). Below its bar (1.8), the run's
two-process figures measure the host, not drivelog.

    python benchmarks/bench_machine.py [--pairs P]
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import time

from table import report_figure

REQUIRED = 1.8
LOOP = 2_000_000


def spin(_: int) -> float:
    """Seconds for a fixed pure-Python loop."""
    start = time.perf_counter()
    total = 0
    for i in range(LOOP):
        total += i * i
    return time.perf_counter() - start


def two_over_one(pool: multiprocessing.pool.Pool) -> float:
    """Two processes' loops a second over one's: one loop alone, then two at once."""
    alone = pool.apply(spin, (0,))
    start = time.perf_counter()
    pool.map(spin, range(2), chunksize=1)
    together = time.perf_counter() - start
    return 2 * alone / together


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=9)
    args = parser.parse_args()
    with multiprocessing.get_context("forkserver").Pool(2) as pool:
        pool.map(spin, range(2), chunksize=1)  # both started
        ratios = [two_over_one(pool) for _ in range(args.pairs)]
    print("two processes / one, each pair:", " ".join(f"{r:.2f}" for r in ratios))
    met = report_figure(
        "the machine: two processes' pure-Python work / one's (median of pairs)",
        statistics.median(ratios),
        "the same loop in one process, by turns",
        at_least=REQUIRED,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
