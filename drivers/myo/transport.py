"""The one small BLE transport interface the Myo driver speaks through, and its registry.

A transport reaches one armband: ``connect`` finds it (by address, by name, or by its
advertised control service) and opens the link; ``read``/``write``/``subscribe`` address
characteristics by UUID (never by handle: handles are not a contract). Backends are chosen by
name with lazy imports, so a device without bumble (or without bleak) still imports this::

    transport = make_transport("bumble", hci="tcp-client:127.0.0.1:40123")
    transport = make_transport("bleak", name="Myo Left")

All methods run on the event loop the transport was first used on.
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Callable
from types import TracebackType
from typing import Any

from edge.errors import ConfigError

NotificationCallback = Callable[[bytes], None]
DisconnectCallback = Callable[[], None]


class Transport(abc.ABC):
    """A link to one armband. Use as ``async with transport:`` or call connect/disconnect."""

    def __init__(self) -> None:
        self._disconnect_callbacks: list[DisconnectCallback] = []

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """Whether the link is up now."""

    @property
    @abc.abstractmethod
    def address(self) -> str | None:
        """The armband's address once found (None before the first connect)."""

    @abc.abstractmethod
    async def connect(self, timeout_s: float = 10.0) -> None:
        """Find the armband and open the link, discovering its services.

        Blocks up to ``timeout_s`` (scan plus connection); raises ``DeviceNotFoundError`` when
        nothing matching advertises and ``DeviceTimeoutError`` when the link does not come up.
        A later call reconnects to the same address without scanning again.
        """

    @abc.abstractmethod
    async def disconnect(self) -> None:
        """Close the link if it is up. Blocks until the peer confirms (about 100 ms)."""

    async def close(self) -> None:
        """Disconnect and release the adapter/HCI transport for good."""
        await self.disconnect()

    @abc.abstractmethod
    async def read(self, uuid: str) -> bytes:
        """Read a characteristic's value. Blocks for one ATT round trip (ms; 30 s at worst)."""

    @abc.abstractmethod
    async def write(self, uuid: str, data: bytes, *, response: bool = True) -> None:
        """Write a characteristic; with ``response`` it returns once the peer acknowledged."""

    @abc.abstractmethod
    async def subscribe(self, uuid: str, callback: NotificationCallback) -> None:
        """Enable notifications (or indications) of ``uuid``; ``callback(payload)`` runs on
        the event loop for every one, as soon as it arrives. Returns after the CCCD write."""

    def add_disconnect_callback(self, callback: DisconnectCallback) -> None:
        """``callback()`` runs on the event loop when the link drops (for any reason)."""
        self._disconnect_callbacks.append(callback)

    def _fire_disconnected(self) -> None:
        for cb in list(self._disconnect_callbacks):
            cb()

    async def __aenter__(self) -> Transport:
        await self.connect()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()


# name -> "module:Class"; imported only when asked for, so neither stack is a hard dependency.
_BACKENDS: dict[str, str] = {
    "bumble": "drivers.myo.bumble_backend:BumbleTransport",
    "bleak": "drivers.myo.bleak_backend:BleakTransport",
}


def register_backend(name: str, target: str) -> None:
    """Add a backend as ``"package.module:ClassName"`` (a Transport subclass)."""
    _BACKENDS[name] = target


def backend_names() -> list[str]:
    return sorted(_BACKENDS)


def make_transport(backend: str, /, **kwargs: Any) -> Transport:
    """Build the transport ``backend`` (by name) with its keyword arguments.

    ``bumble``: ``hci`` (bumble transport spec such as ``tcp-client:127.0.0.1:PORT``),
    optional ``address``/``name``. ``bleak``: optional ``address``/``name``, ``adapter``.
    """
    try:
        target = _BACKENDS[backend]
    except KeyError:
        raise ConfigError(
            f"unknown BLE transport {backend!r}; choose one of {', '.join(backend_names())}"
        ) from None
    module_name, class_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(
            f"BLE transport {backend!r} needs a package that is not installed ({exc.name}); "
            "install the 'ble' extra: pip install 'gesture-edge[ble]'"
        ) from exc
    cls = getattr(module, class_name)
    transport = cls(**kwargs)
    if not isinstance(transport, Transport):
        raise ConfigError(f"backend {target} did not build a Transport")
    return transport
