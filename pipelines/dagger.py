"""DAgger rounds, a plan's `[dagger]` table: drive, take over, learn from the takeovers, drive
again (docs/dagger.md).

Round 0 is the plan's SV run (its first seed). Round r drives round r-1's policy closed loop in
each training town (`drivelog drive --logs`, never the held-out town), ingests, annotates and
balances each town's logs into a dataset, exports the plan's training datasets with every
round's drive datasets so far (DAgger's aggregate: each drive once), the frames the policy
drove relabelled by the expert or left out, and trains round r on them: from round r-1's
weights (`continue`) or from the pretrained encoder alone (`scratch`). Every round's policy is
driven in the held-out town as the plan's runs are, and scored by `drivelog drive`'s own code.
Beside each round its control (`control`): the expert drives the round's very attempts for as
long as the policy drove each, and those drives are aggregated and trained as the round's are,
so that a round and its control differ in whose states the data holds, not in its amount.
A finished stage of a round is never done again: an interrupted plan goes on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from drivelog.config import (
    DRIVE_ATTEMPTS,
    TAKEOVER_WEIGHT,
    TAKEOVER_WINDOW,
    ClosedLoopConfig,
    ExportConfig,
    Relabel,
    TrainConfig,
)
from drivelog.drive.results import ATTEMPTS, PROFILE, m_per_intervention_text
from drivelog.drive.results import RECORD as DRIVE_RECORD
from drivelog.errors import DrivelogError
from drivelog.model import ModelConfig
from drivelog.records import read_json
from drivelog.settings import COUNT, SEED, Range, number
from drivelog.shards import read_manifest
from drivelog.sim.safety import INTERVENTIONS
from pipelines.chain import Chain
from pipelines.config import EXPERT
from pipelines.figures import save_png

FOLDER = "dagger"
#: Round r's m/int on the held-out town against round 0's that the issue asks of two rounds.
BAR = 1.5


@dataclass(frozen=True)
class Dagger:
    """[dagger]: rounds of learning from interventions (docs/dagger.md)."""

    rounds: int = number(2, Range(1, 100))
    # Where rounds drive; default: [data.synth]'s training towns.
    towns: tuple[int, ...] = number((), SEED)
    attempts: int = number(1, DRIVE_ATTEMPTS)  # drives of each route direction, per town and round
    relabel: Relabel = "expert"  # the frames the policy drove: "expert" labels, or left out
    retrain: Literal["continue", "scratch"] = "continue"
    steps: int = number(0, Range(0, COUNT.high))  # per round; 0: [training] steps
    takeover_weight: float = number(ExportConfig().takeover_weight, TAKEOVER_WEIGHT)
    takeover_window_s: float = number(ExportConfig().takeover_window_s, TAKEOVER_WINDOW)
    # Beside every round, its expert-only control: the expert drives each of the round's
    # attempts for as long as the policy did, and is aggregated and trained as the round is.
    control: bool = True


@dataclass(frozen=True)
class Inputs:
    """What the rounds build on: the plan's datasets, encoder and round 0."""

    train: list[Path]
    test: list[Path]
    shards: Path  # round 0's: the plan's
    perception: Path
    first: Path  # round 0: the plan's SV run
    training: TrainConfig  # how each round trains (SV's, at the round's steps)
    heldout: ClosedLoopConfig  # where every round is scored
    turn_share: float  # of the training drives' routes: the rounds' routes turn as theirs


