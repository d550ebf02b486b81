"""CAN decoding of the real RAV4 segment: vectorised NumPy against cantools frame by frame.

Both decode the signals comma derives speed and steering from (WHEEL_SPEEDS and
STEER_ANGLE_SENSOR) for every frame of those messages, in the same process, on the same data.
Prints the ratio; exits non-zero below the issue's bar of 20x.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from table import report_figure

from drivelog.can import CanFrames, decode_signals, load_dbc

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RAW = DATA / "comma2k19-rav4-seg40" / "processed_log" / "CAN" / "raw_can"
SIGNALS = {
    "STEER_ANGLE_SENSOR": ["STEER_ANGLE", "STEER_FRACTION"],
    "WHEEL_SPEEDS": ["WHEEL_SPEED_FL", "WHEEL_SPEED_FR", "WHEEL_SPEED_RL", "WHEEL_SPEED_RR"],
}
REQUIRED_RATIO = 20.0


def best_of(runs: int, fn: object) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> int:
    db = load_dbc(DATA / "dbc" / "toyota_nodsu_pt_generated.dbc")
    t, address, data = (np.load(RAW / name) for name in ("t", "address", "data"))
    ids = {db.get_message_by_name(name).frame_id for name in SIGNALS}

    def vectorised() -> None:
        frames = CanFrames.from_arrays((t * 1e9).astype(np.int64), address, data)
        for name, signals in SIGNALS.items():
            decode_signals(db, frames, name, signals)

    def frame_by_frame() -> None:
        for can_id, payload in zip(address.tolist(), data.tolist(), strict=True):
            if can_id in ids:
                db.decode_message(can_id, payload.ljust(8, b"\0"), decode_choices=False)

    fast = best_of(5, vectorised)
    slow = best_of(2, frame_by_frame)
    frames = int(np.isin(address, list(ids)).sum())
    ratio = slow / fast
    print(f"RAV4 segment: {len(t)} raw frames, {frames} of the two messages decoded")
    print(f"vectorised (numpy):     {fast * 1e3:8.2f} ms")
    print(f"frame by frame (cantools): {slow * 1e3:8.2f} ms")
    print(f"speed-up: {ratio:.1f}x (required: {REQUIRED_RATIO:.0f}x)")
    met = report_figure(
        "vectorised CAN decode speed-up",
        ratio,
        "cantools decoding frame by frame",
        at_least=REQUIRED_RATIO,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
