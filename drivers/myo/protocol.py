"""The Myo armband's GATT protocol as pure functions: UUIDs, command encoders, payload parsers.

Nothing here does I/O or keeps state. The driver parses what arrives with these functions and
the simulator (``firmware_sim.myo``) builds what it sends with the ``encode_*`` functions, so
the parser never knows which of the two it talks to. Layouts follow
``../shared/reference/myo-ble.md``; every multi-byte field is little-endian.

Every parser raises :class:`edge.errors.ProtocolError` naming the characteristic, the length
or value it got and what it expected; nothing else escapes them for any input bytes.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from edge.errors import ProtocolError

# --------------------------------------------------------------------------- UUIDs

_BASE = "d506{:04x}-a904-deb9-4748-2c7f4a124842"


def myo_uuid(short: int) -> str:
    """The full 128-bit UUID string (lower case) of a Myo short id such as 0x0105."""
    if not 0 <= short <= 0xFFFF:
        raise ValueError(f"Myo short id must be 0..0xFFFF, got {short:#x}")
    return _BASE.format(short)


def sig_uuid(short: int) -> str:
    """The full UUID string of a Bluetooth SIG 16-bit id such as 0x2A19."""
    return f"{short:08x}-0000-1000-8000-00805f9b34fb"


CONTROL_SERVICE = myo_uuid(0x0001)  # advertised by every armband: what a scan looks for
FIRMWARE_INFO = myo_uuid(0x0101)
FIRMWARE_VERSION = myo_uuid(0x0201)
COMMAND = myo_uuid(0x0401)
IMU_SERVICE = myo_uuid(0x0002)
IMU_DATA = myo_uuid(0x0402)
MOTION_EVENT = myo_uuid(0x0502)
CLASSIFIER_SERVICE = myo_uuid(0x0003)
CLASSIFIER_EVENT = myo_uuid(0x0103)
# The smoothed characteristic is not in myohw.h; armbands put it in a service 0x0004.
FV_SERVICE = myo_uuid(0x0004)
EMG_FV = myo_uuid(0x0104)
EMG_SERVICE = myo_uuid(0x0005)
EMG_DATA = (myo_uuid(0x0105), myo_uuid(0x0205), myo_uuid(0x0305), myo_uuid(0x0405))
BATTERY_SERVICE = sig_uuid(0x180F)
BATTERY_LEVEL = sig_uuid(0x2A19)
DEVICE_NAME = sig_uuid(0x2A00)

EMG_RATE_HZ = 200  # raw and filtered modes
FV_RATE_HZ = 50  # smoothed mode
IMU_RATE_HZ = 50
EMG_CHANNELS = 8
EMG_PAYLOAD_LEN = 16
FV_PAYLOAD_LEN = 17
IMU_PAYLOAD_LEN = 20
FIRMWARE_VERSION_LEN = 8
FIRMWARE_INFO_LEN = 20

# Fixed-point scales of the IMU payload (myohw.h MYOHW_*_SCALE).
ORIENTATION_SCALE = 16384.0
ACCELEROMETER_SCALE = 2048.0
GYROSCOPE_SCALE = 16.0


# --------------------------------------------------------------------------- enums


class EmgMode(enum.IntEnum):
    """``set_mode`` EMG byte."""

    NONE = 0
    SMOOTHED = 1  # about 50 Hz on 0x0104, rectified and filtered, <8H B
    FILTERED = 2  # 200 Hz on EMG0..3, not rectified
    RAW = 3  # 200 Hz on EMG0..3, unfiltered

    @classmethod
    def from_name(cls, name: str) -> EmgMode:
        """``"raw"``, ``"filtered"``, ``"smoothed"`` or ``"none"``; ConfigError-like ValueError."""
        try:
            return cls[name.upper()]
        except KeyError:
            allowed = ", ".join(m.name.lower() for m in cls)
            raise ValueError(f"EMG mode {name!r} is not one of {allowed}") from None


class ImuMode(enum.IntEnum):
    NONE = 0
    DATA = 1
    EVENTS = 2
    ALL = 3
    RAW = 4


class ClassifierMode(enum.IntEnum):
    DISABLED = 0
    ENABLED = 1


class SleepMode(enum.IntEnum):
    NORMAL = 0  # sleeps after about 30 s without motion
    NEVER_SLEEP = 1


class VibrationType(enum.IntEnum):
    NONE = 0
    SHORT = 1
    MEDIUM = 2
    LONG = 3


class UnlockType(enum.IntEnum):
    LOCK = 0
    TIMED = 1
    HOLD = 2


class Command(enum.IntEnum):
    SET_MODE = 0x01
    VIBRATE = 0x03
    DEEP_SLEEP = 0x04
    LED = 0x06
    VIBRATE2 = 0x07
    SET_SLEEP_MODE = 0x09
    UNLOCK = 0x0A
    USER_ACTION = 0x0B


class ClassifierEventType(enum.IntEnum):
    ARM_SYNCED = 1
    ARM_UNSYNCED = 2
    POSE = 3
    UNLOCKED = 4
    LOCKED = 5
    SYNC_FAILED = 6


class Pose(enum.IntEnum):
    REST = 0
    FIST = 1
    WAVE_IN = 2
    WAVE_OUT = 3
    FINGERS_SPREAD = 4
    DOUBLE_TAP = 5
    UNKNOWN = 0xFFFF


# --------------------------------------------------------------------------- commands


def _u8(name: str, value: int) -> int:
    if not isinstance(value, int) or not 0 <= value <= 0xFF:
        raise ValueError(f"{name} must be an integer 0..255, got {value!r}")
    return value


def _command(cmd: Command, payload: bytes) -> bytes:
    return bytes((cmd, len(payload))) + payload


def encode_set_mode(
    emg: EmgMode | int, imu: ImuMode | int = ImuMode.NONE, classifier: ClassifierMode | int = 0
) -> bytes:
    """``01 03 emg imu classifier``."""
    payload = (_u8("emg mode", int(emg)), _u8("imu mode", int(imu)),
               _u8("classifier", int(classifier)))
    return _command(Command.SET_MODE, bytes(payload))


def encode_vibrate(kind: VibrationType | int) -> bytes:
    """``03 01 t``: 0 none, 1 short, 2 medium, 3 long."""
    return _command(Command.VIBRATE, bytes((_u8("vibration type", int(kind)),)))


def encode_deep_sleep() -> bytes:
    """``04 00``: the armband sleeps until it is plugged in to charge."""
    return _command(Command.DEEP_SLEEP, b"")


def encode_led(logo: Sequence[int], bar: Sequence[int]) -> bytes:
    """``06 06 r g b r g b``: logo colour, then bar colour."""
    if len(logo) != 3 or len(bar) != 3:
        raise ValueError(f"LED colours are (r, g, b) triples, got logo={logo!r} bar={bar!r}")
    return _command(Command.LED, bytes(_u8("LED component", int(c)) for c in (*logo, *bar)))


def encode_vibrate2(steps: Sequence[tuple[int, int]]) -> bytes:
    """``07 12`` + 6 x (uint16 duration ms, uint8 strength); fewer steps are padded with zeros."""
    if len(steps) > 6:
        raise ValueError(f"vibrate2 takes at most 6 steps, got {len(steps)}")
    payload = bytearray()
    for duration_ms, strength in list(steps) + [(0, 0)] * (6 - len(steps)):
        if not 0 <= duration_ms <= 0xFFFF:
            raise ValueError(f"vibrate2 step duration must be 0..65535 ms, got {duration_ms}")
        payload += struct.pack("<HB", duration_ms, _u8("vibrate2 strength", strength))
    return _command(Command.VIBRATE2, bytes(payload))


def encode_set_sleep_mode(mode: SleepMode | int) -> bytes:
    """``09 01 m``: 0 normal (sleeps after ~30 s still), 1 never sleep."""
    return _command(Command.SET_SLEEP_MODE, bytes((_u8("sleep mode", int(mode)),)))


def encode_unlock(kind: UnlockType | int) -> bytes:
    """``0a 01 t``: 0 lock, 1 timed, 2 hold."""
    return _command(Command.UNLOCK, bytes((_u8("unlock type", int(kind)),)))


def encode_user_action(kind: int = 0) -> bytes:
    """``0b 01 00``: a single user action (the only type defined)."""
    return _command(Command.USER_ACTION, bytes((_u8("user action type", kind),)))


@dataclass(frozen=True)
class CommandRecord:
    """A command as the armband sees it: its id and the payload after the length byte."""

    command: Command
    payload: bytes


_COMMAND_PAYLOAD_LEN = {
    Command.SET_MODE: 3,
    Command.VIBRATE: 1,
    Command.DEEP_SLEEP: 0,
    Command.LED: 6,
    Command.VIBRATE2: 18,
    Command.SET_SLEEP_MODE: 1,
    Command.UNLOCK: 1,
    Command.USER_ACTION: 1,
}


def parse_command(data: bytes) -> CommandRecord:
    """Decode a write to the command characteristic (the simulator's side)."""
    if len(data) < 2:
        raise ProtocolError(f"command write of {len(data)} bytes; needs at least 2 (id, length)")
    try:
        cmd = Command(data[0])
    except ValueError:
        raise ProtocolError(f"unknown Myo command id {data[0]:#04x}") from None
    length = data[1]
    if length != len(data) - 2:
        raise ProtocolError(
            f"command {cmd.name} declares {length} payload bytes but carries {len(data) - 2}"
        )
    if length != _COMMAND_PAYLOAD_LEN[cmd]:
        raise ProtocolError(
            f"command {cmd.name} needs {_COMMAND_PAYLOAD_LEN[cmd]} payload bytes, got {length}"
        )
    return CommandRecord(cmd, bytes(data[2:]))


# --------------------------------------------------------------------------- payloads


@dataclass(frozen=True)
class EmgPair:
    """One EMG0..3 notification: two consecutive 200 Hz samples of 8 int8 channels."""

    sample1: tuple[int, ...]
    sample2: tuple[int, ...]


@dataclass(frozen=True)
class SmoothedEmg:
    """One FV notification (smoothed mode, ~50 Hz): 8 uint16 amplitudes and a moving mask."""

    values: tuple[int, ...]
    moving: int


@dataclass(frozen=True)
class ImuSample:
    """One IMU notification, scaled: unit quaternion (w, x, y, z), acceleration in g,
    angular rate in deg/s."""

    quaternion: tuple[float, float, float, float]
    accelerometer: tuple[float, float, float]
    gyroscope: tuple[float, float, float]

    def as_row(self) -> tuple[float, ...]:
        """The 10 values in the IMU ring's column order."""
        return (*self.quaternion, *self.accelerometer, *self.gyroscope)


@dataclass(frozen=True)
class FirmwareVersion:
    major: int
    minor: int
    patch: int
    hardware_rev: int

    def __str__(self) -> str:
        rev = {1: "RevC", 2: "RevD"}.get(self.hardware_rev, f"rev{self.hardware_rev}")
        return f"{self.major}.{self.minor}.{self.patch} {rev}"


@dataclass(frozen=True)
class FirmwareInfo:
    """The 20-byte firmware info; ``serial`` is the device address, byte-reversed."""

    serial: bytes
    unlock_pose: int
    active_classifier_type: int
    active_classifier_index: int
    has_custom_classifier: bool
    stream_indicating: bool
    sku: int

    @property
    def address(self) -> str:
        """The serial as a Bluetooth address string (most significant byte first)."""
        return ":".join(f"{b:02X}" for b in reversed(self.serial))


@dataclass(frozen=True)
class ClassifierEvent:
    """A classifier indication: its type and the type-specific bytes after it."""

    type: int
    data: bytes

    @property
    def pose(self) -> int | None:
        """The pose id (uint16) of a POSE event, else None."""
        if self.type == ClassifierEventType.POSE and len(self.data) >= 2:
            return int.from_bytes(self.data[:2], "little")
        return None


@dataclass(frozen=True)
class MotionEvent:
    """A motion indication: type (0 tap), direction, count."""

    type: int
    direction: int
    count: int


@dataclass(frozen=True)
class Battery:
    percent: int


def _need(what: str, data: bytes, length: int) -> None:
    if len(data) != length:
        raise ProtocolError(
            f"{what} payload is {len(data)} bytes ({bytes(data[:24]).hex()}); expected {length}"
        )


_EMG_STRUCT = struct.Struct("<16b")
_FV_STRUCT = struct.Struct("<8HB")
_IMU_STRUCT = struct.Struct("<10h")
_FW_STRUCT = struct.Struct("<4H")
_FWINFO_STRUCT = struct.Struct("<6sHBBBBB7s")


def parse_emg(data: bytes) -> EmgPair:
    """Parse an EMG0..3 notification (16 bytes, two samples of 8 x int8)."""
    _need("EMG", data, EMG_PAYLOAD_LEN)
    values = _EMG_STRUCT.unpack(data)
    return EmgPair(values[:8], values[8:])


def parse_emg_into(data: bytes, out: np.ndarray) -> None:
    """Parse an EMG0..3 notification straight into ``out`` (2 x 8, any integer dtype that
    holds int8): the per-notification path of a 200 Hz stream, no per-sample objects."""
    _need("EMG", data, EMG_PAYLOAD_LEN)
    out[...] = np.frombuffer(data, np.int8).reshape(2, EMG_CHANNELS)


# The IMU's fixed-point scales in ring column order; powers of two, so the float32 products
# equal parse_imu's quotients exactly.
_IMU_SCALES = np.array([1 / ORIENTATION_SCALE] * 4 + [1 / ACCELEROMETER_SCALE] * 3
                       + [1 / GYROSCOPE_SCALE] * 3, np.float32)


def parse_imu_into(data: bytes, out: np.ndarray) -> None:
    """Parse an IMU notification straight into ``out`` (10 float32, ring column order)."""
    _need("IMU", data, IMU_PAYLOAD_LEN)
    np.multiply(np.frombuffer(data, "<i2"), _IMU_SCALES, out=out.reshape(10))


def parse_smoothed(data: bytes) -> SmoothedEmg:
    """Parse an FV notification (17 bytes, ``<8H B``)."""
    _need("smoothed EMG (FV)", data, FV_PAYLOAD_LEN)
    values = _FV_STRUCT.unpack(data)
    return SmoothedEmg(values[:8], values[8])


def parse_imu(data: bytes) -> ImuSample:
    """Parse an IMU notification (20 bytes, ``<10h``) and apply the fixed-point scales."""
    _need("IMU", data, IMU_PAYLOAD_LEN)
    v = _IMU_STRUCT.unpack(data)
    q = (v[0] / ORIENTATION_SCALE, v[1] / ORIENTATION_SCALE, v[2] / ORIENTATION_SCALE,
         v[3] / ORIENTATION_SCALE)
    acc = (v[4] / ACCELEROMETER_SCALE, v[5] / ACCELEROMETER_SCALE, v[6] / ACCELEROMETER_SCALE)
    gyro = (v[7] / GYROSCOPE_SCALE, v[8] / GYROSCOPE_SCALE, v[9] / GYROSCOPE_SCALE)
    return ImuSample(q, acc, gyro)


def parse_firmware_version(data: bytes) -> FirmwareVersion:
    """Parse the firmware version (8 bytes, ``<4H``)."""
    _need("firmware version", data, FIRMWARE_VERSION_LEN)
    return FirmwareVersion(*_FW_STRUCT.unpack(data))


def parse_firmware_info(data: bytes) -> FirmwareInfo:
    """Parse the firmware info (20 bytes)."""
    _need("firmware info", data, FIRMWARE_INFO_LEN)
    serial, pose, ctype, cindex, custom, indicating, sku, _reserved = _FWINFO_STRUCT.unpack(data)
    return FirmwareInfo(serial, pose, ctype, cindex, bool(custom), bool(indicating), sku)


def parse_classifier_event(data: bytes) -> ClassifierEvent:
    """Parse a classifier indication (real armbands send 6 bytes; 1..6 accepted)."""
    if not 1 <= len(data) <= 6:
        raise ProtocolError(
            f"classifier event payload is {len(data)} bytes; expected 1..6 (real armbands send 6)"
        )
    return ClassifierEvent(data[0], bytes(data[1:]))


def parse_motion_event(data: bytes) -> MotionEvent:
    """Parse a motion indication (3 bytes: type, direction, count)."""
    _need("motion event", data, 3)
    return MotionEvent(data[0], data[1], data[2])


def parse_battery(data: bytes) -> Battery:
    """Parse the standard battery level (1 byte, percent 0..100)."""
    _need("battery level", data, 1)
    if data[0] > 100:
        raise ProtocolError(f"battery level {data[0]} % is above 100")
    return Battery(data[0])


# --------------------------------------------------------------------------- payload encoders
# The simulator sends exactly these bytes.


def encode_emg(sample1: Sequence[int], sample2: Sequence[int]) -> bytes:
    """Two samples of 8 values in -128..127 -> 16 bytes."""
    if len(sample1) != EMG_CHANNELS or len(sample2) != EMG_CHANNELS:
        raise ValueError(f"EMG samples have 8 channels, got {len(sample1)} and {len(sample2)}")
    try:
        return _EMG_STRUCT.pack(*(int(v) for v in sample1), *(int(v) for v in sample2))
    except struct.error:
        raise ValueError(
            f"EMG values must be int8 (-128..127), got {list(sample1)} {list(sample2)}"
        ) from None


def encode_smoothed(values: Sequence[int], moving: int = 0) -> bytes:
    """8 values in 0..65535 and the moving mask -> 17 bytes."""
    if len(values) != EMG_CHANNELS:
        raise ValueError(f"smoothed EMG has 8 channels, got {len(values)}")
    try:
        return _FV_STRUCT.pack(*(int(v) for v in values), moving)
    except struct.error:
        raise ValueError(f"smoothed values must be uint16, got {list(values)}") from None


def encode_imu_raw(values: Sequence[int]) -> bytes:
    """10 fixed-point int16 values (quaternion x16384, accel x2048, gyro x16) -> 20 bytes."""
    if len(values) != 10:
        raise ValueError(f"IMU payload has 10 values, got {len(values)}")
    try:
        return _IMU_STRUCT.pack(*(int(v) for v in values))
    except struct.error:
        raise ValueError(f"IMU values must be int16, got {list(values)}") from None


def encode_imu(
    quaternion: Sequence[float], accelerometer: Sequence[float], gyroscope: Sequence[float]
) -> bytes:
    """Scaled IMU values -> 20 bytes (rounded to the fixed point, clipped to int16)."""

    def fx(v: float, scale: float) -> int:
        return max(-32768, min(32767, round(v * scale)))

    return encode_imu_raw(
        [fx(v, ORIENTATION_SCALE) for v in quaternion]
        + [fx(v, ACCELEROMETER_SCALE) for v in accelerometer]
        + [fx(v, GYROSCOPE_SCALE) for v in gyroscope]
    )


def encode_firmware_version(version: FirmwareVersion) -> bytes:
    return _FW_STRUCT.pack(version.major, version.minor, version.patch, version.hardware_rev)


def encode_firmware_info(info: FirmwareInfo) -> bytes:
    if len(info.serial) != 6:
        raise ValueError(f"firmware info serial is 6 bytes, got {len(info.serial)}")
    return _FWINFO_STRUCT.pack(
        info.serial,
        info.unlock_pose,
        info.active_classifier_type,
        info.active_classifier_index,
        int(info.has_custom_classifier),
        int(info.stream_indicating),
        info.sku,
        bytes(7),
    )


def encode_classifier_event(kind: int, data: bytes = b"") -> bytes:
    """Type + type-specific bytes, zero-padded to the 6 bytes real armbands send."""
    if len(data) > 5:
        raise ValueError(f"classifier event data is at most 5 bytes, got {len(data)}")
    return bytes((_u8("classifier event type", kind),)) + data + bytes(5 - len(data))


def encode_motion_event(kind: int, direction: int, count: int) -> bytes:
    return bytes((_u8("motion type", kind), _u8("direction", direction), _u8("count", count)))


def encode_battery(percent: int) -> bytes:
    if not 0 <= percent <= 100:
        raise ValueError(f"battery level must be 0..100 %, got {percent}")
    return bytes((percent,))
