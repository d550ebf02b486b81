"""Data balancing, exactly as the paper's Section III-C and DESIGN.md section 3.

Split the data into k bins by steering with edges x_0 = min ... x_k = max chosen so that
N_j * (x_j - x_{j-1}) is the same for every bin; weight every sample of bin j by
w_j = (x_j - x_{j-1}) / N_j * W / (x_k - x_0) with W = N, so that the total weight is N and each
bin's total is proportional to its width; then do the same inside each steering bin with respect
to speed, keeping the bin's total.

Edges are found exactly rather than by gradient descent: for a common product c, bins are laid
greedily from x_0, each edge where count x width reaches c (a closed form between two samples);
c is bisected until the last bin's product equals c too. Bins are half-open [x_{j-1}, x_j), the
last closed. Samples tied at an edge may be split between the two bins, the first ones in table
order going below: so even data with a heavy tie (steering exactly 0 for a third of the frames)
gets equal products. Equality then holds to one sample: every bin's N_j (x_j - x_{j-1}) lies
within one sample's share, x_j - x_{j-1}, of the common product (`check_equal_products`), which
for a bin of N_j samples is a relative error of at most 1 / N_j.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivelog.errors import DrivelogError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class BalanceError(DrivelogError):
    """Data that cannot be balanced (NaN values)."""


@dataclass(frozen=True)
class Bins:
    """Equal count-x-width bins over one variable.

    `below[j]` is how many samples equal to the interior edge `edges[j + 1]` belong to bin j
    (the first ones in table order); the others equal to it belong to bin j + 1.
    """

    edges: FloatArray  # k + 1 values, from the minimum to the maximum
    counts: IntArray  # k
    below: IntArray  # k - 1
    product: float  # the common N_j * (x_j - x_{j-1}); 0 for a constant variable

    @property
    def k(self) -> int:
        return len(self.counts)

    @property
    def widths(self) -> FloatArray:
        return np.diff(self.edges)

    def index(self, values: FloatArray) -> NDArray[np.integer]:
        """The bin of each value of a table (in table order, which decides tied edges)."""
        # One comparison pass per interior edge: far cheaper than a binary search per value.
        idx = np.zeros(len(values), dtype=np.uint8 if self.k < 256 else np.int32)
        for edge in self.edges[1:-1]:
            idx += values >= edge
        for j, below in enumerate(self.below.tolist()):
            if below:
                tied = np.flatnonzero(values == self.edges[j + 1])
                idx[tied[:below]] = j
        return idx

    def weights(self, total: float) -> FloatArray:
        """The per-sample weight of each bin: width / count * total / range (paper eq. 4)."""
        span = self.edges[-1] - self.edges[0]
        if span == 0:
            return np.full(self.k, total / max(int(self.counts.sum()), 1))
        return self.widths / self.counts * total / span


def _greedy(v: FloatArray, c: float, k: int) -> tuple[list[float], list[int], float]:
    """Lay k - 1 edges of product c from v[0]; return them, their bins' counts, and the last
    bin's product. Fewer edges and an infinite product mean the data ran out: c is too large.
    """
    n = len(v)
    edges = [float(v[0])]
    counts: list[int] = []
    start = 0  # sorted position of the current bin's first sample
    for _ in range(k - 1):
        a = edges[-1]
        # A bin of m samples [start, start + m) ending at b needs v[start+m-1] <= b <= v[start+m]
        # and m (b - a) = c. m (v[start+m] - a) grows with m: find the first m where it reaches c.
        lo, hi = 1, n - start
        while lo < hi:
            mid = (lo + hi) // 2
            if mid * (v[start + mid] - a) >= c:
                hi = mid
            else:
                lo = mid + 1
        m = lo
        if m >= n - start:
            return edges, counts, float("inf")
        u = float(v[start + m - 1])
        if m * (u - a) <= c:
            b = a + c / m
        else:
            # c / (u - a) lies between m - 1 and m: end the bin at u with whichever count comes
            # nearer c, splitting the samples tied at u if need be.
            b = u
            m = m if m - c / (u - a) < 0.5 or m == 1 else m - 1
        edges.append(b)
        counts.append(m)
        start += m
    rest = n - start
    counts.append(rest)
    return edges, counts, rest * (float(v[-1]) - edges[-1]) if rest else float("inf")


def equal_product_bins(sorted_values: FloatArray, k: int) -> Bins:
    """Bins with equal count x width over sorted values (see the module's description).

    A constant variable gets one bin; so does a single sample. k is at most the sample count.
    """
    v = np.asarray(sorted_values, dtype=np.float64)
    n = len(v)
    if n == 0:
        raise BalanceError("no values to balance")
    k = max(1, min(k, n))
    lo, hi = float(v[0]), float(v[-1])
    if k == 1 or hi == lo:
        return Bins(np.array([lo, hi]), np.array([n], np.int64), np.zeros(0, np.int64), n * (hi - lo))
    low, high = 0.0, n * (hi - lo)
    for _ in range(200):
        c = 0.5 * (low + high)
        edges, _, last = _greedy(v, c, k)
        if len(edges) == k and last > c:
            low = c  # k bins and the last one still fuller than c: c can grow
        else:
            high = c
        if high - low <= 1e-13 * high:
            break
    edges, counts, _ = _greedy(v, low, k)
    edge_array = np.array([*edges, hi])
    # How many samples equal to each interior edge the bin below it took.
    positions = np.cumsum(counts)[:-1]
    first_equal = np.searchsorted(v, edge_array[1:-1], side="left")
    below = np.maximum(positions - first_equal, 0)
    return Bins(edge_array, np.asarray(counts, np.int64), below.astype(np.int64), low)


def check_equal_products(bins: Bins, slack_samples: float = 1.0) -> bool:
    """Whether every bin's count x width lies within `slack_samples` samples' share of the
    common product (one sample adds or removes x_j - x_{j-1} from bin j's product)."""
    if bins.k == 1:
        return True
    products = bins.counts * bins.widths
    slack = slack_samples * bins.widths + 1e-9 * bins.product
    return bool(np.all(np.abs(products - bins.product) <= slack))


@dataclass(frozen=True)
class Balance:
    """Per-sample weights, and the bins that made them."""

    weights: FloatArray
    steering: Bins
    speed: tuple[Bins, ...]  # one per steering bin
    steering_bin: NDArray[np.integer]  # per row
    speed_bin: NDArray[np.integer]  # per row, within its steering bin

    @property
    def effective_sample_size(self) -> float:
        """(sum w)^2 / sum w^2: how many unweighted samples the weighted set is worth."""
        return float(self.weights.sum() ** 2 / np.square(self.weights).sum())


def _check_finite(name: str, values: FloatArray) -> None:
    bad = int(np.count_nonzero(~np.isfinite(values)))
    if bad:
        raise BalanceError(f"{name} is NaN or infinite in {bad} of {len(values)} rows")


def balance_weights(
    steering: FloatArray, speed: FloatArray, steering_bins: int = 10, speed_bins: int = 5
) -> Balance:
    """The paper's weights for any table: steering bins, then speed bins inside each.

    Raises:
        BalanceError: a value is NaN or infinite (the message says how many rows), or there are
            no rows.
    """
    steering = np.asarray(steering, dtype=np.float64)
    speed = np.asarray(speed, dtype=np.float64)
    if len(steering) != len(speed):
        raise BalanceError(f"{len(steering)} steering values but {len(speed)} speed values")
    _check_finite("steering", steering)
    _check_finite("speed", speed)
    n = len(steering)
    outer = equal_product_bins(np.sort(steering), steering_bins)
    steering_bin = outer.index(steering)
    outer_weights = outer.weights(float(n))
    weights = np.empty(n)
    speed_bin = np.zeros(n, dtype=np.uint8 if speed_bins < 256 else np.int32)
    inner_bins = []
    for j in range(outer.k):
        rows = np.flatnonzero(steering_bin == j)
        part = speed[rows]
        inner = equal_product_bins(np.sort(part), speed_bins)
        index = inner.index(part)
        # Inside a steering bin W is its own count, so the bin keeps its total N_j * w_j.
        weights[rows] = (inner.weights(float(len(rows))) * outer_weights[j])[index]
        speed_bin[rows] = index
        inner_bins.append(inner)
    return Balance(weights, outer, tuple(inner_bins), steering_bin, speed_bin)