def run_dagger(
    spec: Dagger, towns: tuple[int, ...], inputs: Inputs, out: Path, chain: Chain
) -> dict[str, Any]:
    """Run the rounds (and their controls) into OUT/dagger; return each round's run, data and
    held-out scores, each control's beside them, and the verdicts."""
    root = out / FOLDER
    runs, drives, rounds = [inputs.first], [], [_round(0, inputs.shards, inputs.train)]
    controls, expert, checks = [inputs.first], [], [dict(rounds[0])]  # round 0 starts both
    for r in range(1, spec.rounds + 1):
        folder = root / f"round-{r}"
        drives += _drive_towns(spec, towns, runs[-1], folder, inputs.turn_share, chain)
        runs.append(
            _train(spec, inputs, [*inputs.train, *drives], folder, f"round-{r}", runs[-1], chain)
        )
        chain.echo(f"dagger: trained round {r} on {len(drives)} drive datasets")
        rounds.append(_round(r, folder / "shards", [*inputs.train, *drives]))
        if not spec.control:
            continue
        mirror = root / f"control-{r}"
        expert += _expert_towns(spec, towns, runs[-2], folder, mirror, inputs.turn_share, chain)
        controls.append(
            _train(
                spec, inputs, [*inputs.train, *expert], mirror, f"control-{r}", controls[-1], chain
            )
        )
        chain.echo(f"dagger: trained control {r} on {len(expert)} expert drive datasets")
        checks.append(_round(r, mirror / "shards", [*inputs.train, *expert]))
    scores = chain.drives(
        [str(run) for run in [*runs, *controls[1:]]], root / "heldout", inputs.heldout
    )
    for row, run in [*zip(rounds, runs, strict=True), *zip(checks, controls, strict=True)]:
        row["run"], row["closed_loop"] = str(run), scores[run.name]
    return {
        "config": _config(spec, towns),
        "rounds": rounds,
        "controls": checks if spec.control else [],
        "verdict": verdict(rounds),
        "control_verdict": control_verdict(rounds, checks) if spec.control else None,
    }


def _train(
    spec: Dagger,
    inputs: Inputs,
    datasets: list[Path],
    folder: Path,
    name: str,
    last: Path,
    chain: Chain,
) -> Path:
    """Export `datasets` (the aggregate) to FOLDER/shards with the round's relabelling and
    takeover weights, cache their features and train run `name` on them from `last` (or from
    the pretrained encoder alone: retrain scratch)."""
    shards = folder / "shards"
    cfg = ExportConfig(
        relabel=spec.relabel,
        takeover_weight=spec.takeover_weight,
        takeover_window_s=spec.takeover_window_s,
    )
    chain.shards(datasets, shards, inputs.test, cfg)
    cameras = list(ModelConfig(kind=inputs.training.model).cameras)
    chain.features(shards, inputs.perception, inputs.training.channel_scale, cameras)
    go_on = spec.retrain == "continue"
    return chain.run(
        shards,
        folder.parent / "runs" / name,
        inputs.training,
        perception=None if go_on else inputs.perception,
        init_run=last if go_on else None,
    )


def _drive_towns(
    spec: Dagger, towns: tuple[int, ...], run: Path, folder: Path, turn_share: float, chain: Chain
) -> list[Path]:
    """Drive `run` in each training town with logs, its routes turning as the training drives'
    do, and make each town's drives a dataset."""
    datasets = []
    for town in towns:
        drives, dataset = folder / f"drives-town-{town}", folder / f"data-town-{town}"
        datasets.append(dataset)
        cfg = ClosedLoopConfig(town=town, attempts=spec.attempts, turn_share=turn_share)
        chain.drives([str(run)], drives, cfg, logs=True)
        logs = drives / ATTEMPTS / run.name
        chain.dataset(sorted(logs.glob("*.mcap")), logs / PROFILE, dataset)
    return datasets


def _expert_towns(
    spec: Dagger,
    towns: tuple[int, ...],
    run: Path,
    folder: Path,
    mirror: Path,
    turn_share: float,
    chain: Chain,
) -> list[Path]:
    """The control of the round in FOLDER, whose policy `run` drove: the expert drives each of
    its attempts in each town, logged for as long as `run` drove it (so the same frames, but
    of the expert's states), and each town's drives a dataset in MIRROR."""
    datasets = []
    for town in towns:
        drives, dataset = mirror / f"drives-town-{town}", mirror / f"data-town-{town}"
        datasets.append(dataset)
        driven = folder / f"drives-town-{town}"
        seconds = _seconds_driven(driven / ATTEMPTS / run.name)
        # The expert has no image size of its own: its cameras log at the policy's.
        (policy,) = read_json(driven / DRIVE_RECORD)["policies"]
        cfg = ClosedLoopConfig(
            town=town,
            attempts=spec.attempts,
            turn_share=turn_share,
            camera_size=tuple(policy["size"]),
        )
        chain.drives([EXPERT], drives, cfg, logs=True, log_seconds=seconds)
        logs = drives / ATTEMPTS / EXPERT
        chain.dataset(sorted(logs.glob("*.mcap")), logs / PROFILE, dataset)
    return datasets


