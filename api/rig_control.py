"""The rig as the API shares it: one operation at a time, one owner at a time, and an
emergency stop that never waits for either.

Moves and homing run in a worker thread holding `_op_lock`; a second operation while one runs
is refused at once (409, naming who runs what) rather than queued behind it, since an operator
must know the rig did not do what they asked. An owner (a scan session, later; a person now)
can take a lease on the rig: while it lasts, only the holder may move it.

`stop` takes neither the operation lock nor the lease: it latches the emergency stop (no
operation starts until `reset`), then calls `Rig.stop` in a fresh thread and waits at most
`stop_timeout_s` for it, so the answer comes at once even when a device hangs; the running move
sees its axis stopped and fails. Until that operation has ended the stop is repeated every
50 ms, so a move sent in the instant between its latch check and the stop is stopped too.
"""
from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable

from api.errors import ApiError, Conflict
from api.storage import json_default
from rig.rig import Rig

log = logging.getLogger(__name__)

_RESTOP_S = 0.05


@dataclass(frozen=True)
class RigLease:
    holder: str
    purpose: str
    acquired: float
    expires: float


@dataclass(frozen=True)
class Operation:
    holder: str
    action: str
    since: float


class RigControl:
    """Shared access to one `Rig`.

    Parameters
    ----------
    rig : Rig
        Not yet connected; `start` connects it.
    stop_timeout_s : float
        Longest an emergency stop request waits for the devices to confirm.
    """

    def __init__(self, rig: Rig, stop_timeout_s: float = 2.0) -> None:
        self.rig = rig
        self.stop_timeout_s = stop_timeout_s
        self._op_lock = threading.Lock()
        self._state = threading.Lock()  # guards the fields below; held only for assignments
        self.lease: RigLease | None = None
        self.operation: Operation | None = None
        self.latched: dict | None = None
        self.connect_error: str | None = None

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Connect the rig; a failure is remembered (status shows it) rather than fatal."""
        try:
            self.rig.connect()
            self.connect_error = None
        except Exception as e:
            self.connect_error = str(e)
            log.error("rig: cannot connect: %s", e)

    def close(self) -> None:
        self.rig.close()

    # -- ownership ----------------------------------------------------------------------------
    def current_lease(self) -> RigLease | None:
        with self._state:
            if self.lease is not None and self.lease.expires <= time.time():
                self.lease = None
            return self.lease

    def acquire(self, holder: str, purpose: str, ttl_s: float) -> RigLease:
        """Take (or renew) the lease for `holder`; 409 naming the holder when another has it."""
        now = time.time()
        with self._state:
            cur = self.lease
            if cur is not None and cur.expires > now and cur.holder != holder:
                raise Conflict("rig_leased", f"the rig is held by {cur.holder!r} ({cur.purpose}) "
                               f"until {time.strftime('%H:%M:%S', time.gmtime(cur.expires))} UTC")
            acquired = cur.acquired if cur is not None and cur.holder == holder and cur.expires > now else now
            self.lease = RigLease(holder, purpose, acquired, now + ttl_s)
            return self.lease

    def release(self, holder: str) -> None:
        with self._state:
            cur = self.lease
            if cur is None or cur.expires <= time.time():
                self.lease = None
                return
            if cur.holder != holder:
                raise Conflict("rig_leased", f"the rig is held by {cur.holder!r}; only they can release it")
            self.lease = None

    # -- operations ---------------------------------------------------------------------------
    def run(self, holder: str, action: str, fn: Callable[[Rig], Any]) -> Any:
        """Run `fn(rig)` as `holder` (blocking; call from a worker thread)."""
        lease = self.current_lease()
        if lease is not None and lease.holder != holder:
            raise Conflict("rig_leased", f"the rig is held by {lease.holder!r} ({lease.purpose}); "
                           f"{action} refused")
        if not self._op_lock.acquire(blocking=False):
            op = self.operation
            who = f"{op.holder!r} is {op.action}" if op else "another operation is running"
            raise Conflict("rig_busy", f"the rig is busy: {who}; {action} refused")
        try:
            if self.latched is not None:
                raise Conflict("estop_latched", f"emergency stop by {self.latched['by']!r} is latched; "
                               "POST /api/v1/rig/reset before moving")
            with self._state:
                self.operation = Operation(holder, action, time.time())
            if self.connect_error is not None or not all(d.connected for d in self.rig.devices.values()):
                self.start()
                if self.connect_error is not None:
                    raise ApiError(503, "rig_unavailable", f"rig not connected: {self.connect_error}")
            return fn(self.rig)
        finally:
            with self._state:
                self.operation = None
            self._op_lock.release()

    async def stop(self, by: str) -> dict:
        """Emergency stop: latch, make safe, answer within `stop_timeout_s` whatever happens."""
        with self._state:
            interrupted = asdict(self.operation) if self.operation else None
            self.latched = latch = {"by": by, "at": time.time()}
        loop = asyncio.get_running_loop()
        done = asyncio.Event()
        outcome: dict = {}

        def make_safe() -> None:
            try:
                outcome["failures"] = self.rig.stop()
            except Exception as e:  # stop must report, never raise
                outcome["failures"] = [f"rig: {e}"]
            try:
                loop.call_soon_threadsafe(done.set)
            except RuntimeError:  # the request already answered (timeout) and its loop is gone
                pass
            # An operation that passed its latch check just before the stop may send its move
            # just after it: stop again until the operation has ended.
            while self._op_lock.locked() and self.latched is latch:
                time.sleep(_RESTOP_S)
                if self._op_lock.locked() and self.latched is latch:
                    self.rig.stop()

        # A thread of its own: the threadpool may be full of waiting moves.
        threading.Thread(target=make_safe, name="rig-estop", daemon=True).start()
        try:
            await asyncio.wait_for(done.wait(), self.stop_timeout_s)
            failures, confirmed = outcome["failures"], not outcome["failures"]
        except TimeoutError:
            failures, confirmed = ["no answer within the stop timeout"], False
        log.warning("rig: emergency stop by %s (confirmed=%s, failures=%s)", by, confirmed, failures)
        return {"latched": True, "confirmed": confirmed, "failures": failures,
                "interrupted": interrupted, "at": self.latched["at"], "by": by}

    def reset(self, by: str) -> None:
        """Clear the emergency-stop latch (409 while an interrupted move is still unwinding)."""
        if self._op_lock.locked():
            raise Conflict("rig_busy", "an operation is still ending after the stop; try again")
        with self._state:
            self.latched = None
        log.warning("rig: emergency stop reset by %s", by)

    # -- state --------------------------------------------------------------------------------
    def status(self) -> dict:
        # Drivers may report numpy scalars; the status must be plain JSON.
        devices = json.loads(json.dumps({name: asdict(s) for name, s in self.rig.status().items()},
                                        default=json_default))
        lease = self.current_lease()
        op = self.operation
        return {"devices": devices, "connect_error": self.connect_error,
                "lease": asdict(lease) if lease else None, "operation": asdict(op) if op else None,
                "estop": self.latched}
