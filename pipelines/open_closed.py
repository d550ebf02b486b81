"""Open loop against closed loop: how well a run's open-loop error predicts how it drives.

The paper (after Codevilla et al. 2018) warns that open-loop metrics correlate weakly with
driving. Across every run of a study (variants, seeds, trend points, the constant predictor),
this ranks open-loop balanced MAE (both signals, in units of the training split's std: the
evaluation's `combined`) against closed-loop metres per intervention on the manoeuvre attempts
and against turn success (left and right together), and gives Spearman's rank correlation for
each with its two-sided p-value. A good open-loop metric ranks runs as driving does: a strongly
negative correlation with m/int (lower error, farther per intervention), likewise with turn
success. A run with no intervention counts its distance as its m/int (a lower bound), as the
report's other tables do.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from drivelog import atomic
from drivelog.dataset import BALANCE_RECORD
from drivelog.drive.scores import m_per_intervention_figure
from drivelog.records import read_json
from pipelines.config import BASELINE
from pipelines.figures import save_png

#: Fewer runs than this say nothing about a rank correlation.
MIN_RUNS = 3


def _turn_success(score: dict[str, Any]) -> float | None:
    left, right = score["success"]["left"], score["success"]["right"]
    n = left["n"] + right["n"]
    if n == 0:
        return None
    return float(((left["rate"] or 0) * left["n"] + (right["rate"] or 0) * right["n"]) / n)


def open_closed(open_loop: dict[str, Any], closed: dict[str, Any]) -> dict[str, Any]:
    """Per run its open-loop balanced MAE, m/int and turn success; and the rank correlations.
    `open_loop`: `drivelog evaluate`'s metrics per run name; `closed`: `drivelog drive`'s
    scores per run name (runs in only one of the two are left out)."""
    runs = {}
    for name in (n for n in open_loop if n in closed):
        runs[name] = {
            "balanced_mae": open_loop[name]["combined"]["balanced_mae"],
            "m_per_intervention": m_per_intervention_figure(closed[name]),
            "turn_success": _turn_success(closed[name]),
        }
    return _correlated(runs)


def across(studies: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One correlation over many plans' runs: `studies` holds each plan's `open_closed`
    result (its report's open_closed.json) by the plan's name; every run is named PLAN/RUN.
    The constant predictor is left out: it is the same policy in every plan, and its copies
    would rank as that many runs."""
    runs = {
        f"{plan}/{name}": run
        for plan, result in studies.items()
        for name, run in result["runs"].items()
        if name != BASELINE
    }
    return _correlated(runs)


