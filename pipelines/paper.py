"""The paper's Table 1 (Hawke et al. 2020), as printed: what the experiment report sets beside
drivelog's figures. tests/test_experiment.py reads the same rows out of the paper's source.

Per variant: attempts on routes A and B, distance driven (manoeuvres, of which lane following,
and traffic follow, m), intervention rate (m/int: manoeuvres, lane following, traffic follow),
success rates (left turns, right turns, stops behind the car: rate and N), open-loop MAE and
balanced MAE. None where the paper prints "-".
"""

from __future__ import annotations

from typing import Any, NamedTuple


class PaperRow(NamedTuple):
    attempts: tuple[int | None, int | None]  # routes A, B
    distance_m: tuple[float, float, float | None]  # manoeuvres, lane following, traffic follow
    m_per_intervention: tuple[float, float, float | None]  # the same
    success: tuple[tuple[float, int], tuple[float, int], tuple[float, int] | None]  # L, R, stop
    open_loop: tuple[float, float]  # MAE, balanced MAE


TABLE1: dict[str, PaperRow] = {
    "SV": PaperRow(
        (14, 12),
        (5113, 4094, 3158),
        (222, 372, 121),
        ((0.74, 31), (0.87, 31), (0.69, 36)),
        (0.0715, 0.0630),
    ),
    "MV": PaperRow(
        (14, 12),
        (5811, 4613, 3440),
        (306, 659, 191),
        ((0.70, 23), (0.86, 36), (0.65, 40)),
        (0.0744, 0.0706),
    ),
    "MVF": PaperRow(
        (14, 12),
        (5313, 4086, 2569),
        (253, 511, 161),
        ((0.78, 32), (0.82, 34), (0.81, 36)),
        (0.0633, 0.0612),
    ),
    "SV75": PaperRow(
        (2, 2),
        (2777, 2258, None),
        (154, 376, None),
        ((0.57, 13), (0.80, 17), None),
        (0.0985, 0.0993),
    ),
    "SV50": PaperRow(
        (2, 4),
        (2624, 2145, None),
        (67, 98, None),
        ((0.54, 19), (0.50, 16), None),
        (0.0995, 0.1015),
    ),
    "SV25": PaperRow(
        (2, None),
        (926, 746, None),
        (44, 50, None),
        ((0.33, 6), (0.71, 7), None),
        (0.1081, 0.1129),
    ),
    "SVE2E": PaperRow(
        (2, 2),
        (823, 615, None),
        (30, 30, None),
        ((0.42, 12), (1.00, 5), None),
        (0.1410, 0.1365),
    ),
    "SVE2EFT": PaperRow(
        (2, 2),
        (1591, 759, None),
        (177, 379, None),
        ((0.69, 16), (0.90, 21), None),
        (0.0769, 0.0801),
    ),
    "SVE2EPT": PaperRow(
        (2, 2),
        (260, 177, None),
        (26, 59, None),
        ((0.33, 3), (0.00, 5), None),
        (0.0966, 0.0946),
    ),
}


def closed_loop_figures(row: PaperRow) -> dict[str, Any]:
    """The paper's closed-loop figures by the names drivelog's scores use."""
    m = row.m_per_intervention
    left, right, stop = row.success
    return {
        "m_per_intervention": {"manoeuvres": m[0], "lane_following": m[1], "traffic_follow": m[2]},
        "success": {
            "left": left[0],
            "right": right[0],
            "stop_car": stop[0] if stop is not None else None,
        },
    }
