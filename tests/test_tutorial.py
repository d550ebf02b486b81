"""The tutorial, run as a literal reader runs it (issue 36, item 5): every shell command of
its steps 2 to 12, in order, in an empty folder, must succeed. About 5 minutes: slow."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

TUTORIAL = REPO / "docs" / "tutorial.md"
#: Commands that open a window (the Rerun viewer) rather than make something.
INTERACTIVE = ("rerun ",)


def tutorial_commands() -> list[str]:
    """The shell commands of steps 2 to 12, joined across `\\` continuations."""
    text = TUTORIAL.read_text()
    steps = re.split(r"^## ", text, flags=re.M)
    commands = []
    for step in steps:
        number = re.match(r"(\d+)\.", step)
        if not number or not 2 <= int(number.group(1)) <= 12:
            continue
        for block in re.findall(r"```sh\n(.*?)```", step, flags=re.S):
            for line in block.replace("\\\n", " ").splitlines():
                line = line.split("  #")[0].strip()
                if line and not line.startswith(INTERACTIVE):
                    commands.append(line)
    return commands


def test_the_tutorial_names_its_commands() -> None:
    commands = tutorial_commands()
    assert commands[0].startswith("drivelog synth drive.mcap")
    assert any(
        c.startswith("drivelog train shards") and "--channel-scale 0.25" in c for c in commands
    )
    assert any(c.startswith("drivelog drive run-sv") for c in commands)


@pytest.mark.slow
def test_the_tutorial_runs_as_written(tmp_path: Path) -> None:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    transcript = []
    for command in tutorial_commands():
        done = subprocess.run(
            command, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1200
        )
        transcript.append(f"$ {command}\n{done.stdout}{done.stderr}")
        assert done.returncode == 0, "\n".join(transcript[-3:])
    (tmp_path / "transcript.txt").write_text("\n".join(transcript))  # what a reader sees