def _correlated(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The runs, and the rank correlation of their balanced MAE with each closed-loop score."""
    correlations = {}
    for key in ("m_per_intervention", "turn_success"):
        pairs = [
            (r["balanced_mae"], r[key])
            for r in runs.values()
            if r["balanced_mae"] is not None and r[key] is not None
        ]
        correlations[key] = _spearman(pairs)
    return {"runs": runs, "spearman": correlations}


def _spearman(pairs: list[tuple[float, float]]) -> dict[str, Any]:
    if len(pairs) < MIN_RUNS:
        return {"rho": None, "p": None, "n": len(pairs)}
    x, y = (np.array(v, dtype=float) for v in zip(*pairs, strict=True))
    if np.ptp(x) == 0 or np.ptp(y) == 0:  # a constant has no ranks to correlate
        return {"rho": None, "p": None, "n": len(pairs)}
    rho, p = spearmanr(x, y)
    return {"rho": float(rho), "p": float(p), "n": len(pairs)}


def report(result: dict[str, Any], figure: str) -> list[str]:
    """The report's section: the two correlations, the runs, and the scatter plot."""
    lines = [
        "",
        "## Open loop against closed loop",
        "",
        "Across every driven run (variants, seeds, trend points, the constant predictor): "
        "Spearman's rank correlation of open-loop balanced MAE (both signals) with closed-loop "
        "m/int on manoeuvres and with turn success. The paper expects them to correlate weakly; "
        "a metric that ranks runs as driving does would be strongly negative.",
        "",
    ]
    labels = {"m_per_intervention": "m/int (manoeuvres)", "turn_success": "turn success"}
    for key, label in labels.items():
        s = result["spearman"][key]
        if s["rho"] is None:
            lines.append(f"- against {label}: cannot be computed ({s['n']} runs with both)")
        else:
            lines.append(
                f"- against {label}: rho = {s['rho']:+.2f} (p = {s['p']:.2g}, n = {s['n']})"
            )
    lines += ["", "| run | balanced MAE | m/int (manoeuvres) | turn success |", "|---|---|---|---|"]
    for name, r in result["runs"].items():
        cells = [
            "-" if r["balanced_mae"] is None else f"{r['balanced_mae']:.4f}",
            "-" if r["m_per_intervention"] is None else f"{r['m_per_intervention']:.0f}",
            "-" if r["turn_success"] is None else f"{100 * r['turn_success']:.0f} %",
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return [*lines, "", f"![open loop against closed loop]({figure})"]


def plot(result: dict[str, Any], path: Path) -> None:
    """Two scatter plots: balanced MAE against m/int, and against turn success."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {
        "m_per_intervention": "m per intervention (manoeuvres)",
        "turn_success": "turn success",
    }
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for ax, (key, label) in zip(axes, labels.items(), strict=True):
        for name, r in result["runs"].items():
            if r["balanced_mae"] is not None and r[key] is not None:
                ax.scatter(r["balanced_mae"], r[key], color="#4c72b0")
                ax.annotate(name, (r["balanced_mae"], r[key]), fontsize=7)
        s = result["spearman"][key]
        rho = "-" if s["rho"] is None else f"{s['rho']:+.2f}"
        ax.set_title(f"Spearman rho {rho} (n = {s['n']})")
        ax.set_xlabel("open-loop balanced MAE (both signals)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    save_png(fig, path)


def _test_balancing(out: Path) -> str:
    """How an experiment's synthetic test split is balanced (its bins and rule), which weighs
    its balanced MAE; "" where the plan named its own datasets (not known here)."""
    record = read_json(out / "data" / "test" / BALANCE_RECORD)
    if not isinstance(record, dict):
        return ""
    cfg = record.get("config", {})
    return ", ".join(f"{k} {cfg.get(k)}" for k in ("steering_bins", "speed_bins", "within"))


def main(argv: list[str] | None = None) -> int:
    """`python -m pipelines.open_closed OUT... --to PREFIX`: the correlation across the
    experiments in OUT (each `drivelog experiment`'s output folder, its plan named by the
    folder), written as PREFIX.json and PREFIX.png; docs/turns.md's across the turn study."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m pipelines.open_closed")
    parser.add_argument("outs", nargs="+", type=Path, help="drivelog experiment output folders")
    parser.add_argument("--to", type=Path, required=True, help="PREFIX of the .json and .png")
    args = parser.parse_args(argv)
    studies, balanced = {}, {}
    for out in args.outs:
        found = read_json(out / "open_closed.json")
        if not isinstance(found, dict) or "runs" not in found:
            print(f"{out}: no open_closed.json (not a driven drivelog experiment)", file=sys.stderr)
            return 1
        studies[out.name] = found
        balanced[out] = _test_balancing(out)
    if len(set(balanced.values())) > 1:  # balanced MAEs weighed otherwise: not one scale
        shown = "; ".join(f"{out}: {how}" for out, how in balanced.items())
        print(
            f"the test splits are balanced otherwise ({shown}): their balanced MAEs do not compare",
            file=sys.stderr,
        )
        return 1
    made, figure = args.to.with_suffix(".json"), args.to.with_suffix(".png")
    ours = made.is_file() and "spearman" in (read_json(made) or {})
    if (made.exists() or figure.exists()) and not ours:  # a file of someone else's
        print(
            f"{args.to}: {made.name} or {figure.name} is there and not this tool's; give "
            "another --to",
            file=sys.stderr,
        )
        return 1
    result = across(studies)
    atomic.write_json(made, result)
    plot(result, figure)
    for key, value in result["spearman"].items():
        print(f"{key}: rho {value['rho']}, p {value['p']}, n {value['n']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
