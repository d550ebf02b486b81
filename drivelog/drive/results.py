"""The drive results' format: what `drivelog drive` writes in DRIVES, and the tables that show it.

DRIVES/drive.json (the record: format, settings, policies, status), DRIVES/attempts/POLICY/
LABEL.json (one per attempt: the identity of what drove it and its result, by `attempt_to_json`),
its recording LABEL.rrd and map LABEL.png, with logs LABEL.mcap and the profile that reads them
(drive.profile.toml), DRIVES/results.json (the scores per policy, drivelog.drive.scores),
results.md and summary.png. This module alone spells those names.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from drivelog.drive.referee import AttemptResult, Intervention
from drivelog.records import is_record
from drivelog.sim.safety import INTERVENTIONS
from drivelog.sim.town import Attempt

FORMAT = "drivelog-drive"
#: 2: the referee of issue 32 (close calls with the pace car are dynamic_vehicle, stops scored
#: from the pace car's slowing, stalls are interventions, turns judged from their command's onset)
FORMAT_VERSION = 2
RECORD = "drive.json"
ATTEMPTS = "attempts"
RESULTS, TABLE, SUMMARY = "results.json", "results.md", "summary.png"
PROFILE = "drive.profile.toml"


def is_drives(out: Path) -> bool:
    return is_record(out / RECORD, FORMAT)


def attempt_label(attempt: Attempt, seed: int, traffic: bool) -> str:
    """An attempt's file name: its route, direction, seed, and whether the pace car led."""
    return f"{attempt.name}-seed{seed}" + ("-traffic" if traffic else "")


def attempt_to_json(result: AttemptResult, seed: int) -> dict[str, Any]:
    # Field by field, the 100 Hz series left out: `asdict` deep-copied them first, a quarter of
    # an expert's whole attempt.
    out: dict[str, Any] = {}
    for f in fields(result):
        if f.name in ("trace", "plans", "expert"):
            continue
        if f.name == "interventions":  # the type by name beside its code
            out[f.name] = [
                {**asdict(i), "type": INTERVENTIONS[i.kind]} for i in result.interventions
            ]
        else:
            out[f.name] = copy.deepcopy(getattr(result, f.name))
    out["seed"] = seed
    return out


def attempt_from_json(data: dict[str, Any]) -> AttemptResult:
    data = dict(data)
    data.pop("seed")
    data["interventions"] = [
        Intervention(**{k: v for k, v in i.items() if k != "type"}) for i in data["interventions"]
    ]
    data["turns"] = [tuple(t) for t in data["turns"]]
    return AttemptResult(**data)


def m_per_intervention_text(value: dict[str, Any], unit: str = "") -> str:
    """Metres per intervention as the tables print it: value [low, high], or a lower bound."""
    if value["low"] is None:
        return "-"
    if value["value"] is None:
        return f"> {value['low']:.0f}{unit} (none)"
    return f"{value['value']:.0f}{unit} [{value['low']:.0f}, {value['high']:.0f}]"


def _rate(value: dict[str, Any]) -> str:
    return "-" if value["rate"] is None else f"{100 * value['rate']:.0f} % (n={value['n']})"


def _attempts(attempts: dict[str, dict[str, int]], route: str) -> str:
    """A route's attempts: without the pace car, and behind it where there were any."""
    static, traffic = (attempts[group].get(route, 0) for group in ("manoeuvres", "traffic_follow"))
    return f"{static} (+{traffic} traffic)" if traffic else str(static)


def results_table(results: dict[str, Any]) -> str:
    """Table 1's closed-loop columns in Markdown, one row per policy."""
    lines = [
        "| policy | attempts A | attempts B | distance (m): manoeuvres (LF only) | traffic follow "
        "| m/int: manoeuvres | m/int: LF only | m/int: traffic follow | turn left | turn right "
        "| stop: car | completed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in results.items():
        d, m, ok = s["distance_m"], s["m_per_intervention"], s["success"]
        cells = [
            name,
            *(_attempts(s["attempts"], route) for route in "AB"),
            f"{d['manoeuvres']:.0f} ({d['lane_following']:.0f})",
            f"{d['traffic_follow']:.0f}",
            m_per_intervention_text(m["manoeuvres"]),
            m_per_intervention_text(m["lane_following"]),
            m_per_intervention_text(m["traffic_follow"]),
            _rate(ok["left"]),
            _rate(ok["right"]),
            _rate(ok["stop_car"]),
            _rate(s["completed"]["manoeuvres"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Interventions by type:", ""]
    lines += ["| policy | " + " | ".join(INTERVENTIONS) + " | total |"]
    lines += ["|---|" + "---|" * (len(INTERVENTIONS) + 1)]
    for name, s in results.items():
        counts = [str(s["interventions"]["by_type"][k]) for k in INTERVENTIONS]
        lines.append(f"| {name} | " + " | ".join(counts) + f" | {s['interventions']['total']} |")
    lines += ["", "Interventions by the route command where they happened, by type:", ""]
    lines += ["| policy | command | " + " | ".join(INTERVENTIONS) + " |"]
    lines += ["|---|---|" + "---|" * len(INTERVENTIONS)]
    for name, s in results.items():
        for command, by_type in s["interventions"]["by_command"].items():
            if any(by_type.values()):
                counts = [str(by_type[k]) for k in INTERVENTIONS]
                lines.append(f"| {name} | {command} | " + " | ".join(counts) + " |")
    return "\n".join(lines) + "\n"
