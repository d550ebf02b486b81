"""Balancing 10 million frames against one numpy.sort of the same 10 million values.

The data is skewed like real driving: most frames near straight (a third exactly 0), a
fraction of turns, speed with a spike at standstill. Both are timed in the same run, best of
three; prints the ratio (the bar: at most 10).
"""

from __future__ import annotations

import sys
import time

import numpy as np
from table import report_figure

from drivelog.balance import balance_weights, check_equal_products

N = 10_000_000
LIMIT = 10.0


def best_of(runs: int, fn: object) -> float:
    best = float("inf")
    for _ in range(runs):
        start = time.perf_counter()
        fn()  # type: ignore[operator]
        best = min(best, time.perf_counter() - start)
    return best


def main() -> int:
    rng = np.random.default_rng(0)
    steering = np.where(rng.random(N) < 0.8, rng.normal(0, 0.02, N), rng.uniform(-1, 1, N))
    steering[rng.random(N) < 0.3] = 0.0
    speed = np.where(rng.random(N) < 0.3, 0.0, rng.uniform(0, 15, N))
    sort_s = best_of(3, lambda: np.sort(steering))
    balance_s = best_of(3, lambda: balance_weights(steering, speed))
    result = balance_weights(steering, speed)
    assert check_equal_products(result.steering)
    print(f"{N} frames, {result.steering.k} steering x {len(result.speed[0].counts)} speed bins")
    print(f"numpy.sort:      {sort_s * 1e3:7.1f} ms")
    print(f"balance_weights: {balance_s * 1e3:7.1f} ms")
    print(f"ratio: {balance_s / sort_s:.1f} (limit: {LIMIT:.0f})")
    met = report_figure(
        "balance / one sort, time",
        balance_s / sort_s,
        "a sort of the steering column",
        at_most=LIMIT,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
