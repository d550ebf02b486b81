"""An experiment's report: Table 1 (open and closed loop, beside the paper's as ratios to SV),
Table 2, the data-quantity trend (Fig. 5a) and which of the paper's findings the drives
reproduce, as Markdown and figures (docs/experiment.md)."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from drivelog import atomic
from drivelog.config import MODELS
from drivelog.drive.results import m_per_intervention_text, results_table
from drivelog.drive.scores import m_per_intervention_figure, success_rate
from drivelog.model import GROUPS, SIGNALS, DrivingPolicy, ModelConfig
from pipelines.config import BASELINE
from pipelines.dagger import plot as dagger_plot
from pipelines.dagger import report as dagger_report
from pipelines.experiment_plan import TREND, Drive, Plan, run_name
from pipelines.figures import save_png
from pipelines.open_closed import open_closed
from pipelines.open_closed import plot as plot_open_closed
from pipelines.open_closed import report as open_closed_report
from pipelines.paper import TABLE1 as PAPER
from pipelines.paper import closed_loop_figures


def parameter_table(channel_scale: float = 1.0) -> dict[str, dict[str, int]]:
    """Table 2: parameters per group for each model (all groups, as the paper counts them)."""
    return {
        kind.upper(): DrivingPolicy(
            ModelConfig(kind=kind, channel_scale=channel_scale)
        ).parameter_counts()
        for kind in MODELS
    }


def trend_table(
    metrics: dict[str, Any], closed: dict[str, Any] | None, plan: Plan
) -> dict[str, Any]:
    """Balanced MAE (and, driven, metres per intervention on the manoeuvre attempts) against
    data fraction: per fraction, the values over seeds, mean and std."""
    out: dict[str, Any] = {}
    for variant, fraction in TREND.items():
        if variant not in plan.variants:
            continue
        runs = [run_name(variant, s) for s in plan.trend.seeds]
        series = {signal: [metrics[r][signal]["balanced_mae"] for r in runs] for signal in SIGNALS}
        if closed is not None:
            figures = [m_per_intervention_figure(closed[r]) for r in runs]
            series["m_per_intervention"] = [f or 0.0 for f in figures]  # None: drove nowhere
        row: dict[str, Any] = {"fraction": fraction}
        for name, values in series.items():
            row[name] = {
                "values": values,
                "mean": float(np.mean(values)),
                "std": float(np.std(values)),
            }
        out[variant] = row
    return out


def plot_trend(trend: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(trend.values(), key=lambda r: r["fraction"])
    panels = [(s, f"{s} balanced MAE") for s in SIGNALS]
    if "m_per_intervention" in rows[0]:
        panels.append(("m_per_intervention", "m per intervention (closed loop)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.5))
    x = [100 * r["fraction"] for r in rows]
    for ax, (name, label) in zip(axes, panels, strict=True):
        mean = np.array([r[name]["mean"] for r in rows])
        std = np.array([r[name]["std"] for r in rows])
        ax.errorbar(x, mean, yerr=std, marker="o", capsize=4)
        ax.set_xlabel("training data used (%)")
        ax.set_ylabel(label)
        ax.set_title("mean and s.d. over seeds")
        ax.grid(alpha=0.3)
    save_png(fig, path)


def _open_loop_table(table1: dict[str, Any]) -> list[str]:
    """Table 1's open-loop figures per model and subset (all, each command, lane following)."""

    def cell(m: dict[str, Any], signal: str) -> str:
        return " | ".join(_number(m[signal][kind]) for kind in ("mae", "balanced_mae"))

    lines = [
        "## Table 1: open loop on the test split",
        "",
        "| model | subset | frames | speed MAE | speed balanced MAE | steering MAE | "
        "steering balanced MAE |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in table1.items():
        subsets = {"all": m, **m["commands"], "lane following": m["lane_following"]}
        for subset, values in subsets.items():
            lines.append(
                f"| {name} | {subset} | {values['frames']} | {cell(values, 'speed')} | "
                f"{cell(values, 'steering')} |"
            )
    return lines


def report(
    plan: Plan,
    plan_path: Path,
    table1: dict[str, Any],
    table2: dict[str, dict[str, int]],
    trend: dict[str, Any],
    closed: dict[str, Any] | None,
    pooled: dict[str, list[dict[str, Any]]] | None = None,
) -> str:
    """The report's Markdown: the plan's budget, Tables 1 and 2, the trend, SV against SVE2E
    and, driven, the closed loop beside the paper (`pooled`: each variant's scores over
    [table1]'s seeds, which the success-rate findings pool)."""
    t, seeds, table1_seeds = plan.training, plan.trend.seeds, plan.table1_seeds
    lines = [
        f"# Experiment report: {plan_path.name}",
        "",
        f"Training: {t.steps} steps, batch {t.batch_size}, channel scale {t.channel_scale:g}; "
        f"perception pretrained for {t.pretrain_steps} steps; SVE2EFT fine-tuned for "
        f"{t.fine_tune_steps} steps. Table 1 uses seed {table1_seeds[0]}"
        + (
            f" (the variants outside the trend are trained with seeds {_listed(table1_seeds)})"
            if len(table1_seeds) > 1
            else ""
        )
        + f"; the trend all seeds ({_listed(seeds)}).",
        "",
        *_open_loop_table(table1),
    ]
    lines += _open_loop_beside_paper(table1)
    lines += [
        "",
        "## Table 2: parameters per group",
        "",
        "| model | perception | sensor fusion | control | total |",
        "|---|---|---|---|---|",
    ]
    for model, counts in table2.items():
        cells = " | ".join(f"{counts[g]:,}" for g in (*GROUPS, "total"))
        lines.append(f"| {model} | {cells} |")
    lines += ["", "## Data quantity (Fig. 5a, open loop)", "", "![trend](trend.png)", ""]
    lines += ["| data | speed balanced MAE | steering balanced MAE |", "|---|---|---|"]
    for row in sorted(trend.values(), key=lambda r: -r["fraction"]):
        cells = " | ".join(f"{row[s]['mean']:.4f} ± {row[s]['std']:.4f}" for s in SIGNALS)
        lines.append(f"| {100 * row['fraction']:.0f} % | {cells} |")
    if "SV" in table1 and "SVE2E" in table1:
        sv, e2e = (table1[n]["steering"]["balanced_mae"] for n in ("SV", "SVE2E"))
        verdict = "beats" if sv < e2e else "does not beat"
        lines += [
            "",
            "## SV against SVE2E",
            "",
            f"SV (pretrained, frozen perception) {verdict} SVE2E (random initialisation, end "
            f"to end) on steering balanced MAE: {sv:.4f} against {e2e:.4f} "
            f"({100 * (e2e - sv) / e2e:+.1f} % of SVE2E's).",
        ]
    if closed is not None:
        assert plan.drive is not None
        lines += _closed_loop_report(plan.drive, closed, trend, pooled or {})
    return "\n".join(lines) + "\n"


def _listed(seeds: tuple[int, ...]) -> str:
    return ", ".join(map(str, seeds))


def _open_loop_beside_paper(table1: dict[str, Any]) -> list[str]:
    """Table 1's open-loop columns as the paper gives them (one MAE, one balanced MAE per
    model), each variant's ratio to SV beside the paper's."""
    scale = ", ".join(f"{s} {v:.4g}" for s, v in next(iter(table1.values()))["scale"].items())
    lines = [
        "",
        "## Table 1 in the paper's form: open loop",
        "",
        "One MAE and one balanced MAE per model: speed and steering each in units of the "
        f"training split's weighted standard deviation ({scale}), averaged. The paper states "
        "no normalisation, so its absolute figures and ours are not on one scale; the ratios "
        "to SV are.",
        "",
        "| model | MAE | Bal-MAE | the paper's MAE | the paper's Bal-MAE | MAE / SV's: ours, "
        "the paper's | Bal-MAE / SV's: ours, the paper's |",
        "|---|---|---|---|---|---|---|",
    ]
    sv = table1.get("SV", {}).get("combined")
    for name, metrics in table1.items():
        ours = metrics["combined"]
        paper = PAPER[name].open_loop if name in PAPER else None
        cells = [_number(ours["mae"]), _number(ours["balanced_mae"])]
        cells += [_number(paper[0]), _number(paper[1])] if paper else ["-", "-"]
        for k, kind in enumerate(("mae", "balanced_mae")):
            mine = _number(ours[kind] / sv[kind], 2) if sv and ours[kind] and sv[kind] else "-"
            theirs = _number(paper[k] / PAPER["SV"].open_loop[k], 2) if paper else "-"
            cells.append(f"{mine}, {theirs}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _number(value: float | None, digits: int = 4) -> str:
    return f"{value:.{digits}f}" if value is not None else "-"


def _closed_loop_report(
    drive: Drive,
    closed: dict[str, Any],
    trend: dict[str, Any],
    pooled: dict[str, list[dict[str, Any]]],
    second: bool = False,
) -> list[str]:
    """Table 1's closed-loop columns, Fig. 5a and 5b closed loop, the paper's figures beside
    ours as ratios to SV, and which of its findings these drives reproduce; `second`: of the
    drives in the second held-out town, each heading saying so."""
    town = drive.second_town if second else drive.town
    where = f", town {town}" if second else ""
    place = "the second held-out town" if second else "the test town"
    lines = [
        "",
        f"## Table 1: closed loop in {place} (town {town})",
        "",
        f"Every run driven by `drivelog drive` (docs/drive.md): {drive.attempts} attempt(s) of "
        "each route direction, routes A and B; "
        + (f"{', '.join(drive.traffic)} also behind the pace car. " if drive.traffic else "")
        + "Rates with their 95 % intervals. The last table is Fig. 5b, interventions by type.",
        "",
        results_table(closed).rstrip("\n"),
    ]
    if trend and "m_per_intervention" in next(iter(trend.values())):
        lines += ["", f"## Data quantity (Fig. 5a, closed loop){where}", ""]
        lines += ["| data | m per intervention (manoeuvres) | per seed |", "|---|---|---|"]
        for row in sorted(trend.values(), key=lambda r: -r["fraction"]):
            m = row["m_per_intervention"]
            seeds = ", ".join(f"{v:.0f}" for v in m["values"])
            lines.append(
                f"| {100 * row['fraction']:.0f} % | {m['mean']:.0f} ± {m['std']:.0f} | {seeds} |"
            )
    if "SV" in closed:
        lines += _beside_paper(closed, where)
    lines += ["", f"## The paper's findings, closed loop{where}", ""]
    if any(len(scores) > 1 for scores in pooled.values()):
        lines += [
            "The success rates (turns, turns without disobeyed navigation, stops behind the "
            "car) pool the outcomes of every seed a variant was trained with, each seed's "
            "figure after it; m/int is Table 1's run's.",
            "",
        ]
    lines += [f"- {finding}" for finding in findings(closed, trend, pooled)]
    return lines


_RATIOS = (
    ("m/int: manoeuvres", "m_per_intervention", "manoeuvres"),
    ("m/int: LF only", "m_per_intervention", "lane_following"),
    ("m/int: traffic follow", "m_per_intervention", "traffic_follow"),
    ("turn left", "success", "left"),
    ("turn right", "success", "right"),
    ("stop: car", "success", "stop_car"),
)


def _figure(score: dict[str, Any], group: str, key: str) -> float | None:
    """One closed-loop figure of drivelog's scores as the paper prints it (m/int, with no
    intervention the distance itself, or a rate)."""
    if group == "success":
        rate: float | None = score["success"][key]["rate"]
        return rate
    return m_per_intervention_figure(score, key)


def _beside_paper(closed: dict[str, Any], where: str = "") -> list[str]:
    def ratio(value: float | None, sv: float | None) -> str:
        return "-" if value is None or not sv else f"{value / sv:.2f}"

    lines = [
        "",
        f"## Beside the paper: ratios to SV{where}",
        "",
        "Each cell is the variant's figure over SV's, ours / the paper's (its Table 1). "
        "A run with no intervention counts its distance as its m/int (a lower bound).",
        "",
        "| model | " + " | ".join(label for label, _, _ in _RATIOS) + " |",
        "|---|" + "---|" * len(_RATIOS),
    ]
    paper_sv = closed_loop_figures(PAPER["SV"])
    for name in (n for n in PAPER if n in closed):
        paper = closed_loop_figures(PAPER[name])
        cells = []
        for _, group, key in _RATIOS:
            ours = ratio(_figure(closed[name], group, key), _figure(closed["SV"], group, key))
            theirs = ratio(paper[group][key], paper_sv[group][key])
            cells.append(f"{ours} / {theirs}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def interval_verdict(
    better: dict[str, Any], worse: dict[str, Any], missing: str = "a policy drove no distance"
) -> str:
    """Whether `better`'s figure (m/int, or a success rate) is above `worse`'s: by the 95 %
    intervals, by the point figures only, or not. `missing` says why a figure can be absent."""
    low, high = better["low"], worse["high"]
    if low is None or worse["low"] is None:
        return f"cannot be judged ({missing})"
    if better["value"] is None and worse["value"] is None:
        return "cannot be judged (neither had an intervention)"
    if high is not None and low > high:
        return "reproduced (the 95 % intervals do not overlap)"
    point = better["value"] if better["value"] is not None else np.inf
    other = worse["value"] if worse["value"] is not None else np.inf
    if point > other:
        return "same direction, within noise (the 95 % intervals overlap)"
    return "not reproduced"


def findings(
    closed: dict[str, Any],
    trend: dict[str, Any],
    pooled: dict[str, list[dict[str, Any]]] | None = None,
) -> list[str]:
    """The paper's closed-loop findings that the plan's variants can test, each judged: SV
    against SVE2E, the data trend, MV's turns and its disobeyed navigation against SV's, MVF's
    stops behind the pace car against SV's. The success rates pool the outcomes of `pooled`'s
    scores of a variant (its seeds'), where given, else read `closed`'s (Table 1's run)."""

    def rate(name: str, outcomes_of: Callable[[dict[str, Any]], list[bool]]) -> dict[str, Any]:
        return _pooled((pooled or {}).get(name) or [closed[name]], outcomes_of)

    out = []
    if "SV" in closed and "SVE2E" in closed:
        sv, e2e = (closed[n]["m_per_intervention"]["manoeuvres"] for n in ("SV", "SVE2E"))
        out.append(
            "SV ahead of SVE2E (paper: 222 against 30 m/int on manoeuvres): "
            + interval_verdict(sv, e2e)
            + f"; here {_m(sv)} against {_m(e2e)}."
        )
    if trend and "m_per_intervention" in next(iter(trend.values())):
        out.append(_trend_finding(trend))
    if "SV" in closed and "MV" in closed:
        turns = {n: rate(n, _turn_outcomes) for n in ("SV", "MV")}
        out.append(
            "MV takes turns better than SV (paper: SV drives past narrow side roads and cuts "
            "the kerb, MV does not; its success rates, left 70 % and right 86 %, are about "
            "SV's 74 % and 87 %), as the success rate of left and right turns together: "
            + interval_verdict(turns["MV"], turns["SV"], "a policy reached no turn")
            + f"; here MV {_percent(turns['MV'])} against SV {_percent(turns['SV'])}."
        )
    if (
        "SV" in closed
        and "MV" in closed
        and all("interventions" in closed[n] for n in ("SV", "MV"))
    ):
        obeyed = {n: rate(n, _obeyed_outcomes) for n in ("SV", "MV")}
        out.append(
            "MV fails fewer turns than SV through fewer disobeyed navigation interventions "
            "(paper, Fig. 5b), as the share of the turns reached that gave none: "
            + interval_verdict(obeyed["MV"], obeyed["SV"], "a policy reached no turn")
            + f"; here MV {_percent(obeyed['MV'])} against SV {_percent(obeyed['SV'])}."
        )
    if "SV" in closed and "MVF" in closed:
        stops = {n: rate(n, _outcomes_of("stop_car")) for n in ("SV", "MVF")}
        out.append(
            "MVF stops behind the pace car more often than SV (paper: 81 % against 65 %): "
            + interval_verdict(stops["MVF"], stops["SV"], "a policy met no stop behind the car")
            + f"; here MVF {_percent(stops['MVF'])} against SV {_percent(stops['SV'])}."
        )
    return out or ["none: the plan lacks the variants that the paper's findings compare"]


def _trend_finding(trend: dict[str, Any]) -> str:
    """The data-quantity finding, judged on the trend's closed-loop means and their s.d."""
    rows = sorted(trend.values(), key=lambda r: r["fraction"])
    means = [r["m_per_intervention"]["mean"] for r in rows]
    spread = rows[0]["m_per_intervention"]["std"] + rows[-1]["m_per_intervention"]["std"]
    rising = all(b >= a for a, b in itertools.pairwise(means))
    if means[-1] - means[0] > spread and rising:
        verdict = "reproduced (rising at every step, the ends apart by more than their s.d.)"
    elif means[-1] > means[0]:
        verdict = (
            "same direction, within noise (more data drives farther, but not at every "
            "step or not beyond the s.d.)"
        )
    else:
        verdict = "not reproduced"
    shown = ", ".join(
        f"{100 * r['fraction']:.0f} %: {m:.0f}" for r, m in zip(rows, means, strict=True)
    )
    return f"More data drives farther (paper: 44, 67, 154, 222 m/int): {verdict}; here {shown}."


def _judged(outcomes: list[bool]) -> dict[str, Any]:
    """The outcomes' success rate with its Wilson interval, as a figure interval_verdict reads."""
    rate = success_rate(outcomes)
    return {**rate, "value": rate["rate"]}


def _pooled(
    scores: list[dict[str, Any]], outcomes_of: Callable[[dict[str, Any]], list[bool]]
) -> dict[str, Any]:
    """The success rate of the scores' outcomes together, with its Wilson interval, as a
    figure to judge; with more than one score, each one's rate too (`by_seed`)."""
    each = [outcomes_of(score) for score in scores]
    judged = _judged([outcome for outcomes in each for outcome in outcomes])
    if len(scores) > 1:
        judged["by_seed"] = [success_rate(outcomes)["rate"] for outcomes in each]
    return judged


def _outcomes(success: dict[str, Any]) -> list[bool]:
    """The outcomes that a success rate of drivelog's scores (rate and n) counts."""
    rate, n = success["rate"], success["n"]
    done = round(rate * n) if n and rate is not None else 0
    return [True] * done + [False] * (n - done)


def _turn_outcomes(score: dict[str, Any]) -> list[bool]:
    """The outcomes of the left and right turns together."""
    return _outcomes(score["success"]["left"]) + _outcomes(score["success"]["right"])


def _outcomes_of(kind: str) -> Callable[[dict[str, Any]], list[bool]]:
    """The outcomes of one success rate of a score ("left", "right", "stop_car")."""
    return lambda score: _outcomes(score["success"][kind])


def _obeyed_outcomes(score: dict[str, Any]) -> list[bool]:
    """For each turn reached (left and right), whether no disobeyed-navigation intervention
    was called at it."""
    n = sum(score["success"][side]["n"] for side in ("left", "right"))
    by_command = score["interventions"]["by_command"]
    disobeyed = sum(by_command[side]["disobeyed_navigation"] for side in ("left", "right"))
    return [False] * min(disobeyed, n) + [True] * max(n - disobeyed, 0)


def _percent(value: dict[str, Any]) -> str:
    if value["value"] is None:
        return "- (no turn)"
    seeds = value.get("by_seed")
    by_seed = (
        "; by seed " + ", ".join("-" if r is None else f"{100 * r:.0f} %" for r in seeds)
        if seeds
        else ""
    )
    return (
        f"{100 * value['value']:.0f} % [{100 * value['low']:.0f}, {100 * value['high']:.0f}] "
        f"(n={value['n']}{by_seed})"
    )


def _m(value: dict[str, Any]) -> str:
    return m_per_intervention_text(value, " m")


def flow_report(scores: dict[str, Any]) -> list[str]:
    return [
        "",
        "## MVF's flow model",
        "",
        f"End-point error against the test drive's true flow, over {scores['pairs']} frame "
        f"pairs (docs/flow.md): learned {scores['learned']:.2f} px, DIS "
        f"{scores['dis']:.2f} px, zero flow {scores['zero']:.2f} px.",
    ]


def _table1_runs(plan: Plan, scores: dict[str, Any]) -> dict[str, Any]:
    """Table 1's row of each variant (the run of [table1]'s first seed), and the constant's."""
    rows = {v: scores[run_name(v, plan.table1_seeds[0])] for v in plan.variants}
    return rows | {"constant": scores[BASELINE]}


def _seeds_of(plan: Plan, scores: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """Each variant's scores over [table1]'s seeds, which the success-rate findings pool."""
    return {v: [scores[run_name(v, s)] for s in plan.table1_seeds] for v in plan.variants}


def _towns_side_by_side(plan: Plan, towns: list[dict[str, Any]]) -> list[str]:
    """The closed-loop figures that the findings read, per variant in each town: turns and
    stops behind the car pooled over [table1]'s seeds, m/int on manoeuvres Table 1's run's."""
    assert plan.drive is not None
    first, second = (_seeds_of(plan, scores) for scores in towns)
    lines = [
        "",
        f"## The two held-out towns side by side (town {plan.drive.town} / town "
        f"{plan.drive.second_town})",
        "",
        "| model | turn left | turn right | stop: car | m/int: manoeuvres |",
        "|---|---|---|---|---|",
    ]
    for name in plan.variants:
        cells = []
        for side in ("left", "right", "stop_car"):
            rates = [_pooled(runs, _outcomes_of(side)) for runs in (first[name], second[name])]
            cells.append(" / ".join("-" if r["value"] is None else _percent(r) for r in rates))
        cells.append(
            " / ".join(
                m_per_intervention_text(runs[0]["m_per_intervention"]["manoeuvres"])
                for runs in (first[name], second[name])
            )
        )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _second_town(
    plan: Plan, out: Path, runs: dict[str, Any], towns: list[dict[str, Any]]
) -> dict[str, Any]:
    """The second held-out town's scores and trend, written to OUT/second_town.json, and
    (`lines`) its report: the two towns side by side, then its own closed-loop sections."""
    assert plan.drive is not None
    second = towns[1]
    trend = trend_table(runs, second, plan)
    atomic.write_json(
        out / "second_town.json", {"town": plan.drive.second_town, "scores": second, "trend": trend}
    )
    lines = _towns_side_by_side(plan, towns)
    lines += _closed_loop_report(
        plan.drive, _table1_runs(plan, second), trend, _seeds_of(plan, second), second=True
    )
    return {"scores": second, "trend": trend, "lines": lines}


def write_report(
    plan: Plan,
    plan_path: Path,
    out: Path,
    metrics: dict[str, Any],
    towns: list[dict[str, Any]],
    dagger: dict[str, Any] | None,
    flow: dict[str, Any] | None,
) -> dict[str, Any]:
    """Table 1, Table 2, the trend, the DAgger rounds, the flow model's errors and open loop
    against closed loop into OUT (JSON, figures, report.md); return what run_experiment does.
    `metrics` holds every run's scores by name, and the constant predictor's; `towns`, driven,
    the same of the closed loop in [drive]'s town and, where the plan has one, its second."""
    table1 = _table1_runs(plan, metrics)
    closed = towns[0] if towns else None
    closed_table = _table1_runs(plan, closed) if closed is not None else None
    for v, score in (closed_table or {}).items():
        table1[v] = {**table1[v], "closed_loop": score}
    table2 = parameter_table(plan.training.channel_scale)
    runs = {name: m for name, m in metrics.items() if name != BASELINE}
    trend = trend_table(runs, closed, plan)
    atomic.write_json(out / "table1.json", table1)
    atomic.write_json(
        out / "table2.json", {"channel_scale": plan.training.channel_scale, "models": table2}
    )
    atomic.write_json(out / "trend.json", trend)
    if trend:
        plot_trend(trend, out / "trend.png")
    pooled = _seeds_of(plan, closed) if closed is not None else None
    text = report(plan, plan_path, table1, table2, trend, closed_table, pooled)
    second = _second_town(plan, out, runs, towns) if len(towns) > 1 else None
    if second is not None:
        text += "\n".join(second.pop("lines")) + "\n"
    if dagger is not None:
        atomic.write_json(out / "dagger.json", dagger)
        dagger_plot(dagger, out / "dagger.png")
        text += "\n".join(dagger_report(dagger)) + "\n"
    if flow is not None:
        text += "\n".join(flow_report(flow)) + "\n"
    if closed is not None:
        against = open_closed(metrics, closed)
        atomic.write_json(out / "open_closed.json", against)
        plot_open_closed(against, out / "open_closed.png")
        text += "\n".join(open_closed_report(against, "open_closed.png")) + "\n"
    atomic.write_text(out / "report.md", text)
    result = {"table1": table1, "table2": table2, "trend": trend, "runs": runs}
    if flow is not None:
        result["flow"] = flow
    if second is not None:
        result["second_town"] = second
    return result | ({"dagger": dagger} if dagger is not None else {})
