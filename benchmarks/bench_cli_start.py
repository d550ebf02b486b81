"""How long the command line takes to start: `drivelog --help` against `python -c pass`.

Both run as fresh processes of this venv's interpreter, alternated, best of 7 each, in this
run on this machine. The difference is what drivelog adds to a bare Python start. A command's
help and `drivelog info` load no torch, OpenCV or pandas (tests/test_cli.py checks that).
Exits non-zero when `drivelog --help` takes 0.5 s or more beyond bare Python.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from table import report_figure

ROUNDS = 7
BAR_S = 0.5


def wall(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> int:
    bare_cmd = [sys.executable, "-c", "pass"]
    drivelog_bin = str(Path(sys.executable).parent / "drivelog")  # the installed entry point
    help_cmd = [drivelog_bin, "--help"]
    train_help_cmd = [drivelog_bin, "train", "--help"]
    bare, drivelog, train = [], [], []
    for _ in range(ROUNDS):
        bare.append(wall(bare_cmd))
        drivelog.append(wall(help_cmd))
        train.append(wall(train_help_cmd))
    b, d, t = min(bare), min(drivelog), min(train)
    print(f"python -c pass:         {b:6.3f} s")
    print(f"drivelog --help:        {d:6.3f} s")
    print(f"drivelog train --help:  {t:6.3f} s")
    print(f"drivelog --help beyond bare Python: {d - b:.3f} s (bar: under {BAR_S} s)")
    met = report_figure(
        "drivelog --help, s beyond bare Python", d - b, "python -c pass", at_most=BAR_S
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
