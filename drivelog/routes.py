"""Route commands from the route the driver took (the paper's Section IV-A).

Per episode: a trajectory (GNSS, odometry, or dead reckoning from speed and yaw rate or steering)
becomes a heading as a function of distance travelled; junction turns are stretches of high
curvature whose total heading change passes a threshold; each turn's command holds from a
look-ahead distance before it through its end. Frames outside turns are lane following.

Heading is taken against distance, not time: it holds through standstill by construction, and is
fitted over several metres of path rather than differenced fix to fix.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from drivelog.config import RouteConfig
from drivelog.errors import DrivelogError

FloatArray = NDArray[np.float64]


class RouteCommand(IntEnum):
    """A frame's route command (the paper's straight, left, right), as the shards store it."""

    STRAIGHT = 0
    LEFT = 1
    RIGHT = 2


STRAIGHT, LEFT, RIGHT = RouteCommand
COMMANDS = tuple(command.name.lower() for command in RouteCommand)  # by value
EARTH_RADIUS_M = 6_378_137.0


class RouteError(DrivelogError):
    """A trajectory cannot be built from what the dataset holds."""


@dataclass(frozen=True)
class Turn:
    """A detected turn, in distance along its episode."""

    s_start: float
    s_end: float
    angle_deg: float  # signed: + left

    @property
    def command(self) -> int:
        return LEFT if self.angle_deg > 0 else RIGHT


def travelled_distance(time_ns: NDArray[np.int64], speed: FloatArray) -> FloatArray:
    """Distance along the episode at each frame: speed integrated over time (trapezoids)."""
    t = (np.asarray(time_ns) - time_ns[0]) / 1e9
    v = np.nan_to_num(np.asarray(speed, dtype=np.float64))
    return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])


def to_local_metres(lat: FloatArray, lon: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Latitude/longitude to east/north metres about the first valid fix."""
    ok = np.isfinite(lat) & np.isfinite(lon)
    if not ok.any():
        return np.full(len(lat), np.nan), np.full(len(lat), np.nan)
    lat0, lon0 = float(lat[ok][0]), float(lon[ok][0])
    north = np.radians(lat - lat0) * EARTH_RADIUS_M
    east = np.radians(lon - lon0) * EARTH_RADIUS_M * np.cos(np.radians(lat0))
    return east, north


