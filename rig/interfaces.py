"""Abstract devices of the rig: every driver, real or simulated, subclasses one of these.

Angles at this surface are in degrees (they are what an operator types and what motion
controllers speak); everything downstream of `rig` works in radians and millimetres.
Images are numpy arrays in row-major (height, width) order.
"""
from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rig.errors import LimitError, NotConnected


@dataclass(frozen=True)
class DeviceStatus:
    """A snapshot of one device, cheap to take and safe to serialise."""

    name: str
    driver: str
    connected: bool
    state: str  # "idle", "moving", "fault", "disconnected", ...
    detail: dict[str, Any] = field(default_factory=dict)


class Device(abc.ABC):
    """Common life cycle: `connect()`, use, `close()`; `make_safe()` at any time."""

    #: The driver's short name, as selected in the rig configuration.
    driver: str = "abstract"

    def __init__(self, name: str) -> None:
        self.name = name
        self._connected = False

    @property
    def connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Open the link to the device and check that it answers. Idempotent."""
        if not self._connected:
            self._connect()
            self._connected = True

    def close(self) -> None:
        """Make the device safe and release it. Idempotent; never raises for a lost link."""
        if self._connected:
            try:
                self.make_safe()
            finally:
                self._connected = False
                self._close()

    def _require(self, action: str) -> None:
        if not self._connected:
            raise NotConnected(self.name, action, "device is not connected (call connect() first)")

    @abc.abstractmethod
    def _connect(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def make_safe(self) -> None:
        """Put the device in its safe state (projector dark, axis stopped). Must not raise
        for a device that is already safe."""

    @abc.abstractmethod
    def status(self) -> DeviceStatus: ...

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Projector(Device):
    """A projector seen as a display of fixed resolution."""

    @property
    @abc.abstractmethod
    def resolution(self) -> tuple[int, int]:
        """(width, height) in projector pixels."""

    def show(self, image: np.ndarray) -> None:
        """Display `image`: (height, width) grey or (height, width, 3) RGB, uint8 or float
        in [0, 1]. The image must match `resolution` exactly; the projector never rescales."""
        self._require("showing an image")
        w, h = self.resolution
        if image.shape[:2] != (h, w):
            raise ValueError(
                f"{self.name}: image of shape {image.shape[:2]} does not match the projector's "
                f"{h}x{w} (height x width)")
        if image.dtype != np.uint8:
            if not np.issubdtype(image.dtype, np.floating):
                raise ValueError(f"{self.name}: image dtype {image.dtype} is neither uint8 nor float")
            image = np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)
        self._show(image)

    def blank(self) -> None:
        """Show black."""
        w, h = self.resolution
        self._show(np.zeros((h, w), np.uint8))

    def make_safe(self) -> None:
        if self._connected:
            self.blank()

    @abc.abstractmethod
    def _show(self, image: np.ndarray) -> None:
        """Display a uint8 image of the projector's shape (grey or RGB)."""


class Camera(Device):
    """A monochrome (or grey-converted) camera with settable exposure and gain."""

    #: Default time to wait for one frame, in seconds.
    default_timeout_s: float = 5.0

    @property
    @abc.abstractmethod
    def resolution(self) -> tuple[int, int]:
        """(width, height) in pixels."""

    @property
    @abc.abstractmethod
    def bit_depth(self) -> int:
        """Significant bits per pixel (8 → uint8 frames, 10–16 → uint16 frames)."""

    @property
    @abc.abstractmethod
    def exposure_ms(self) -> float: ...

    @exposure_ms.setter
    @abc.abstractmethod
    def exposure_ms(self, value: float) -> None: ...

    @property
    @abc.abstractmethod
    def gain(self) -> float:
        """Analogue gain as a linear factor (1.0 = unity)."""

    @gain.setter
    @abc.abstractmethod
    def gain(self, value: float) -> None: ...

    def capture(self, timeout_s: float | None = None) -> np.ndarray:
        """One grey frame, (height, width), uint8 or uint16 by `bit_depth`.

        Raises `DeviceTimeout` when no frame arrives within `timeout_s`."""
        self._require("capturing a frame")
        return self._capture(self.default_timeout_s if timeout_s is None else timeout_s)

    def make_safe(self) -> None:
        """A camera has nothing to make safe."""

    @abc.abstractmethod
    def _capture(self, timeout_s: float) -> np.ndarray: ...


class Axis(Device):
    """A rotary axis positioned in degrees, with soft limits enforced before anything is sent.

    Parameters
    ----------
    name : str
        Device name used in errors.
    limits_deg : (float, float) or None
        Soft limits; `None` for an axis that turns freely (a turntable).
    move_timeout_s : float
        Upper bound on the duration of any single move or homing.
    """

    def __init__(self, name: str, limits_deg: tuple[float, float] | None = None,
                 move_timeout_s: float = 60.0) -> None:
        super().__init__(name)
        if limits_deg is not None and not limits_deg[0] <= limits_deg[1]:
            raise ValueError(f"{name}: soft limits {limits_deg} are not ordered (low, high)")
        self.limits_deg = limits_deg
        self.move_timeout_s = move_timeout_s

    def check_target(self, deg: float) -> float:
        """Return `deg` as float if it lies within the soft limits, else raise `LimitError`."""
        action = f"moving to {deg}°"
        if not math.isfinite(deg):
            raise LimitError(self.name, action, "target is not a finite number")
        if self.limits_deg is not None:
            lo, hi = self.limits_deg
            if not lo <= deg <= hi:
                raise LimitError(self.name, action,
                                 f"target outside the soft limits [{lo}°, {hi}°]; nothing was sent")
        return float(deg)

    def move_to(self, deg: float, timeout_s: float | None = None) -> float:
        """Move to `deg` (absolute, degrees) and wait until the axis is still.

        Returns the position reported by the device after the move. Raises `LimitError`
        before sending anything for a target outside the soft limits, `DeviceTimeout` when the
        move does not end within `timeout_s` (default `move_timeout_s`)."""
        target = self.check_target(deg)
        self._require(f"moving to {target:.3f}°")
        return self._move_to(target, self.move_timeout_s if timeout_s is None else timeout_s)

    def home(self, timeout_s: float | None = None) -> float:
        """Run the homing cycle; returns the position afterwards (degrees)."""
        self._require("homing")
        return self._home(self.move_timeout_s if timeout_s is None else timeout_s)

    def stop(self) -> None:
        """Stop any motion at once (decelerating as the controller does)."""
        self._require("stopping")
        self._stop()

    def make_safe(self) -> None:
        if self._connected:
            self._stop()

    @property
    @abc.abstractmethod
    def position(self) -> float:
        """Current position in degrees, as the device reports it."""

    @abc.abstractmethod
    def _move_to(self, deg: float, timeout_s: float) -> float: ...

    @abc.abstractmethod
    def _home(self, timeout_s: float) -> float: ...

    @abc.abstractmethod
    def _stop(self) -> None: ...


class Turntable(Axis):
    """The turntable under the object; angle about the world z axis, degrees."""


class Arm(Axis):
    """The vertical arm: elevation of the scan head on its sphere around the turntable
    centre, degrees above the table plane."""
