"""Scoring route annotation against a synthetic drive's ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pandas as pd


@dataclass(frozen=True)
class RouteScore:
    """How detected turns and per-frame commands compare with the truth."""

    true_turns: int
    found_turns: int
    precision: float  # detected turns that overlap a true turn
    recall: float  # true turns that a detected turn overlaps
    wrong_direction: int  # overlapping pairs whose directions differ
    frame_agreement: float  # frames whose command equals the true one
    crossings_as_turns: int  # straight crossings inside a detected turn

    def line(self) -> str:
        return (
            f"turns {self.found_turns} found / {self.true_turns} true, precision "
            f"{self.precision:.3f}, recall {self.recall:.3f}, wrong direction "
            f"{self.wrong_direction}, frame agreement {self.frame_agreement:.3f}, straight "
            f"crossings taken for turns {self.crossings_as_turns}"
        )


def score_routes(
    frames: pd.DataFrame, events: list[dict[str, Any]], truth: dict[str, Any]
) -> RouteScore:
    """Compare a dataset's commands and turn events with the truth of the drive it came from.

    Only true turns the dataset covers, and that are complete, are counted; frames in the
    command window of a turn the log ends in are left out (no trajectory can tell it yet).
    """
    t0, t1 = int(frames["timestamp_ns"].min()), int(frames["timestamp_ns"].max())
    turns = [
        t for t in truth["turns"] if t["complete"] and t["start_ns"] >= t0 and t["end_ns"] <= t1
    ]

    def overlaps(event: dict[str, Any], turn: dict[str, Any]) -> bool:
        return bool(event["start_ns"] <= turn["end_ns"] and turn["start_ns"] <= event["end_ns"])

    found = [e for e in events if t0 <= e["start_ns"] <= t1]
    matched_events = [e for e in found if any(overlaps(e, t) for t in turns)]
    matched_turns = [t for t in turns if any(overlaps(e, t) for e in found)]
    wrong = sum(
        1 for e in found for t in turns if overlaps(e, t) and e["direction"] != t["direction"]
    )
    table = pd.DataFrame(truth["frames"])
    unfinished = [t["id"] for t in truth["turns"] if not t["complete"]]
    table = table[~table["manoeuvre"].isin(unfinished)]
    joined = frames[["timestamp_ns", "command"]].merge(
        table, on="timestamp_ns", suffixes=("", "_true")
    )
    agreement = float((joined["command"].to_numpy() == joined["command_true"].to_numpy()).mean())
    crossings = sum(
        1
        for c in truth["crossings"]
        if t0 <= c["time_ns"] <= t1
        and any(e["start_ns"] <= c["time_ns"] <= e["end_ns"] for e in found)
    )
    return RouteScore(
        true_turns=len(turns),
        found_turns=len(found),
        precision=len(matched_events) / len(found) if found else float(not turns),
        recall=len(matched_turns) / len(turns) if turns else 1.0,
        wrong_direction=wrong,
        frame_agreement=agreement,
        crossings_as_turns=crossings,
    )


__all__ = ["RouteScore", "score_routes"]
