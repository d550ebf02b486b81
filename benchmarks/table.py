"""Every benchmark's figures in one table, written by `make bench` itself (docs/benchmarks.md).

A benchmark calls `report_figure(...)` for each figure that has a bar: the line goes to stdout, and,
where `DRIVELOG_BENCH_ROWS` names a file, a JSON row is added to it. `python benchmarks/table.py
ROWS OUT.md` then writes the table, with the commit and the machine that measured it, so the
docs never drift from the code: they are what the last `make bench` measured.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROWS_VARIABLE = "DRIVELOG_BENCH_ROWS"


def report_figure(
    figure: str,
    measured: float,
    baseline: str,
    *,
    at_least: float | None = None,
    at_most: float | None = None,
) -> bool:
    """Say a figure against its bar, and keep it for the table; whether it met its bar."""
    met = (at_least is None or measured >= at_least) and (at_most is None or measured <= at_most)
    bar = f">= {at_least:g}" if at_least is not None else f"<= {at_most:g}"
    print(f"{figure}: {measured:.3g} (bar {bar}; {'met' if met else 'NOT MET'})")
    rows = os.environ.get(ROWS_VARIABLE)
    if rows:
        bench = Path(sys.argv[0]).stem
        row = {"bench": bench, "figure": figure, "baseline": baseline, "bar": bar}
        with Path(rows).open("a") as out:
            out.write(json.dumps({**row, "measured": measured, "met": met}) + "\n")
    return met


def measured_commit(table: Path) -> str:
    """HEAD, and whether tracked files differ from it: all but `table`, which an earlier
    `make bench` wrote (every run would otherwise call its own commit changed)."""

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True).stdout.strip()

    head = git("rev-parse", "--short", "HEAD") or "unknown"
    changed = git("status", "--porcelain", "-uno", "--", ".", f":(exclude){table.resolve()}")
    return head + (" with uncommitted changes" if changed else "")


#: The benchmarks that `make bench` runs: every one gets a line, with its figures or without.
BENCHMARKS = sorted(p.stem for p in Path(__file__).parent.glob("bench_*.py"))


def write_table(rows: Path, out: Path, benchmarks: list[str] = BENCHMARKS) -> None:
    """The table of `rows`, and a line for each of `benchmarks` that recorded no figure (it
    failed before reporting, or was stopped): a missing figure is not a met one."""
    found = [json.loads(line) for line in rows.read_text().splitlines()] if rows.is_file() else []
    lines = [
        "# Benchmarks",
        "",
        "Written by `make bench` (benchmarks/table.py), not by hand: each benchmark in",
        "`benchmarks/` measures its figure against a baseline run in the same process on the same",
        "data, and this table is what the last run measured. Each benchmark's docstring says what",
        "it runs; the docs of its stage say why the figure is what it is. `bench_machine`'s row",
        "says whether the machine's two cores did two cores' work when it ran (where it is not",
        "met, the run's two-process figures measure the host as much as drivelog).",
        "",
        f"Measured at {measured_commit(out)}, {time.strftime('%Y-%m-%d')}, on "
        f"{platform.machine()} with "
        f"{os.cpu_count()} cores ({platform.python_implementation()} {platform.python_version()}).",
        "",
        "| benchmark | figure | baseline | bar | measured | met |",
        "|---|---|---|---|---|---|",
    ]
    for r in found:
        met = "yes" if r["met"] else "**no**"
        lines.append(
            f"| `{r['bench']}` | {r['figure']} | {r['baseline']} | {r['bar']} | "
            f"{r['measured']:.3g} | {met} |"
        )
    reported = {r["bench"] for r in found}
    for bench in benchmarks:
        if bench not in reported:
            lines.append(
                f"| `{bench}` | no figure recorded: it failed or was stopped | | | | **no** |"
            )
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    write_table(Path(sys.argv[1]), Path(sys.argv[2]))