def _box_linear_fit(
    s: FloatArray, values: FloatArray, grid: FloatArray, half: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Local linear fit of values(s) at each grid point over s in [g - half, g + half].

    Returns the fitted value, its slope and the distance the points used span, from prefix
    sums.
    """
    order = np.argsort(s, kind="stable")
    s, values = s[order], values[order]
    c = [
        np.concatenate([[0.0], np.cumsum(a)])
        for a in (np.ones_like(s), s, s * s, values, s * values)
    ]
    lo = np.searchsorted(s, grid - half, side="left")
    hi = np.searchsorted(s, grid + half, side="right")
    n, sx, sxx, sy, sxy = (arr[hi] - arr[lo] for arr in c)
    span = np.where(hi > lo, s[np.maximum(hi - 1, 0)] - s[np.minimum(lo, len(s) - 1)], 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_s = sx / n
        var = sxx / n - mean_s**2
        slope = np.where(var > 1e-6, (sxy / n - mean_s * sy / n) / var, np.nan)
        value = sy / n + slope * (grid - mean_s)
    return value, slope, span


def _nan_box_mean(values: FloatArray, half: int) -> FloatArray:
    """The mean of the finite values within +- half samples (NaN where there are none)."""
    ok = np.isfinite(values)
    sums = np.concatenate([[0.0], np.cumsum(np.where(ok, values, 0.0))])
    counts = np.concatenate([[0], np.cumsum(ok)])
    index = np.arange(len(values))
    lo, hi = np.maximum(index - half, 0), np.minimum(index + half + 1, len(values))
    n = counts[hi] - counts[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (sums[hi] - sums[lo]) / n, np.nan)


def _fill_nan(grid: FloatArray, values: FloatArray) -> FloatArray:
    ok = np.isfinite(values)
    if not ok.any():
        return values
    return np.interp(grid, grid[ok], values[ok])


@dataclass(frozen=True)
class HeadingProfile:
    """Heading (rad, unwrapped) against distance; `bridged` marks where fixes were missing."""

    grid: FloatArray
    heading: FloatArray
    bridged: NDArray[np.bool_]
    rejected_fixes: int = 0
    fused: bool = False  # dead reckoning gave the heading's shape, the fixes its drift


def heading_from_positions(
    s: FloatArray, x: FloatArray, y: FloatArray, cfg: RouteConfig, yaw: FloatArray | None = None
) -> HeadingProfile:
    """Heading on a distance grid, from noisy positions at distances s.

    Fixes far from a first fit are rejected and the path refitted. With `yaw` (a heading per
    frame by dead reckoning from the yaw rate or steering) the two are fused: the shape of the
    heading comes from dead reckoning, and the fixes correct its drift, their difference being
    averaged over +- `fusion_m` of path, so that GNSS noise does not blur a turn and a dropout
    (marked as bridged) is crossed on dead reckoning alone. Without `yaw`, the heading is the
    fixes' own, interpolated across gaps.
    """
    ok = np.isfinite(x) & np.isfinite(y)
    grid = np.arange(0.0, max(float(s[-1]), 0.0) + cfg.grid_m, cfg.grid_m)
    if ok.sum() < 3:
        raise RouteError("fewer than three position fixes in the episode")
    s_ok, x_ok, y_ok = s[ok], x[ok], y[ok]
    rejected = 0
    for _ in range(2):
        fx, _, _ = _box_linear_fit(s_ok, x_ok, s_ok, 2 * cfg.smoothing_m)
        fy, _, _ = _box_linear_fit(s_ok, y_ok, s_ok, 2 * cfg.smoothing_m)
        far = np.hypot(x_ok - fx, y_ok - fy) > cfg.outlier_m
        if not far.any():
            break
        rejected += int(far.sum())
        s_ok, x_ok, y_ok = s_ok[~far], x_ok[~far], y_ok[~far]
    _, dx, span = _box_linear_fit(s_ok, x_ok, grid, cfg.smoothing_m)
    _, dy, _ = _box_linear_fit(s_ok, y_ok, grid, cfg.smoothing_m)
    # A heading needs fixes spread along the path: a cluster (standstill at the edge of a
    # dropout) only measures GNSS noise.
    heading = np.where(span >= cfg.smoothing_m, np.arctan2(dy, dx), np.nan)
    valid = np.isfinite(heading)
    if not valid.any():
        raise RouteError("the position fixes do not span enough distance for a heading")
    unwrapped = np.full(len(grid), np.nan)
    unwrapped[valid] = np.unwrap(heading[valid])
    if yaw is None:
        return HeadingProfile(grid, _fill_nan(grid, unwrapped), ~valid, rejected)
    reckoned = heading_from_yaw(s, yaw, cfg).heading
    # The fixes' heading relative to dead reckoning is a slow drift: wrap it point by point and
    # unwrap that, never the fixes' heading itself, which is ambiguous across a long dropout
    # (two left turns in one gap look like a U-turn either way).
    residual = np.full(len(grid), np.nan)
    relative = np.angle(np.exp(1j * (heading[valid] - reckoned[valid])))
    residual[valid] = np.unwrap(relative)
    offset = _nan_box_mean(residual, round(cfg.fusion_m / cfg.grid_m))
    # Dead reckoning that disagrees with the fixes beyond what drift explains (a wrongly scaled
    # steering signal, a yaw rate of the wrong sign) is not used: the fixes alone decide. The
    # residual is compared over a turn's length (+- 10 m), where GNSS noise has averaged out.
    local = _nan_box_mean(residual, round(10.0 / cfg.grid_m))
    disagreement = float(np.nanstd(local - offset)) if valid.sum() > 1 else 0.0
    if disagreement > np.radians(cfg.fusion_max_disagreement_deg):
        return HeadingProfile(grid, _fill_nan(grid, unwrapped), ~valid, rejected)
    return HeadingProfile(grid, reckoned + _fill_nan(grid, offset), ~valid, rejected, fused=True)


def heading_from_yaw(s: FloatArray, yaw: FloatArray, cfg: RouteConfig) -> HeadingProfile:
    """Heading on the distance grid from a heading per frame (dead reckoning)."""
    grid = np.arange(0.0, max(float(s[-1]), 0.0) + cfg.grid_m, cfg.grid_m)
    # At standstill many frames share one distance: keep the last heading at each.
    keep = np.concatenate([np.diff(s) > 0, [True]])
    heading = np.interp(grid, s[keep], yaw[keep])
    return HeadingProfile(grid, heading, np.zeros(len(grid), dtype=bool))


def integrate_yaw(time_ns: NDArray[np.int64], yaw_rate: FloatArray) -> FloatArray:
    """Heading by integrating a yaw rate (rad/s) over time."""
    t = (np.asarray(time_ns) - time_ns[0]) / 1e9
    r = np.nan_to_num(np.asarray(yaw_rate, dtype=np.float64))
    return np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * np.diff(t))])


def bicycle_yaw_rate(
    speed: FloatArray,
    steering: FloatArray,
    wheelbase_m: float,
    steering_ratio: float,
    steering_wheel_max_deg: float,
) -> FloatArray:
    """Yaw rate of a kinematic bicycle from speed and normalised steering."""
    road_angle = np.radians(np.asarray(steering) * steering_wheel_max_deg / steering_ratio)
    return np.asarray(speed) / wheelbase_m * np.tan(road_angle)


def detect_turns(profile: HeadingProfile, cfg: RouteConfig) -> list[Turn]:
    """Turns: stretches of curvature above the threshold, of one sign, whose heading change
    (measured `heading_pad_m` beyond each end) is at least the turn angle.

    A bridged stretch (no fixes) counts as curving: what happened there is only known from the
    heading on either side, which the turn angle then judges.
    """
    grid, heading = profile.grid, profile.heading
    if len(grid) < 3:
        return []
    curvature = np.gradient(heading, cfg.grid_m)
    curving = (np.abs(curvature) > cfg.curvature_per_m) | (profile.bridged & (curvature != 0))
    sign = np.sign(curvature) * curving
    turns: list[Turn] = []
    for direction in (1, -1):
        runs = _runs(sign == direction)
        merged: list[list[int]] = []
        gap = round(cfg.merge_gap_m / cfg.grid_m)
        for start, end in runs:
            if merged and start - merged[-1][1] <= gap:
                merged[-1][1] = end
            else:
                merged.append([start, end])
        pad = round(cfg.heading_pad_m / cfg.grid_m)
        for start, end in merged:
            lo, hi = max(start - pad, 0), min(end + pad, len(grid) - 1)
            before, after = heading[lo], heading[hi]
            angle = float(np.degrees(after - before))
            if abs(angle) < cfg.turn_angle_deg or np.sign(angle) != direction:
                continue
            # The manoeuvre's ends: where its heading change passes 10 % and 90 %, not where the
            # curvature (spread by the car's steering lag and by the fit) crosses a threshold.
            progress = (heading[lo : hi + 1] - before) / (after - before)
            first = lo + int(np.argmax(progress >= cfg.start_fraction))
            last = lo + int(np.argmax(progress >= cfg.end_fraction))
            turns.append(Turn(float(grid[first]), float(grid[last]), angle))
    return sorted(turns, key=lambda turn: turn.s_start)


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(first, last) index of each run of True."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def commands_for(
    s: FloatArray, turns: list[Turn], cfg: RouteConfig, first_id: int
) -> tuple[NDArray[np.int8], NDArray[np.int32]]:
    """Per frame the command and the manoeuvre id (-1 for lane following)."""
    command = np.zeros(len(s), dtype=np.int8)
    manoeuvre = np.full(len(s), -1, dtype=np.int32)
    for k, turn in enumerate(turns):
        window = (s >= turn.s_start - cfg.lookahead_m) & (s <= turn.s_end)
        command[window] = turn.command
        manoeuvre[window] = first_id + k
    return command, manoeuvre
