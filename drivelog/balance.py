"""Data balancing, exactly as the paper's Section III-C and DESIGN.md section 3.

Split the data into k bins by steering with edges x_0 = min ... x_k = max chosen so that
N_j * (x_j - x_{j-1}) is the same for every bin; weight every sample of bin j by
w_j = (x_j - x_{j-1}) / N_j * W / (x_k - x_0) with W = N, so that the total weight is N and each
bin's total is proportional to its width; then do the same inside each steering bin with respect
to speed, keeping the bin's total.

Edges are found directly rather than by gradient descent: for a common product c, bins are laid
greedily from x_0, each edge where count x width reaches c (a closed form between two samples);
c is bisected until the last bin's product meets it; then every edge is re-placed in turn to
equalise its two neighbouring bins, sweeping back and forth until nothing moves (the fixed point
the paper's gradient descent seeks). Bins are half-open [x_{j-1}, x_j), the last closed. Samples
tied at an edge may be split between its two bins, the first ones in table order going below, so
that a spike of frames at exactly 0 still gets equal products.

The tolerance (`check_equal_products`), with c the median of the products and w_j = x_j - x_{j-1}:
every |N_j w_j - c| <= max(2, k - 1) * max_j w_j. One sample more or less changes a bin's
product by its width; at the fixed point neighbouring bins differ by at most about that step, so
the spread over k bins stays within k - 1 such steps. In practice it is far smaller: with a
hundred or more samples per bin every product lies within 2 % of c, ties or not (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivelog.config import SPEED_BINS, STEERING_BINS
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
    distinct: int  # distinct values in the data (see distinct_count)

    @property
    def k(self) -> int:
        return len(self.counts)

    @property
    def widths(self) -> FloatArray:
        return np.diff(self.edges)

    def index(self, values: FloatArray) -> NDArray[np.integer]:
        """The bin of each value of a table (in table order, which decides tied edges)."""
        # One comparison pass per interior edge: far cheaper than a binary search per value.
        idx: NDArray[np.integer] = np.zeros(
            len(values), dtype=np.uint8 if self.k < 256 else np.int32
        )
        for edge in self.edges[1:-1]:
            idx += np.asarray(values >= edge, dtype=idx.dtype)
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
        weights: NDArray[np.float64] = self.widths / self.counts * total / span
        return weights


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


def _equalise_pair(v: FloatArray, edges: FloatArray, bounds: IntArray, j: int) -> bool:
    """Move edge j (and the samples either side of it) so that bins j - 1 and j have equal
    count x width; returns whether it moved. `bounds[j]` is the first sorted sample above it."""
    s, t = int(bounds[j - 1]), int(bounds[j + 1])
    a, c = float(edges[j - 1]), float(edges[j + 1])
    total = t - s
    if total < 2:
        return False

    def point(m: int) -> float:  # where m samples below and total - m above have equal products
        return (m * a + (total - m) * c) / total

    # The smallest m whose next sample lies at or above its equalising point.
    lo, hi = 1, total - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if v[s + mid] >= point(mid):
            hi = mid
        else:
            lo = mid + 1
    m = lo
    e = min(point(m), float(v[s + m]))  # no m reaches its point: end just below the last sample
    if e < v[s + m - 1]:
        # Between two counts lies a tie or a gap: end at the last sample below, with whichever
        # count leaves the two products nearer each other.
        e = float(v[s + m - 1])
        options = [
            mm for mm in (m - 1, m) if 1 <= mm <= total - 1 and v[s + mm - 1] <= e <= v[s + mm]
        ]
        m = min(options or [m], key=lambda mm: abs(mm * (e - a) - (total - mm) * (c - e)))
    if not a < e < c or (m == bounds[j] - s and e == edges[j]):
        return False  # a bin may not shrink to nothing; or nothing to move
    edges[j], bounds[j] = e, s + m
    return True


def distinct_count(sorted_values: FloatArray) -> int:
    """Distinct values of sorted data: neighbours closer than a billionth of the range, or than
    a few units in the last place of their magnitude (floating-point noise: no edge fits
    between them), count as one."""
    v = np.asarray(sorted_values, dtype=np.float64)
    if len(v) == 0:
        return 0
    lo, hi = float(v[0]), float(v[-1])
    resolution = max(1e-9 * (hi - lo), 8 * float(np.spacing(max(abs(lo), abs(hi)))))
    return int(np.count_nonzero(np.diff(v) > resolution)) + 1


def equal_product_bins(sorted_values: FloatArray, k: int) -> Bins:
    """Bins with equal count x width over sorted values (see the module's description).

    k is lowered to the number of distinct values when there are fewer (every bin must have a
    width), values closer than a billionth of the range (or than floating-point noise) counting
    as one; a constant variable gets one bin.
    """
    v = np.asarray(sorted_values, dtype=np.float64)
    n = len(v)
    if n == 0:
        raise BalanceError("no values to balance")
    lo, hi = float(v[0]), float(v[-1])
    distinct = distinct_count(v)
    k = max(1, min(k, distinct))
    if k == 1 or hi == lo:
        return Bins(
            np.array([lo, hi]),
            np.array([n], np.int64),
            np.zeros(0, np.int64),
            n * (hi - lo),
            distinct,
        )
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
    bounds = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    # Where the data is coarse (a spike of ties) the greedy's last bin can miss c by far: the
    # bisection stops at a jump. Relax: re-place each edge to equalise its two bins, sweeping
    # back and forth until nothing moves, as the paper's gradient descent would settle.
    for sweep in range(200):
        moved = False
        order = range(1, k) if sweep % 2 == 0 else range(k - 1, 0, -1)
        for j in order:
            moved |= _equalise_pair(v, edge_array, bounds, j)
        if not moved:
            break
    counts = np.diff(bounds).tolist()
    low = float(np.median(np.asarray(counts) * np.diff(edge_array)))
    # How many samples equal to each interior edge the bin below it took.
    positions = bounds[1:-1]
    first_equal = np.searchsorted(v, edge_array[1:-1], side="left")
    below = np.maximum(positions - first_equal, 0)
    return Bins(edge_array, np.asarray(counts, np.int64), below.astype(np.int64), low, distinct)


def product_deviation(bins: Bins) -> float:
    """The largest relative difference of a bin's count x width from the common product."""
    if bins.k == 1 or bins.product == 0:
        return 0.0
    return float(np.abs(bins.counts * bins.widths / bins.product - 1).max())


def check_equal_products(bins: Bins) -> bool:
    """Whether the bins meet the stated tolerance: every bin's count x width within
    max(2, k - 1) samples' share of the widest bin of the common (median) product."""
    if bins.k == 1:
        return True
    miss = np.abs(bins.counts * bins.widths - bins.product)
    steps = max(2, bins.k - 1)
    return bool(np.all(miss <= steps * bins.widths.max() + 1e-9 * bins.product))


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
    steering: FloatArray,
    speed: FloatArray,
    steering_bins: int = STEERING_BINS,
    speed_bins: int = SPEED_BINS,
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
    speed_bin: NDArray[np.integer] = np.zeros(n, dtype=np.uint8 if speed_bins < 256 else np.int32)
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


def balance_within(
    groups: NDArray[np.integer],
    steering: FloatArray,
    speed: FloatArray,
    steering_bins: int = STEERING_BINS,
    speed_bins: int = SPEED_BINS,
) -> tuple[FloatArray, dict[int, Balance]]:
    """The paper's weights computed inside each group on its own (each route command), every
    group keeping its row count as its total weight: steering is flattened among a turn's own
    frames, not against all straight driving. Returns the weights and each group's Balance.

    Raises:
        BalanceError: as balance_weights, for any group.
    """
    groups = np.asarray(groups)
    if len(groups) != len(steering):
        raise BalanceError(f"{len(groups)} group labels but {len(steering)} rows")
    weights = np.empty(len(groups))
    parts = {}
    for group in np.unique(groups):
        rows = np.flatnonzero(groups == group)
        part = balance_weights(steering[rows], speed[rows], steering_bins, speed_bins)
        weights[rows] = part.weights
        parts[int(group)] = part
    return weights, parts
