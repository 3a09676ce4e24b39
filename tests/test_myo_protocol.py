"""Golden bytes of every Myo command and payload, and a parser that no byte string crashes."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.myo import protocol as p
from edge.errors import ProtocolError

# --------------------------------------------------------------------------- UUIDs


def test_uuids_follow_the_myo_base_and_sig_base() -> None:
    assert p.CONTROL_SERVICE == "d5060001-a904-deb9-4748-2c7f4a124842"
    assert p.COMMAND == "d5060401-a904-deb9-4748-2c7f4a124842"
    assert p.EMG_DATA == (
        "d5060105-a904-deb9-4748-2c7f4a124842",
        "d5060205-a904-deb9-4748-2c7f4a124842",
        "d5060305-a904-deb9-4748-2c7f4a124842",
        "d5060405-a904-deb9-4748-2c7f4a124842",
    )
    assert p.EMG_FV == "d5060104-a904-deb9-4748-2c7f4a124842"
    assert p.IMU_DATA == "d5060402-a904-deb9-4748-2c7f4a124842"
    assert p.CLASSIFIER_EVENT == "d5060103-a904-deb9-4748-2c7f4a124842"
    assert p.BATTERY_LEVEL == "00002a19-0000-1000-8000-00805f9b34fb"
    with pytest.raises(ValueError, match="0..0xFFFF"):
        p.myo_uuid(0x10000)


# --------------------------------------------------------------------------- commands

COMMANDS: list[tuple[str, Callable[..., bytes], tuple[Any, ...], str]] = [
    ("set_mode raw+imu", p.encode_set_mode, (p.EmgMode.RAW, p.ImuMode.DATA, 0), "0103030100"),
    ("set_mode smoothed", p.encode_set_mode, (p.EmgMode.SMOOTHED, p.ImuMode.NONE, 0),
     "0103010000"),
    ("set_mode filtered+all+classifier", p.encode_set_mode, (2, 3, 1), "0103020301"),
    ("vibrate short", p.encode_vibrate, (p.VibrationType.SHORT,), "030101"),
    ("vibrate long", p.encode_vibrate, (3,), "030103"),
    ("deep_sleep", p.encode_deep_sleep, (), "0400"),
    ("led", p.encode_led, ((255, 0, 0), (0, 0x80, 255)), "0606" "ff0000" "0080ff"),
    ("vibrate2", p.encode_vibrate2, ([(1000, 255), (500, 128)],),
     "0712" "e803ff" "f40180" "000000" "000000" "000000" "000000"),
    ("set_sleep_mode never", p.encode_set_sleep_mode, (p.SleepMode.NEVER_SLEEP,), "090101"),
    ("set_sleep_mode normal", p.encode_set_sleep_mode, (0,), "090100"),
    ("unlock hold", p.encode_unlock, (p.UnlockType.HOLD,), "0a0102"),
    ("unlock lock", p.encode_unlock, (0,), "0a0100"),
    ("user_action", p.encode_user_action, (), "0b0100"),
]


@pytest.mark.parametrize("what,encoder,args,golden", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_command_golden_bytes(what: str, encoder: Callable[..., bytes], args: tuple[Any, ...],
                              golden: str) -> None:
    wire = encoder(*args)
    assert wire == bytes.fromhex(golden)
    # the simulator's side decodes exactly what the driver sends
    record = p.parse_command(wire)
    assert record.payload == wire[2:]
    assert record.command == wire[0]


@pytest.mark.parametrize("wire,message", [
    ("", "at least 2"),
    ("01", "at least 2"),
    ("ff00", "unknown Myo command id 0xff"),
    ("010303", "declares 3 payload bytes but carries 1"),
    ("01020300", "needs 3 payload bytes, got 2"),
    ("040100", "needs 0 payload bytes, got 1"),
])
def test_bad_command_writes_are_rejected_with_the_reason(wire: str, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        p.parse_command(bytes.fromhex(wire))


@pytest.mark.parametrize("call", [
    lambda: p.encode_set_mode(256),
    lambda: p.encode_vibrate(-1),
    lambda: p.encode_led((1, 2), (3, 4, 5)),
    lambda: p.encode_vibrate2([(0, 0)] * 7),
    lambda: p.encode_vibrate2([(70000, 1)]),
])
def test_encoders_refuse_out_of_range_values(call: Callable[[], bytes]) -> None:
    with pytest.raises(ValueError):
        call()


# --------------------------------------------------------------------------- payloads

PAYLOADS: list[tuple[str, Callable[[bytes], Any], str, Any]] = [
    ("emg", p.parse_emg, "00017f80ff0afb05" "0102030405060708",
     p.EmgPair((0, 1, 127, -128, -1, 10, -5, 5), (1, 2, 3, 4, 5, 6, 7, 8))),
    ("fv", p.parse_smoothed, "0100020003000400050006000700ffff" "01",
     p.SmoothedEmg((1, 2, 3, 4, 5, 6, 7, 65535), 1)),
    ("imu", p.parse_imu, "0040000000000000" "000800000000" "10000000e0ff",
     p.ImuSample((1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 0.0, -2.0))),
    ("imu negative quaternion", p.parse_imu, "00e0" "00e0" "0020" "0020" "00f8" "0000" "0004"
     "0000" "0100" "ffff",
     p.ImuSample((-0.5, -0.5, 0.5, 0.5), (-1.0, 0.0, 0.5), (0.0, 1 / 16, -1 / 16))),
    ("firmware version", p.parse_firmware_version, "01000500b2070200",
     p.FirmwareVersion(1, 5, 1970, 2)),
    ("firmware info", p.parse_firmware_info,
     "6f794d50efc4" "0500" "00" "00" "00" "00" "01" "00000000000000",
     p.FirmwareInfo(bytes.fromhex("6f794d50efc4"), 5, 0, 0, False, False, 1)),
    ("classifier pose fist", p.parse_classifier_event, "030100000000",
     p.ClassifierEvent(3, bytes.fromhex("0100000000"))),
    ("classifier arm synced", p.parse_classifier_event, "010101000000",
     p.ClassifierEvent(1, bytes.fromhex("0101000000"))),
    ("motion tap", p.parse_motion_event, "000102", p.MotionEvent(0, 1, 2)),
    ("battery", p.parse_battery, "57", p.Battery(87)),
]


@pytest.mark.parametrize("what,parser,golden,expected", PAYLOADS, ids=[x[0] for x in PAYLOADS])
def test_payload_golden_bytes(what: str, parser: Callable[[bytes], Any], golden: str,
                              expected: Any) -> None:
    assert parser(bytes.fromhex(golden)) == expected


def test_simulator_encoders_emit_exactly_the_golden_bytes() -> None:
    """The simulator builds its notifications with these; they must match the captures."""
    golden = {name: bytes.fromhex(hx) for name, _, hx, _ in PAYLOADS}
    assert p.encode_emg((0, 1, 127, -128, -1, 10, -5, 5), range(1, 9)) == golden["emg"]
    assert p.encode_smoothed((1, 2, 3, 4, 5, 6, 7, 65535), 1) == golden["fv"]
    assert p.encode_imu((1, 0, 0, 0), (1, 0, 0), (1, 0, -2)) == golden["imu"]
    assert p.encode_firmware_version(p.FirmwareVersion(1, 5, 1970, 2)) == golden[
        "firmware version"]
    info = p.parse_firmware_info(golden["firmware info"])
    assert p.encode_firmware_info(info) == golden["firmware info"]
    assert info.address == "C4:EF:50:4D:79:6F"
    assert p.encode_classifier_event(p.ClassifierEventType.POSE, b"\x01\x00") == golden[
        "classifier pose fist"]
    assert p.encode_motion_event(0, 1, 2) == golden["motion tap"]
    assert p.encode_battery(87) == golden["battery"]


def test_derived_fields() -> None:
    assert str(p.FirmwareVersion(1, 5, 1970, 2)) == "1.5.1970 RevD"
    assert p.parse_classifier_event(bytes.fromhex("030100000000")).pose == p.Pose.FIST
    assert p.parse_classifier_event(bytes.fromhex("010101000000")).pose is None
    sample = p.parse_imu(bytes.fromhex("0040000000000000000800000000" "10000000e0ff"))
    assert sample.as_row() == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, -2.0)


@pytest.mark.parametrize("parser,data,message", [
    (p.parse_emg, bytes(15), "EMG payload is 15 bytes"),
    (p.parse_emg, bytes(17), "EMG payload is 17 bytes"),
    (p.parse_smoothed, bytes(16), "smoothed EMG .FV. payload is 16 bytes"),
    (p.parse_imu, bytes(19), "IMU payload is 19 bytes"),
    (p.parse_firmware_version, bytes(7), "firmware version payload is 7 bytes"),
    (p.parse_firmware_info, bytes(8), "firmware info payload is 8 bytes"),
    (p.parse_classifier_event, b"", "classifier event payload is 0 bytes"),
    (p.parse_classifier_event, bytes(7), "classifier event payload is 7 bytes"),
    (p.parse_motion_event, bytes(2), "motion event payload is 2 bytes"),
    (p.parse_battery, b"", "battery level payload is 0 bytes"),
    (p.parse_battery, b"\x65", "battery level 101 % is above 100"),
])
def test_malformed_payloads_raise_protocol_error_naming_the_length(
        parser: Callable[[bytes], Any], data: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        parser(data)


ALL_PARSERS = [p.parse_emg, p.parse_smoothed, p.parse_imu, p.parse_firmware_version,
               p.parse_firmware_info, p.parse_classifier_event, p.parse_motion_event,
               p.parse_battery, p.parse_command]


@given(st.binary(max_size=40))
def test_no_byte_string_crashes_a_parser(data: bytes) -> None:
    for parser in ALL_PARSERS:
        try:
            parser(data)
        except ProtocolError:
            pass  # the one allowed outcome besides a parsed record


@given(st.lists(st.integers(-128, 127), min_size=16, max_size=16))
def test_emg_round_trips_through_the_wire(values: list[int]) -> None:
    pair = p.parse_emg(p.encode_emg(values[:8], values[8:]))
    assert list(pair.sample1) + list(pair.sample2) == values


@given(st.lists(st.integers(0, 65535), min_size=8, max_size=8), st.integers(0, 255))
def test_smoothed_round_trips_through_the_wire(values: list[int], moving: int) -> None:
    fv = p.parse_smoothed(p.encode_smoothed(values, moving))
    assert list(fv.values) == values and fv.moving == moving


def test_emg_encoder_refuses_values_outside_int8() -> None:
    with pytest.raises(ValueError, match="int8"):
        p.encode_emg([128] + [0] * 7, [0] * 8)


def test_emg_mode_names() -> None:
    assert p.EmgMode.from_name("smoothed") == p.EmgMode.SMOOTHED
    with pytest.raises(ValueError, match="none, smoothed, filtered, raw"):
        p.EmgMode.from_name("fast")


@given(st.binary(min_size=16, max_size=16), st.binary(min_size=20, max_size=20))
def test_parsing_into_rows_gives_the_parsers_values(emg: bytes, imu: bytes) -> None:
    """The driver's per-notification path fills preallocated rows: same values as the
    parsers that build records (the IMU scales are powers of two, so exactly)."""
    pair = np.zeros((2, 8), np.int16)
    p.parse_emg_into(emg, pair)
    parsed = p.parse_emg(emg)
    assert pair.tolist() == [list(parsed.sample1), list(parsed.sample2)]
    row = np.zeros((1, 10), np.float32)
    p.parse_imu_into(imu, row)
    assert np.array_equal(row[0], np.array(p.parse_imu(imu).as_row(), np.float32))


def test_parsing_into_rows_refuses_a_wrong_length() -> None:
    with pytest.raises(ProtocolError, match="EMG payload is 15 bytes"):
        p.parse_emg_into(bytes(15), np.zeros((2, 8), np.int16))
    with pytest.raises(ProtocolError, match="IMU payload is 21 bytes"):
        p.parse_imu_into(bytes(21), np.zeros((1, 10), np.float32))