def _seconds_driven(attempts: Path) -> dict[str, float]:
    """How long each attempt in ATTEMPTS (a policy's records) took, by its label.

    Raises:
        DrivelogError: records from before an attempt kept its time.
    """
    seconds = {}
    for path in sorted(attempts.glob("*.json")):
        result = read_json(path)["result"]
        if "seconds" not in result:
            raise DrivelogError(
                f"{path}: an attempt driven before attempts kept their time; its control cannot "
                "be matched to it: give another --out"
            )
        seconds[path.stem] = float(result["seconds"])
    return seconds


def _round(r: int, shards: Path, datasets: list[Path]) -> dict[str, Any]:
    """What round r trained on: its shards, their datasets, rows per split, and the frames the
    policy drove."""
    manifest = read_manifest(shards)
    return {
        "round": r,
        "shards": str(shards),
        "datasets": [str(d) for d in datasets],
        "rows": {split: info.rows for split, info in manifest.splits.items()},
        # None: shards exported before export counted them
        "policy_frames": manifest.data.get("policy_frames", {}).get("train_and_val"),
    }


def _config(spec: Dagger, towns: tuple[int, ...]) -> dict[str, Any]:
    return {**asdict(spec), "towns": list(towns)}


def _m_per_intervention(row: dict[str, Any]) -> dict[str, Any]:
    return dict(row["closed_loop"]["m_per_intervention"]["manoeuvres"])


def verdict(table: list[dict[str, Any]]) -> str:
    """Whether the last round drives at least BAR times round 0's metres per intervention on
    the held-out town, said with both figures and their intervals."""
    first, last = (_m_per_intervention(table[k]) for k in (0, -1))
    shown = (
        f"round {table[-1]['round']} {m_per_intervention_text(last, ' m')} against round 0 "
        f"{m_per_intervention_text(first, ' m')}"
    )
    if first["low"] is None or last["low"] is None:
        return f"cannot be judged (a round drove no distance): {shown}"
    if first["value"] is None:
        return f"cannot be judged (round 0 had no intervention): {shown}"
    reached = last["value"] if last["value"] is not None else last["low"]
    ratio = reached / first["value"]
    met = "met" if ratio >= BAR else "not met"
    bound = " (a lower bound: no intervention)" if last["value"] is None else ""
    return f"{ratio:.2f}x round 0{bound}, the bar of {BAR:g}x {met}: {shown}"


def control_verdict(rounds: list[dict[str, Any]], controls: list[dict[str, Any]]) -> str:
    """The last round against its expert-only control (the same rows, of the expert's states,
    and the same steps): whose m/int is the higher, and whether the 95 % intervals lie apart."""
    mine, theirs = (_m_per_intervention(rows[-1]) for rows in (rounds, controls))
    shown = (
        f"round {rounds[-1]['round']} {m_per_intervention_text(mine, ' m')} against its control "
        f"{m_per_intervention_text(theirs, ' m')}"
    )
    if mine["low"] is None or theirs["low"] is None:
        return f"cannot be judged (one of them drove no distance): {shown}"
    if mine["high"] is not None and mine["high"] < theirs["low"]:
        return f"the expert's own driving helped more, beyond noise: {shown}"
    if theirs["high"] is not None and theirs["high"] < mine["low"]:
        return f"the states the policy drove into helped, beyond as much expert data: {shown}"
    return f"not told apart at these intervals (they overlap): {shown}"


def _taken(side: dict[str, Any]) -> str:
    """Turns taken of those reached: k/n."""
    return f"{round((side['rate'] or 0) * side['n'])}/{side['n']}"


