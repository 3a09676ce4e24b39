"""The sensor seam (``edge.sensor``): the shared state enum, the ABC's state machinery and the
registry that the profile's ``[sensor] kind`` selects from."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import pytest

from app.profile import profile_from_dict
from drivers.myo import MyoSensorConfig, open_myo
from drivers.myo.driver import MyoDriver
from edge.errors import ConfigError
from edge.sensor import (
    KindOnly,
    Sensor,
    SensorState,
    register_sensor,
    sensor_config_type,
    sensor_factory,
    sensor_kinds,
    unregister_sensor,
)

WAIT_S = 10.0  # upper bound for another thread; never a speed assertion


class ManualSensor(Sensor):
    """A sensor whose state the test sets; start/stop only move the state."""

    kind = "manual"

    def start(self, timeout_s: float = 20.0) -> None:
        self._set_state(SensorState.STREAMING)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._set_state(SensorState.DISCONNECTED)

    def stats(self) -> dict[str, Any]:
        return {"state": self.state}


def test_states_are_strings_for_old_callers_and_messages() -> None:
    assert SensorState.STREAMING == "streaming"
    assert str(SensorState.STALLED) == "stalled" and f"{SensorState.CONNECTING}" == "connecting"
    assert SensorState("disconnected") is SensorState.DISCONNECTED
    with pytest.raises(ValueError):
        SensorState("asleep")


def test_listeners_hear_each_change_once_and_healthy_follows_streaming() -> None:
    s = ManualSensor()
    seen: list[tuple[SensorState, SensorState]] = []
    s.add_state_listener(lambda old, new: seen.append((old, new)))
    assert s.state is SensorState.DISCONNECTED and not s.healthy
    with s:
        assert s.healthy
        s._set_state(SensorState.STREAMING)  # no change: no call
        s._set_state(SensorState.STALLED)
        assert not s.healthy
    assert seen == [("disconnected", "streaming"), ("streaming", "stalled"),
                    ("stalled", "disconnected")]


def test_wait_for_state_wakes_on_a_change_from_another_thread() -> None:
    s = ManualSensor()
    threading.Timer(0.05, s.start).start()
    assert s.wait_for_state("streaming", WAIT_S)
    assert not s.wait_for_state(SensorState.STALLED, 0.01)  # not there: False after the wait


@dataclass(frozen=True)
class ManualConfig:
    kind: str = "manual"
    gain: float = 1.0


def test_registry_builds_by_kind_and_knows_the_section_type() -> None:
    register_sensor("manual", ManualSensor, ManualConfig)
    try:
        assert "manual" in sensor_kinds() and "myo" in sensor_kinds()
        assert sensor_factory("manual") is ManualSensor
        assert sensor_config_type("manual") is ManualConfig
        register_sensor("manual", ManualSensor, ManualConfig)  # the same again is harmless
        with pytest.raises(ConfigError, match="already registered"):
            register_sensor("manual", lambda: ManualSensor())
        profile = profile_from_dict({"model": {"manifest": "m.json"},
                                     "sensor": {"kind": "manual", "gain": 2.5}})
        assert profile.sensor == ManualConfig(gain=2.5)
        with pytest.raises(ConfigError, match=r"sensor\.gian"):
            profile_from_dict({"model": {"manifest": "m.json"},
                               "sensor": {"kind": "manual", "gian": 2.5}})
    finally:
        unregister_sensor("manual")
    with pytest.raises(ConfigError, match="unknown sensor kind 'manual'; known kinds: .*myo"):
        sensor_factory("manual")


def test_a_kind_without_a_section_type_takes_only_kind() -> None:
    register_sensor("bare", ManualSensor)
    try:
        assert sensor_config_type("bare") is KindOnly
        with pytest.raises(ConfigError, match="sensor.rate"):
            profile_from_dict({"model": {"manifest": "m.json"},
                               "sensor": {"kind": "bare", "rate": 3}})
    finally:
        unregister_sensor("bare")


def test_myo_is_the_default_kind_and_its_driver_is_a_sensor() -> None:
    profile = profile_from_dict({"model": {"manifest": "m.json"}, "sensor": {"mode": "raw"}})
    assert isinstance(profile.sensor, MyoSensorConfig) and profile.sensor.kind == "myo"
    assert sensor_factory("myo") is open_myo and sensor_config_type("myo") is MyoSensorConfig
    assert issubclass(MyoDriver, Sensor) and MyoDriver.kind == "myo"
