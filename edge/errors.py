"""The one exception hierarchy of gesture-edge.

Every error names the object, the value that was wrong and what to do about it.
"""

from __future__ import annotations


class GestureEdgeError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(GestureEdgeError, ValueError):
    """A profile, script or command-line value is invalid."""


class DeviceError(GestureEdgeError):
    """A sensor or robot could not be reached or stopped answering."""


class DeviceNotFoundError(DeviceError):
    """No device matched the address, name or advertised service asked for."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """A device did not answer within the stated time."""


class ProtocolError(GestureEdgeError, ValueError):
    """Bytes from a device did not match the protocol."""


class DataOverwrittenError(GestureEdgeError, IndexError):
    """A reader asked a ring buffer for samples that were already overwritten."""


class ModelError(GestureEdgeError):
    """A model file or its manifest is missing, corrupt, mismatched or unfit."""


class DatasetError(GestureEdgeError, ValueError):
    """A recording folder is missing, empty or not laid out as expected."""


class SafetyError(GestureEdgeError):
    """A command would exceed a robot limit and was refused."""


class StaleDataError(GestureEdgeError):
    """The newest data a reader was offered is older than the reader allows."""
