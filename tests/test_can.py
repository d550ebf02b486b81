"""CAN decoding: vectorised NumPy extraction must agree with cantools, and with comma's values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivelog.can import CanFrames, decode_signals, encode_signals, extract_raw, load_dbc
from drivelog.errors import CanError
from drivelog.synth.log import dbc_path
from tests.conftest import DBC, RAV4

TOYOTA = DBC / "toyota_nodsu_pt_generated.dbc"


def rav4_frames(bus: int = 0) -> CanFrames:
    raw = RAV4 / "processed_log" / "CAN" / "raw_can"
    t, address, src, data = (np.load(raw / name) for name in ("t", "address", "src", "data"))
    on_bus = src == bus
    return CanFrames.from_arrays((t[on_bus] * 1e9).astype(np.int64), address[on_bus], data[on_bus])


@pytest.mark.shared_data
def test_rav4_steering_angle_equals_commas_exactly() -> None:
    db = load_dbc(TOYOTA)
    _, values = decode_signals(
        db, rav4_frames(), "STEER_ANGLE_SENSOR", ["STEER_ANGLE", "STEER_FRACTION"]
    )
    steering = values["STEER_ANGLE"] + values["STEER_FRACTION"]
    expected = np.load(RAV4 / "processed_log" / "CAN" / "steering_angle" / "value")
    assert steering.shape == expected.shape
    np.testing.assert_array_equal(steering, expected)


@pytest.mark.shared_data
def test_rav4_speed_equals_commas_to_a_micrometre_per_second() -> None:
    db = load_dbc(TOYOTA)
    wheels = ["WHEEL_SPEED_FL", "WHEEL_SPEED_FR", "WHEEL_SPEED_RL", "WHEEL_SPEED_RR"]
    times, values = decode_signals(db, rav4_frames(), "WHEEL_SPEEDS", wheels)
    speed = np.mean([values[w] for w in wheels], axis=0) / 3.6
    expected = np.load(RAV4 / "processed_log" / "CAN" / "speed" / "value").ravel()
    expected_t = np.load(RAV4 / "processed_log" / "CAN" / "speed" / "t")
    assert np.abs(speed - expected).max() < 1e-6
    np.testing.assert_allclose(times / 1e9, expected_t, atol=1e-6)


@pytest.mark.shared_data
def test_malformed_dbc_fails_with_one_line_naming_the_file_and_line() -> None:
    with pytest.raises(CanError, match=r"honda.*not a valid DBC file: .*line 211") as info:
        load_dbc(DBC / "honda_civic_touring_2016_can_generated.dbc")
    assert "\n" not in str(info.value)


def test_missing_dbc_fails_with_one_line(tmp_path: Path) -> None:
    with pytest.raises(CanError, match="no such DBC file"):
        load_dbc(tmp_path / "car.dbc")


def test_unknown_message_lists_similar_names() -> None:
    db = load_dbc(dbc_path())
    frames = CanFrames.from_arrays([0], [37], [bytes(8)])
    with pytest.raises(CanError, match="no message STEER_ANGLE; similar: STEER_ANGLE_SENSOR"):
        decode_signals(db, frames, "STEER_ANGLE", ["STEER_ANGLE"])


def test_unknown_signal_lists_the_messages_signals() -> None:
    db = load_dbc(dbc_path())
    frames = CanFrames.from_arrays([0], [37], [bytes(8)])
    with pytest.raises(CanError, match="has no signal ANGLE; it has STEER_ANGLE, STEER_FRACTION"):
        decode_signals(db, frames, "STEER_ANGLE_SENSOR", ["ANGLE"])


def test_short_payloads_are_zero_padded_like_comma_stores_them() -> None:
    frames = CanFrames.from_arrays([1, 2], [37, 37], [b"\x01", b"\x01\x02\x03\x04\x05\x06\x07\x08"])
    assert frames.data.tolist() == [[1, 0, 0, 0, 0, 0, 0, 0], [1, 2, 3, 4, 5, 6, 7, 8]]


def _last_byte(signal: object) -> int:
    start, length = signal.start, signal.length  # type: ignore[attr-defined]
    if signal.byte_order == "big_endian":  # type: ignore[attr-defined]
        return (8 * (start // 8) + 7 - start % 8 + length - 1) // 8
    return (start + length - 1) // 8


def _dbc_files() -> list[Path]:
    files = [dbc_path()]
    if DBC.is_dir():
        files += [TOYOTA, DBC / "toyota_prius_2010_pt.dbc"]
    return files


@pytest.mark.parametrize("dbc_file", _dbc_files(), ids=lambda p: p.stem)
def test_every_signal_of_every_message_matches_cantools_on_random_payloads(dbc_file: Path) -> None:
    db = load_dbc(dbc_file)
    rng = np.random.default_rng(0)
    checked = 0
    for message in db.messages:
        last_bit = max((_last_byte(s) for s in message.signals), default=0)
        if message.length > 8 or last_bit >= message.length:
            continue  # CAN FD, or a signal beyond the declared length (cantools cannot decode)
        if message.name == "PCS_HUD":
            continue  # overlapping signals: the DBC's known flaw, which cantools cannot decode
        data = rng.integers(0, 256, size=(64, 8), dtype=np.uint8)
        data[:, message.length :] = 0
        ours = {
            signal.name: extract_raw(data, signal).astype(np.float64) * signal.scale + signal.offset
            for signal in message.signals
        }
        for k, row in enumerate(data):
            theirs = db.decode_message(
                message.frame_id,
                bytes(row[: message.length]),
                decode_choices=False,
                allow_truncated=True,
            )
            for name, value in theirs.items():
                assert ours[name][k] == pytest.approx(float(value), rel=1e-12, abs=1e-9), name
                checked += 1
    assert checked >= 64 * sum(len(m.signals) for m in db.messages if m.length <= 8) * 0.95


@settings(max_examples=60, deadline=None)
@given(
    angle=st.lists(st.floats(-1400, 1400), min_size=1, max_size=20),
    wheel=st.lists(st.floats(0, 200), min_size=1, max_size=20),
)
def test_encode_then_decode_gives_the_quantised_values(
    angle: list[float], wheel: list[float]
) -> None:
    db = load_dbc(dbc_path())
    a = np.asarray(angle)
    coarse = np.round(a / 1.5) * 1.5
    payload = encode_signals(db, "STEER_ANGLE_SENSOR", {"STEER_ANGLE": coarse})
    frames = CanFrames.from_arrays(np.arange(len(a)), np.full(len(a), 37), payload)
    _, values = decode_signals(db, frames, "STEER_ANGLE_SENSOR", ["STEER_ANGLE"])
    np.testing.assert_allclose(values["STEER_ANGLE"], coarse, atol=1e-9)
    w = np.asarray(wheel)
    payload = encode_signals(db, "WHEEL_SPEEDS", {"WHEEL_SPEED_FL": w})
    frames = CanFrames.from_arrays(np.arange(len(w)), np.full(len(w), 170), payload)
    _, values = decode_signals(db, frames, "WHEEL_SPEEDS", ["WHEEL_SPEED_FL"])
    np.testing.assert_allclose(values["WHEEL_SPEED_FL"], w, atol=0.005 + 1e-9)


def test_multiplexed_signal_is_nan_where_another_set_is_selected(tmp_path: Path) -> None:
    dbc = tmp_path / "mux.dbc"
    dbc.write_text(
        'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n'
        "BO_ 256 MUXED: 8 A\n"
        ' SG_ PAGE M : 0|8@1+ (1,0) [0|255] "" A\n'
        ' SG_ TEMP m1 : 8|8@1+ (1,-40) [0|255] "C" A\n'
        ' SG_ VOLT m2 : 8|8@1+ (0.1,0) [0|25] "V" A\n'
    )
    db = load_dbc(dbc)
    frames = CanFrames.from_arrays([0, 1], [256, 256], [bytes([1, 60]), bytes([2, 120])])
    _, values = decode_signals(db, frames, "MUXED", ["TEMP", "VOLT"])
    assert values["TEMP"][0] == 20.0 and np.isnan(values["TEMP"][1])
    assert np.isnan(values["VOLT"][0]) and values["VOLT"][1] == pytest.approx(12.0)
