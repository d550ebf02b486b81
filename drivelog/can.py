"""CAN decoding: DBC files parsed by `cantools`, signals cut out with NumPy for all frames at once.

A log's frames are gathered into arrays (`CanFrames`); for each DBC message the frames with its
id are selected once, and each signal is cut out of their payloads as whole columns: the
payload bytes that hold the signal form one 64-bit word per frame, shifted and masked.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivelog.errors import CanError

#: Payload bytes kept per frame: classic CAN. Shorter payloads are zero-padded.
PAYLOAD_BYTES = 8


@dataclass(frozen=True)
class CanFrames:
    """Raw CAN frames as columns: time (ns), arbitration id, and payload bytes (n, 8)."""

    time_ns: NDArray[np.int64]
    can_id: NDArray[np.uint32]
    data: NDArray[np.uint8]

    @classmethod
    def from_arrays(
        cls, time_ns: Iterable[int], can_id: Iterable[int], payloads: Sequence[bytes] | NDArray[Any]
    ) -> CanFrames:
        """Build from columns; payloads may be bytes of any length up to 8, or an (n, 8) array."""
        times = np.asarray(time_ns, dtype=np.int64)
        ids = np.asarray(can_id, dtype=np.uint32)
        if isinstance(payloads, np.ndarray) and payloads.dtype == np.uint8 and payloads.ndim == 2:
            data = payloads
        else:
            # An 'S8' array pads each payload with zero bytes to 8: one view gives (n, 8) bytes.
            data = np.asarray(payloads, dtype=f"S{PAYLOAD_BYTES}").view(np.uint8)
            data = data.reshape(len(times), PAYLOAD_BYTES)
        if not (len(times) == len(ids) == len(data)):
            raise CanError(f"CAN columns differ in length: {len(times)}, {len(ids)}, {len(data)}")
        return cls(times, ids, np.ascontiguousarray(data))

    def __len__(self) -> int:
        return len(self.time_ns)

    def select(self, can_id: int) -> CanFrames:
        """The frames of one arbitration id, in their order."""
        rows = np.flatnonzero(self.can_id == can_id)
        # Gather whole payloads as one 64-bit word each: far faster than (n, 8) row indexing.
        words = self.data.view(np.uint64)[:, 0].take(rows)
        return CanFrames(
            self.time_ns.take(rows), self.can_id.take(rows), words.view(np.uint8).reshape(-1, 8)
        )


def load_dbc(path: str | Path) -> Any:
    """Parse a DBC file with `cantools`.

    Overlapping signals are accepted (`strict=False`), as in many real DBC files.

    Raises:
        CanError: the file is missing or does not parse; the message says where.
    """
    import cantools

    path = Path(path)
    if not path.is_file():
        raise CanError(f"{path}: no such DBC file")
    try:
        return cantools.database.load_file(str(path), database_format="dbc", strict=False)
    except Exception as err:  # cantools raises parse errors of several kinds
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CanError(f"{path}: not a valid DBC file: {first}") from err


def _signal_shift(signal: Any) -> int:
    """Right shift that brings a signal's least significant bit to bit 0 of the payload word.

    Little-endian signals count bits from bit 0 of byte 0 upward, so the word is the payload read
    little-endian. Big-endian (Motorola) signals start at their most significant bit in DBC
    "sawtooth" numbering, so the word is the payload read big-endian, in which bit s of the DBC
    sits 8 * (s // 8) + 7 - s % 8 places from the left.
    """
    if signal.byte_order == "big_endian":
        msb = 8 * (signal.start // 8) + 7 - signal.start % 8
        lsb = msb + signal.length - 1
        shift = 63 - lsb
    else:
        shift = signal.start
    if shift < 0 or shift + signal.length > 64:
        raise CanError(f"signal {signal.name} lies outside an 8-byte payload")
    return int(shift)


def _payload_word(data: NDArray[np.uint8], big_endian: bool) -> NDArray[np.uint64]:
    """Each 8-byte payload as one unsigned 64-bit integer, read in the signal's byte order."""
    return data.view(">u8" if big_endian else "<u8")[:, 0].astype(np.uint64)


def extract_raw(data: NDArray[np.uint8], signal: Any) -> NDArray[Any]:
    """The raw integer (or IEEE float) value of `signal` in every payload row of `data`."""
    word = _payload_word(data, signal.byte_order == "big_endian")
    mask = np.uint64((1 << signal.length) - 1)
    raw = (word >> np.uint64(_signal_shift(signal))) & mask
    if signal.is_float:
        return (
            raw.astype(np.uint32).view(np.float32) if signal.length == 32 else raw.view(np.float64)
        )
    if signal.is_signed:
        signed = raw.astype(np.int64)
        sign_bit = np.int64(1) << np.int64(signal.length - 1)
        return np.where(signed & sign_bit, signed - (sign_bit << np.int64(1)), signed)
    return raw


def decode_signals(
    db: Any, frames: CanFrames, message_name: str, signal_names: Sequence[str]
) -> tuple[NDArray[np.int64], dict[str, NDArray[np.float64]]]:
    """Decode `signal_names` of one DBC message for all its frames.

    Returns:
        The frames' times (ns) and, per signal, its physical values (raw * scale + offset).
        A multiplexed signal is NaN in frames whose multiplexer selects another signal set.

    Raises:
        CanError: the message or a signal is not in the DBC (the error lists what is).
    """
    message, signals = find_signals(db, message_name, signal_names)
    selected = frames.select(message.frame_id)
    by_name = {s.name: s for s in message.signals}
    values: dict[str, NDArray[np.float64]] = {}
    for name, signal in zip(signal_names, signals, strict=True):
        physical = extract_raw(selected.data, signal).astype(np.float64) * float(
            signal.scale
        ) + float(signal.offset)
        if signal.multiplexer_ids:
            mux = by_name[signal.multiplexer_signal]
            active = np.isin(extract_raw(selected.data, mux), signal.multiplexer_ids)
            physical = np.where(active, physical, np.nan)
        values[name] = physical
    return selected.time_ns, values


def find_message(db: Any, name: str) -> Any:
    """A DBC message by name, or a CanError that lists close names."""
    try:
        return db.get_message_by_name(name)
    except KeyError:
        names = sorted(m.name for m in db.messages)
        near = [n for n in names if name.lower()[:4] in n.lower()][:8] or names[:8]
        raise CanError(
            f"the DBC has no message {name}; similar: {', '.join(near)} ({len(names)} in all)"
        ) from None


def find_signals(db: Any, message_name: str, signal_names: Sequence[str]) -> tuple[Any, list[Any]]:
    """A DBC message and the signals named, or a CanError that lists what the DBC has."""
    message = find_message(db, message_name)
    by_name = {s.name: s for s in message.signals}
    for name in signal_names:
        if name not in by_name:
            raise CanError(
                f"DBC message {message_name} has no signal {name}; it has {', '.join(by_name)}"
            )
    return message, [by_name[name] for name in signal_names]


def encode_signals(
    db: Any, message_name: str, columns: dict[str, NDArray[Any]]
) -> NDArray[np.uint8]:
    """Encode physical signal values into payloads (n, 8), the inverse of `decode_signals`.

    Signals of the message that are not given are encoded as raw zero.
    """
    message = find_message(db, message_name)
    n = len(next(iter(columns.values())))
    words = {False: np.zeros(n, np.uint64), True: np.zeros(n, np.uint64)}
    for signal in message.signals:
        if signal.name not in columns:
            continue
        raw = np.round(
            (np.asarray(columns[signal.name], np.float64) - signal.offset) / signal.scale
        )
        raw = raw.astype(np.int64) & np.int64((1 << signal.length) - 1)
        big = signal.byte_order == "big_endian"
        words[big] |= raw.astype(np.uint64) << np.uint64(_signal_shift(signal))
    little = words[False].astype("<u8").view(np.uint8).reshape(n, PAYLOAD_BYTES)
    big = words[True].astype(">u8").view(np.uint8).reshape(n, PAYLOAD_BYTES)
    return little | big
