"""The reports' figures: one way to write a matplotlib figure as a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drivelog import atomic


def save_png(fig: Any, path: Path, dpi: int = 120) -> None:
    """Lay the figure out, write it atomically as PNG to `path`, and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)


def pyplot() -> Any:
    """matplotlib's pyplot, drawing to files only (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: Who drove, on the maps: the policy, or the safety driver after a takeover.
DRIVER_COLOURS = {"policy": "#2ca02c", "safety driver": "#d62728"}
#: One marker per intervention type (drivelog.sim.safety.INTERVENTIONS' order), as Fig. 5b.
TYPE_MARKERS = ("s", "o", "^", "v", "D", "X")
TYPE_COLOURS = ("#8c564b", "#1f77b4", "#9467bd", "#ff7f0e", "#e377c2", "#7f7f7f")


def attempt_map(
    route_xy: tuple[Any, Any],
    trace: dict[str, Any],
    interventions: list[tuple[float, float, int]],
    names: tuple[str, ...],
    title: str,
    path: Path,
    parked: list[tuple[float, float]] | None = None,
) -> None:
    """One closed-loop attempt seen from above: the route in grey, the car's path coloured by
    who drove, each intervention marked by its type (`interventions`: x, y, type code), and
    the parked cars (their rears' x, y) if there were any."""
    import numpy as np

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(*route_xy, color="#bbbbbb", linewidth=6, solid_capstyle="round", label="route")
    x, y = np.asarray(trace["x"]), np.asarray(trace["y"])
    engaged = np.asarray(trace["engaged"]) > 0.5
    for who, mask in (("policy", engaged), ("safety driver", ~engaged)):
        shown = np.where(mask, x, np.nan), np.where(mask, y, np.nan)  # gaps where the other drove
        if mask.any():
            ax.plot(*shown, color=DRIVER_COLOURS[who], linewidth=1.6, label=who)
    if parked:
        ax.scatter(
            *zip(*parked, strict=True), marker="s", color="#444444", s=18, label="parked car"
        )
    for code in sorted({kind for _, _, kind in interventions}):
        at = [(ix, iy) for ix, iy, kind in interventions if kind == code]
        name = names[code] if code < len(names) else f"type {code}"
        ax.scatter(
            *zip(*at, strict=True),
            marker=TYPE_MARKERS[code % len(TYPE_MARKERS)],
            color=TYPE_COLOURS[code % len(TYPE_COLOURS)],
            edgecolor="black",
            s=70,
            zorder=3,
            label=f"{name.replace('_', ' ')} ({len(at)})",
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    save_png(fig, path, dpi=90)


def drive_summary(results: dict[str, Any], names: tuple[str, ...], path: Path) -> None:
    """The closed loop per policy: metres per intervention with 95 % intervals (manoeuvres,
    lane following, traffic follow), and interventions by type, as the paper's Fig. 5b."""
    import numpy as np

    plt = pyplot()
    policies = list(results)
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    groups = ("manoeuvres", "lane_following", "traffic_follow")
    width = 0.8 / len(groups)
    for g, group in enumerate(groups):
        values = [results[p]["m_per_intervention"][group] for p in policies]
        at = np.arange(len(policies)) + (g - 1) * width
        for k, v in enumerate(values):
            if v["low"] is None:
                continue
            label = group.replace("_", " ") if k == 0 else "_nolegend_"
            if v["value"] is None:  # no intervention: only a lower bound, drawn as one
                left.bar(at[k], v["low"], width, color=f"C{g}", alpha=0.45, hatch="//", label=label)
                left.annotate("no int.", (at[k], v["low"]), ha="center", va="bottom", fontsize=7)
                continue
            left.bar(at[k], v["value"], width, color=f"C{g}", label=label)
            left.plot([at[k], at[k]], [v["low"], v["high"]], color="black", linewidth=1)
    left.set_xticks(range(len(policies)), policies, rotation=20)
    left.set_ylabel("metres per intervention (95 % interval)")
    left.legend(fontsize=8)
    bottom = np.zeros(len(policies))
    for code, name in enumerate(names):
        counts = np.array([results[p]["interventions"]["by_type"].get(name, 0) for p in policies])
        if counts.any():
            right.bar(
                policies,
                counts,
                bottom=bottom,
                color=TYPE_COLOURS[code],
                label=name.replace("_", " "),
            )
            bottom += counts
    right.set_ylabel("interventions")
    right.set_title("interventions by type")
    right.set_xticks(range(len(policies)), policies, rotation=20)
    if bottom.any():
        right.legend(fontsize=8)
    else:
        right.text(0.5, 0.5, "no interventions", ha="center", transform=right.transAxes)
    save_png(fig, path, dpi=90)
