"""Synchronisation on the front camera clock (DESIGN.md section 1, the paper's Section IV-A).

For each front frame at time t every signal contributes its latest value received at or before t,
never a later one; side cameras contribute their frame nearest to t within a tolerance (cameras
are triggered together, so a side frame may lie slightly after t); a front-camera gap longer than
a limit starts a new episode.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

IntArray = NDArray[np.int64]


def latest_at_or_before(sample_t: IntArray, frame_t: IntArray) -> IntArray:
    """Index of the last sample with time <= each frame time (-1 where there is none).

    `sample_t` must be sorted; equal times resolve to the last of them (the latest received).
    """
    return np.searchsorted(sample_t, frame_t, side="right").astype(np.int64) - 1


def nearest_within(sample_t: IntArray, frame_t: IntArray, tolerance_ns: int) -> IntArray:
    """Index of the sample nearest each frame time, if within the tolerance (else -1)."""
    if len(sample_t) == 0:
        return np.full(len(frame_t), -1, dtype=np.int64)
    right = np.clip(np.searchsorted(sample_t, frame_t, side="left"), 0, len(sample_t) - 1)
    left = np.clip(right - 1, 0, len(sample_t) - 1)
    pick = np.where(
        np.abs(sample_t[left] - frame_t) <= np.abs(sample_t[right] - frame_t), left, right
    )
    return np.where(np.abs(sample_t[pick] - frame_t) <= tolerance_ns, pick, -1).astype(np.int64)


def split_episodes(frame_t: IntArray, max_gap_ns: int) -> tuple[IntArray, IntArray]:
    """Episode index and frame index within the episode, for sorted frame times.

    A gap longer than `max_gap_ns` between consecutive frames starts a new episode.
    """
    if len(frame_t) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    new = np.concatenate([[True], np.diff(frame_t) > max_gap_ns])
    episode = np.cumsum(new).astype(np.int64) - 1
    starts = np.flatnonzero(new)
    frame = np.arange(len(frame_t), dtype=np.int64) - starts[episode]
    return episode, frame


def sample_window(
    sample_t: IntArray, sample_v: NDArray[np.float64], frame_t: IntArray, k: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each frame's k latest samples at or before its time, oldest first: (values, ages in
    seconds), each (frames, k). Never a later sample. Where fewer than k came before, the
    earliest repeats; a frame with no sample at or before it gets NaN."""
    if not len(sample_t):
        return np.full((len(frame_t), k), np.nan), np.full((len(frame_t), k), np.nan)
    last = latest_at_or_before(sample_t, frame_t)
    safe = np.maximum(last[:, None] - np.arange(k - 1, -1, -1)[None, :], 0)
    none = (last < 0)[:, None]
    values = np.where(none, np.nan, sample_v[safe])
    ages = np.where(none, np.nan, (frame_t[:, None] - sample_t[safe]) / 1e9)
    return values, ages


def samples_per_interval(
    sample_t: IntArray, frame_t: IntArray, first: NDArray[np.bool_]
) -> IntArray:
    """How many samples fall in each interval (t_previous, t] between consecutive frames of an
    episode (`first` marks each episode's first frame, which has no interval before it). A
    window of k samples per frame holds every one of them where no count exceeds k."""
    last = latest_at_or_before(sample_t, frame_t)
    return np.diff(last)[~first[1:]] if len(last) > 1 else np.zeros(0, np.int64)
