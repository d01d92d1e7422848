"""Fault injection for the simulated devices: "device X, operation Y, at the Nth call, fail so".

A `FaultPlan` lives on the `SimWorld` the four simulated devices share, so a test of anything
built on a `Rig` can script failures without touching the devices::

    world.faults.add("camera", "capture", at=5, kind="timeout")   # 5th frame is dropped
    world.faults.add("turntable", "move", at=2, kind="stall", fraction=0.3)

Kinds
-----
error
    The call raises `DeviceError` naming the device, what it was doing and `reason`.
timeout
    The call waits out its timeout and raises `DeviceTimeout` (a dropped frame, a lost reply).
    Once, at the Nth call.
hang
    Like timeout, but for the Nth call and every call after it: the device stopped answering.
    `FaultPlan.clear()` revives it.
stall
    Axes only ("move", "home"): the motor stops at `fraction` of the way; the move never
    completes, so it ends in `DeviceTimeout` and the axis stays where it stalled.
"""
from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Literal

from rig.errors import DeviceError, DeviceTimeout

FaultKind = Literal["error", "timeout", "hang", "stall"]

#: Operations each simulated device counts, by device kind.
OPERATIONS: dict[str, frozenset[str]] = {
    "projector": frozenset({"connect", "show", "blank"}),
    "camera": frozenset({"connect", "capture"}),
    "turntable": frozenset({"connect", "move", "home", "position", "stop"}),
    "arm": frozenset({"connect", "move", "home", "position", "stop"}),
}
_AXIS_MOTIONS = frozenset({"move", "home"})
_KINDS = ("error", "timeout", "hang", "stall")


@dataclass(frozen=True)
class Fault:
    """One scripted failure; see the module docstring for `kind`."""

    device: str
    operation: str
    at: int
    kind: FaultKind
    reason: str
    fraction: float = 0.5

    def fires_at(self, call: int) -> bool:
        return call >= self.at if self.kind == "hang" else call == self.at


class FaultPlan:
    """Scripted failures, counted per (device, operation). Thread-safe.

    Attributes
    ----------
    fired : list of (Fault, int)
        Every fault that fired, with the call number it fired on, in order.
    """

    def __init__(self) -> None:
        self._faults: list[Fault] = []
        self._calls: Counter[tuple[str, str]] = Counter()
        self._lock = threading.Lock()
        self.fired: list[tuple[Fault, int]] = []

    def add(self, device: str, operation: str, at: int = 1, kind: FaultKind = "error",
            reason: str | None = None, fraction: float = 0.5) -> Fault:
        """Schedule a failure of `device`'s `operation` at its `at`-th call (1-based, counted
        from the plan's creation or last `clear`).

        Parameters
        ----------
        device : str
            Device name ("projector", "camera", "turntable", "arm" in a rig built from a
            description).
        operation : str
            One of `OPERATIONS[device]` for those names.
        at : int
            Call number, >= 1.
        kind : {"error", "timeout", "hang", "stall"}
        reason : str, optional
            Text of the error; a default names the injected fault.
        fraction : float
            For "stall": how far along the move the motor stops, in [0, 1).
        """
        known = OPERATIONS.get(device, frozenset().union(*OPERATIONS.values()))
        if operation not in known:
            raise ValueError(f"fault plan: {device!r} has no operation {operation!r}; known: {sorted(known)}")
        if kind not in _KINDS:
            raise ValueError(f"fault plan: kind {kind!r} is not one of {list(_KINDS)}")
        if kind == "stall" and operation not in _AXIS_MOTIONS:
            raise ValueError(f"fault plan: a stall needs an axis motion ({sorted(_AXIS_MOTIONS)}), "
                             f"not {device!r} {operation!r}")
        if not (isinstance(at, int) and at >= 1):
            raise ValueError(f"fault plan: at = {at!r} must be a call number >= 1")
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"fault plan: fraction = {fraction} must lie in [0, 1)")
        fault = Fault(device, operation, at, kind, reason or f"injected {kind} at call {at} of {operation}",
                      fraction)
        with self._lock:
            self._faults.append(fault)
        return fault

    def clear(self) -> None:
        """Forget every scheduled fault and reset the call counters."""
        with self._lock:
            self._faults.clear()
            self._calls.clear()

    def calls(self, device: str, operation: str) -> int:
        """How many times `device` has started `operation` so far."""
        with self._lock:
            return self._calls[(device, operation)]

    def next_call(self, device: str, operation: str) -> Fault | None:
        """Count one call of `operation` by `device`; return the fault it meets, if any."""
        with self._lock:
            self._calls[(device, operation)] += 1
            n = self._calls[(device, operation)]
            for f in self._faults:
                if f.device == device and f.operation == operation and f.fires_at(n):
                    self.fired.append((f, n))
                    return f
        return None

    def check(self, device: str, operation: str, action: str, timeout_s: float) -> Fault | None:
        """Count a call and carry out an "error", "timeout" or "hang" fault at once.

        Returns a "stall" fault for the axis to act on, else None. Waits `timeout_s` (real
        seconds) before raising `DeviceTimeout` for "timeout" and "hang"."""
        fault = self.next_call(device, operation)
        if fault is None or fault.kind == "stall":
            return fault
        if fault.kind == "error":
            raise DeviceError(device, action, fault.reason)
        time.sleep(max(0.0, timeout_s))
        raise DeviceTimeout(device, action, f"no answer within {timeout_s:.3g} s ({fault.reason})")
