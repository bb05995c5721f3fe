"""Errors raised by the device drivers: one line each, naming the node and what went wrong.

The CLI layer turns a :class:`DeviceError` into a one-line message; the
subclasses let callers (and tests) tell the failure kinds apart.
"""
from __future__ import annotations


class DeviceError(Exception):
    """A CANopen device did not behave as required.

    ``node_id`` is the device's node ID (``None`` for bus-wide problems);
    ``message`` is one line saying what is wrong (object, expected and actual values).
    """

    #: the CiA 301 SDO abort code of an aborted SDO transfer (:class:`SdoError`), else None
    abort_code: int | None = None

    def __init__(self, node_id: int | None, message: str):
        self.node_id = node_id
        self.message = message
        super().__init__(f"node {node_id}: {message}" if node_id is not None else message)


class BootupTimeout(DeviceError):
    """No boot-up message (0x700 + node, data 0x00) after the NMT reset."""


class IdentityError(DeviceError):
    """Device type (0x1000) or identity (0x1018) is not what the harness expects."""


class SdoError(DeviceError):
    """An SDO transfer was aborted by the device (``abort_code``, CiA 301) or got no response (``abort_code``
    None)."""


class ReadbackError(DeviceError):
    """A value written over SDO reads back different."""


class ConfigurationError(DeviceError):
    """A device parameter or capability does not fit the harness (unsupported mode, torque scaling, ...)."""


class MappingError(DeviceError):
    """A PDO mapping the cyclic path cannot use."""


class StateTimeout(DeviceError):
    """A state (NMT or CiA 402 power state) was not reached in time."""


class DriveFault(StateTimeout):
    """A drive stays in FAULT through the master's fault reset (its error code in the message)."""


class BusError(Exception):
    """The CAN bus cannot be opened, or its options are wrong: a one-line message naming the options."""
