"""The `Rig`: one projector, camera, turntable and arm, kept safe whatever happens.

Entering a `Rig` connects the four devices; leaving it, or any device fault raised through
its methods, puts the rig in its safe state (projector blanked, both axes stopped) before the
error goes on. Faults come out as `DeviceError` naming the device and what it was doing.
"""
from __future__ import annotations

import logging
from contextlib import contextmanager
from typing import Iterator

import numpy as np

from rig.config import RigDescription
from rig.errors import DeviceError, RigError
from rig.interfaces import Arm, Camera, Device, DeviceStatus, Projector, Turntable
from rig.registry import build_device

log = logging.getLogger(__name__)


class Rig:
    """The four devices of a scanner rig.

    Parameters
    ----------
    projector, camera, turntable, arm
        The devices, not yet connected.
    description : RigDescription, optional
        The configuration they were built from (head geometry, soft limits, scene).
    """

    def __init__(self, projector: Projector, camera: Camera, turntable: Turntable, arm: Arm,
                 description: RigDescription | None = None) -> None:
        self.projector = projector
        self.camera = camera
        self.turntable = turntable
        self.arm = arm
        self.description = description or RigDescription()

    @classmethod
    def from_description(cls, description: RigDescription) -> "Rig":
        """Build (not connect) the drivers that `description` selects."""
        context: dict = {}
        devices = {kind: build_device(kind, getattr(description, kind), description, context)
                   for kind in ("projector", "camera", "turntable", "arm")}
        return cls(description=description, **devices)

    @property
    def devices(self) -> dict[str, Device]:
        return {"projector": self.projector, "camera": self.camera,
                "turntable": self.turntable, "arm": self.arm}

    # -- life cycle -------------------------------------------------------------------------

    def connect(self) -> None:
        """Connect every device; if one fails, the ones already connected are closed."""
        done: list[Device] = []
        try:
            for name, dev in self.devices.items():
                with self.guard(name, "connecting"):
                    dev.connect()
                done.append(dev)
        except BaseException:
            for dev in reversed(done):
                self._quietly(dev.close, dev.name, "closing")
            raise

    def close(self) -> None:
        """Make safe, then release every device. Never raises for a device already gone."""
        self.make_safe()
        for name, dev in self.devices.items():
            self._quietly(dev.close, name, "closing")

    def __enter__(self) -> "Rig":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def make_safe(self) -> list[str]:
        """Blank the projector and stop both axes; returns what could not be made safe.

        Each device is tried even if an earlier one fails: a dead camera link must not leave
        the turntable running."""
        failures = []
        for dev in (self.projector, self.turntable, self.arm):
            if dev.connected and not self._quietly(dev.make_safe, dev.name, "making safe"):
                failures.append(dev.name)
        return failures

    def _quietly(self, fn, name: str, action: str) -> bool:
        try:
            fn()
            return True
        except Exception as e:  # the rig is already failing; record and carry on
            log.error("%s: while %s: %s", name, action, e)
            return False

    @contextmanager
    def guard(self, device: str, action: str) -> Iterator[None]:
        """Run a device operation; on any failure make the rig safe and raise `DeviceError`."""
        try:
            yield
        except DeviceError:
            self.make_safe()
            raise
        except (RigError, OSError, RuntimeError, TimeoutError) as e:
            self.make_safe()
            raise DeviceError(device, action, f"{type(e).__name__}: {e}") from e

    # -- operations -------------------------------------------------------------------------

    def move_to(self, turntable_deg: float | None = None,
                elevation_deg: float | None = None) -> dict[str, float]:
        """Move either or both axes (degrees) and return both final positions."""
        # Check both targets before moving either, so a bad elevation never half-moves the rig.
        if turntable_deg is not None:
            self.turntable.check_target(turntable_deg)
        if elevation_deg is not None:
            self.arm.check_target(elevation_deg)
        if turntable_deg is not None:
            with self.guard("turntable", f"moving to {turntable_deg:.3f}°"):
                self.turntable.move_to(turntable_deg)
        if elevation_deg is not None:
            with self.guard("arm", f"moving to {elevation_deg:.3f}°"):
                self.arm.move_to(elevation_deg)
        return self.positions()

    def home(self) -> dict[str, float]:
        """Home the arm first (it may carry the head near the table), then the turntable."""
        with self.guard("arm", "homing"):
            self.arm.home()
        with self.guard("turntable", "homing"):
            self.turntable.home()
        return self.positions()

    def stop(self) -> list[str]:
        """Emergency stop: the safe state at once. Returns the devices that did not answer."""
        return self.make_safe()

    def positions(self) -> dict[str, float]:
        """Encoder positions in degrees: ``{"turntable": ..., "elevation": ...}``."""
        with self.guard("turntable", "reading its position"):
            tt = self.turntable.position
        with self.guard("arm", "reading its position"):
            el = self.arm.position
        return {"turntable": tt, "elevation": el}

    def project_and_capture(self, image: np.ndarray, timeout_s: float | None = None) -> np.ndarray:
        """Show `image` on the projector and return the next camera frame."""
        with self.guard("projector", "showing a pattern"):
            self.projector.show(image)
        with self.guard("camera", "capturing a frame"):
            return self.camera.capture(timeout_s)

    def status(self) -> dict[str, DeviceStatus]:
        """Every device's status; a device that cannot report shows state "fault"."""
        out = {}
        for name, dev in self.devices.items():
            try:
                out[name] = dev.status()
            except Exception as e:
                out[name] = DeviceStatus(name, dev.driver, dev.connected, "fault", {"error": str(e)})
        return out
