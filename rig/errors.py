"""The rig's exception hierarchy.

Every fault names the device and what it was doing, so an operator reading one line knows
where to look: ``turntable: while moving to 30.000°: ALARM:2 (soft limit)``.
"""
from __future__ import annotations


class RigError(Exception):
    """Root of every error raised by `rig` and the drivers that implement it."""


class ConfigError(RigError):
    """The rig configuration is invalid; the message names the key and the reason."""


class DeviceError(RigError):
    """A device failed while doing something.

    Parameters
    ----------
    device : str
        The device's name (``"turntable"``, ``"arm"``, ``"camera"``, ``"projector"``).
    action : str
        What it was doing, as a phrase (``"moving to 30.000°"``).
    reason : str
        What went wrong.
    """

    def __init__(self, device: str, action: str, reason: str) -> None:
        self.device = device
        self.action = action
        self.reason = reason
        super().__init__(f"{device}: while {action}: {reason}")


class DeviceTimeout(DeviceError):
    """A device did not answer, or a move did not finish, within its time bound."""


class ConnectionLost(DeviceError):
    """The link to a device broke (port closed, socket reset, no banner)."""


class LimitError(DeviceError):
    """A request lay outside the soft limits; nothing was sent to the device."""


class NotConnected(DeviceError):
    """A device was used before `connect()` or after `close()`."""
