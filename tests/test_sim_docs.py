"""docs/sim.md's examples, run as written: a policy and a world of a user's own."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

SIM_MD = Path(__file__).parents[1] / "docs" / "sim.md"


@pytest.fixture(scope="module")
def examples() -> dict[str, Any]:
    """The page's Python blocks, run in order in one namespace."""
    blocks = re.findall(r"```python\n(.*?)```", SIM_MD.read_text(), flags=re.DOTALL)
    assert len(blocks) == 2
    namespace: dict[str, Any] = {"__name__": "sim_md"}
    for block in blocks:
        exec(compile(block, str(SIM_MD), "exec", dont_inherit=True), namespace)
    return namespace


def test_the_hand_written_lane_keeper_keeps_its_lane_and_takes_no_turn(
    examples: dict[str, Any],
) -> None:
    """As the page says: about 140 m per intervention lane following, no turn taken, most
    interventions disobeyed navigation."""
    s = examples["lane_keeper"]
    assert 100 < s["m_per_intervention"]["lane_following"]["value"] < 200
    assert s["success"]["left"]["rate"] == 0.0 and s["success"]["right"]["rate"] == 0.0
    by_type = s["interventions"]["by_type"]
    assert max(by_type, key=by_type.get) == "disobeyed_navigation"


def test_a_world_of_ones_own_plugs_in_through_the_protocol(examples: dict[str, Any]) -> None:
    expert, keeper = examples["expert"], examples["keeper"]
    assert expert.completed and not expert.interventions
    assert expert.distance_m > 6 * 60  # the route's seven junctions, 60 m apart
    assert keeper.interventions  # it misses its turns there too
