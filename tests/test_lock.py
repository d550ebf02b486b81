"""The install is locked: requirements.lock satisfies pyproject.toml, and the venv is the lock."""

from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from drivelog.records import tomllib
from tests.conftest import REPO

#: The extras that `make` installs beside the package itself.
EXTRAS = ("dev", "ray")
#: Packages of a CUDA build of torch: the lock must never pull one in.
CUDA = re.compile(r"^(nvidia-|triton$|cuda-)")


def lock_pins(lock_text: str) -> dict[str, Version]:
    """The `name==version` lines of a pip-compile lock, by canonical name."""
    pins = re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", lock_text, flags=re.M)
    return {canonicalize_name(name): Version(version) for name, version in pins}


def torch_pin(makefile_text: str) -> Version:
    """The version of the Makefile's CPU torch pin."""
    match = re.search(r"^TORCH_PIN := torch==(\S+)$", makefile_text, flags=re.M)
    assert match, "the Makefile has no TORCH_PIN"
    return Version(match.group(1))


def lock_problems(pyproject_text: str, lock_text: str, makefile_text: str) -> list[str]:
    """What in pyproject.toml (dependencies, the extras, the build backend) the lock misses."""
    project = tomllib.loads(pyproject_text)
    wanted = [*project["project"]["dependencies"], *project["build-system"]["requires"]]
    for extra in EXTRAS:
        wanted += project["project"]["optional-dependencies"][extra]
    pins = lock_pins(lock_text)
    problems = [f"{name} is a CUDA package" for name in pins if CUDA.match(name)]
    for text in wanted:
        requirement = Requirement(text)
        if requirement.marker is not None and not requirement.marker.evaluate():
            continue
        name = canonicalize_name(requirement.name)
        if name == "torch":  # installed by the Makefile's pin, not from the lock
            version, where = torch_pin(makefile_text), "the Makefile pins"
            if name in pins:
                problems.append("torch is in the lock; the Makefile's TORCH_PIN installs it")
        elif name not in pins:
            problems.append(f"{text}: not in the lock")
            continue
        else:
            version, where = pins[name], "the lock has"
        if not requirement.specifier.contains(version, prereleases=True):
            problems.append(f"{text}: {where} {version}")
    return problems


def read(name: str) -> str:
    return (REPO / name).read_text()


def test_the_lock_satisfies_every_dependency_of_pyproject() -> None:
    assert lock_problems(read("pyproject.toml"), read("requirements.lock"), read("Makefile")) == []


def test_a_dependency_added_without_relocking_is_caught() -> None:
    pyproject = read("pyproject.toml").replace(
        '"numpy>=1.24",', '"numpy>=1.24",\n  "a-package-nobody-locked>=1",', 1
    )
    assert lock_problems(pyproject, read("requirements.lock"), read("Makefile")) == [
        "a-package-nobody-locked>=1: not in the lock"
    ]


def test_a_range_the_lock_no_longer_meets_is_caught() -> None:
    numpy = lock_pins(read("requirements.lock"))["numpy"]
    pyproject = read("pyproject.toml").replace('"numpy>=1.24"', f'"numpy>{numpy}"', 1)
    problems = lock_problems(pyproject, read("requirements.lock"), read("Makefile"))
    assert problems == [f"numpy>{numpy}: the lock has {numpy}"]


def test_a_torch_pin_outside_the_range_is_caught() -> None:
    makefile = re.sub(r"TORCH_PIN := torch==\S+", "TORCH_PIN := torch==2.0.0", read("Makefile"))
    problems = lock_problems(read("pyproject.toml"), read("requirements.lock"), makefile)
    assert problems == ["torch>=2.1: the Makefile pins 2.0.0"]


def test_every_locked_package_carries_hashes() -> None:
    blocks = re.split(r"\n(?=[A-Za-z0-9])", read("requirements.lock"))
    pinned = [block for block in blocks if "==" in block.split("\n", 1)[0]]
    assert pinned and all("--hash=sha256:" in block for block in pinned)


def test_the_environment_holds_exactly_the_locked_versions() -> None:
    """A venv built before the lock changed is stale: `make` builds it anew."""
    if Path(sys.prefix) != REPO / ".venv":
        pytest.skip(f"runs in the repo's .venv, which make builds from the lock (not {sys.prefix})")
    pins = lock_pins(read("requirements.lock"))
    installed = {canonicalize_name(d.metadata["Name"]): d.version for d in metadata.distributions()}
    assert {name: str(pins[name]) for name in pins} == {name: installed.get(name) for name in pins}
    assert Version(installed["torch"]).public == str(torch_pin(read("Makefile")))
