"""The sensor seam: one interface and one state vocabulary for every sensor, and a registry.

A sensor (the Myo armband, a camera, a synthetic source in tests) is started and stopped from
the application layer, reports one of the ``SensorState`` values, tells listeners when that
changes and counts what it saw in ``stats()``. What it produces goes into a sink the core
defines: rows of samples into an ``edge.ringbuffer.SampleRing`` (EMG, IMU) or whole frames into
an ``edge.frames.LatestFrame`` slot (cameras). The pipeline reads those sinks and never knows
which device filled them.

The registry maps the profile's ``[sensor] kind`` to a factory and, optionally, the dataclass
of the kind's own ``[sensor]`` section (the profile loader builds the table with it). The
core registers nothing:
drivers register their kinds (``drivers.myo`` registers ``myo``) and the application layer
imports the drivers it wires, so ``edge/`` never imports a device.
"""

from __future__ import annotations

import enum
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from edge.errors import ConfigError


class SensorState(str, enum.Enum):
    """Where a sensor is. A ``str`` enum, so ``state == "streaming"`` also holds."""

    DISCONNECTED = "disconnected"  # not started, stopped, or the link is down
    CONNECTING = "connecting"      # starting, or reconnecting after a loss
    STREAMING = "streaming"        # data arrives at the expected rate
    STALLED = "stalled"            # connected, but no data for longer than the sensor allows

    def __str__(self) -> str:  # "streaming", not "SensorState.STREAMING", in messages
        return self.value


StateListener = Callable[[SensorState, SensorState], None]


class Sensor(ABC):
    """A started/stopped source of stamped data with a state and counters.

    Subclasses call ``_set_state`` from whatever thread notices a change; listeners run on that
    thread and must return quickly. ``start`` blocks until data streams (or raises
    ``DeviceTimeoutError`` after ``timeout_s``); ``stop`` blocks at most ``timeout_s`` and never
    raises for a sensor that is already stopped.
    """

    kind: str = ""

    def __init__(self) -> None:
        self._state = SensorState.DISCONNECTED
        self._listeners: list[StateListener] = []
        self._state_cond = threading.Condition()

    # ------------------------------------------------------------------ lifecycle
    @abstractmethod
    def start(self, timeout_s: float = 20.0) -> None:
        """Start streaming; return once the first data arrived. Blocks up to ``timeout_s``."""

    @abstractmethod
    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop streaming and release the device. Blocks up to ``timeout_s``."""

    @abstractmethod
    def stats(self) -> dict[str, Any]:
        """Counters since start (at least ``state``); a copy, safe to keep."""

    def __enter__(self) -> Sensor:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> SensorState:
        return self._state

    @property
    def healthy(self) -> bool:
        """True while data streams: what a watchdog downstream asks."""
        return self._state is SensorState.STREAMING

    def add_state_listener(self, callback: StateListener) -> None:
        """``callback(old, new)`` runs on the sensor's thread at every state change."""
        self._listeners.append(callback)

    def wait_for_state(self, state: SensorState | str, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` until the sensor is in ``state``; return whether it is."""
        want = SensorState(state)
        with self._state_cond:
            return self._state_cond.wait_for(lambda: self._state is want, timeout_s)

    def _set_state(self, new: SensorState) -> None:
        old = self._state
        if new is old:
            return
        with self._state_cond:
            self._state = new
            self._state_cond.notify_all()
        for callback in list(self._listeners):
            callback(old, new)


SensorFactory = Callable[..., Sensor]
_REGISTRY: dict[str, SensorFactory] = {}
_CONFIGS: dict[str, type] = {}


def register_sensor(kind: str, factory: SensorFactory, config: type | None = None) -> None:
    """Make ``[sensor] kind = "<kind>"`` build sensors with ``factory``.

    ``config`` is the dataclass of the kind's ``[sensor]`` section (with a ``kind`` field);
    without one the section may hold only ``kind``. Registering the same kind twice with
    another factory is an error (two drivers claiming one name is a wiring mistake, not
    something to resolve by import order).
    """
    known = _REGISTRY.get(kind)
    if known is not None and known is not factory:
        raise ConfigError(f"sensor kind {kind!r} is already registered by {known!r}")
    _REGISTRY[kind] = factory
    if config is not None:
        _CONFIGS[kind] = config


def unregister_sensor(kind: str) -> None:
    """Forget ``kind`` (tests register throw-away kinds); unknown kinds are ignored."""
    _REGISTRY.pop(kind, None)
    _CONFIGS.pop(kind, None)


@dataclass(frozen=True)
class KindOnly:
    """The ``[sensor]`` section of a kind registered without a config type."""

    kind: str = ""


def sensor_config_type(kind: str) -> type:
    """The dataclass of ``kind``'s ``[sensor]`` section; ``ConfigError`` for an unknown kind."""
    sensor_factory(kind)  # raises, naming the known kinds
    return _CONFIGS.get(kind, KindOnly)


def sensor_factory(kind: str) -> SensorFactory:
    """The factory registered for ``kind``; a ``ConfigError`` naming the known kinds if none."""
    try:
        return _REGISTRY[kind]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY)) or "none registered"
        raise ConfigError(f"unknown sensor kind {kind!r}; known kinds: {known}") from None


def sensor_kinds() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))