def report(dagger: dict[str, Any]) -> list[str]:
    """The report's DAgger section: m/int per round with its interval, and interventions by
    type per round."""
    cfg = dagger["config"]
    lines = [
        "",
        "## Learning from interventions (DAgger)",
        "",
        f"{len(dagger['rounds']) - 1} round(s): each drives the last round's policy in towns "
        f"{', '.join(map(str, cfg['towns']))} ({cfg['attempts']} attempt(s) of each route "
        f"direction), relabels the frames it drove with `{cfg['relabel']}`, aggregates with all "
        f"earlier data and trains ({cfg['retrain']}). Every round is scored in the held-out "
        "town without the pace car (docs/dagger.md). ![dagger](dagger.png)",
        "",
        "| round | m/int: manoeuvres | distance (m) | turns left | turns right | training rows "
        "| frames the policy drove | " + " | ".join(INTERVENTIONS) + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(INTERVENTIONS),
    ]
    controls = dagger.get("controls", [])[1:]  # the first is round 0 itself
    for label, row in [
        *((str(row["round"]), row) for row in dagger["rounds"]),
        *((f"control {row['round']}", row) for row in controls),
    ]:
        s = row["closed_loop"]
        rows, policy = row["rows"]["train"], (row["policy_frames"] or {}).get("policy", "-")
        counts = " | ".join(str(s["interventions"]["by_type"][k]) for k in INTERVENTIONS)
        turns = " | ".join(_taken(s["success"][side]) for side in ("left", "right"))
        lines.append(
            f"| {label} | {m_per_intervention_text(_m_per_intervention(row))} | "
            f"{s['distance_m']['manoeuvres']:.0f} | {turns} | {rows} | {policy} | {counts} |"
        )
    lines += ["", f"After the last round: {dagger['verdict']}."]
    if controls:
        lines += [
            "",
            "Control r: round r's recipe on the expert's own driving instead of the policy's "
            "(the expert drives each of the round's attempts for as long as the policy drove "
            "it, so about as many rows; the frames the policy drove column counts the expert's "
            f"there). Against its control: {dagger['control_verdict']}.",
        ]
    return lines


def plot(dagger: dict[str, Any], path: Path) -> None:
    """m/int per round with its 95 % interval, and interventions by type per round, each beside
    its expert-only control where the plan has them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, controls = dagger["rounds"], dagger.get("controls", [])[1:]
    x = np.array([row["round"] for row in rows])
    fig, (left, right) = plt.subplots(1, 2, figsize=(10.5, 3.5))
    series = [
        ("rounds", rows, 0.0, "C0"),
        ("expert-only controls", controls, 0.15, "C1"),
    ]
    for name, points, shift, colour in series:
        for k, row in enumerate(points):
            m = _m_per_intervention(row)
            if m["low"] is None:
                continue
            value = m["value"] if m["value"] is not None else m["low"]
            high = m["high"] if m["high"] is not None else value
            left.errorbar(
                [row["round"] + shift],
                [value],
                yerr=[[value - m["low"]], [high - value]],
                marker="o",
                capsize=4,
                color=colour,
                label=name if k == 0 else None,
            )
    if controls:
        left.legend(fontsize=7)
    left.set_yscale("log")  # rounds may differ by orders of magnitude, with wide intervals
    left.set_xlabel("round")
    left.set_ylabel("m per intervention (held-out town)")
    left.set_xticks(x)
    left.grid(alpha=0.3)
    _stacked_interventions(right, rows, -0.2 if controls else 0.0, "", label=True)
    _stacked_interventions(right, controls, 0.2, "//", label=False)
    right.set_title("rounds (plain), controls (hatched)" if controls else "", fontsize=8)
    right.set_xlabel("round")
    right.set_ylabel("interventions")
    right.set_xticks(x)
    right.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # clear of the bars
    save_png(fig, path)


def _stacked_interventions(
    axes: Any, rows: list[dict[str, Any]], shift: float, hatch: str, *, label: bool
) -> None:
    """One stacked bar of interventions by type per row, at its round + `shift`, each type in
    the same colour whether round or control."""
    x = np.array([row["round"] for row in rows]) + shift
    bottom = np.zeros(len(rows))
    for k, kind in enumerate(INTERVENTIONS):
        counts = np.array([row["closed_loop"]["interventions"]["by_type"][kind] for row in rows])
        axes.bar(
            x, counts, 0.4, bottom=bottom, color=f"C{k}", hatch=hatch, label=kind if label else None
        )
        bottom += counts
