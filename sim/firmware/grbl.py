"""An emulated GRBL 1.1 motion controller: the protocol peer of `rig.drivers.grbl`.

It speaks GRBL 1.1's serial protocol byte for byte (gnea/grbl wiki, "Grbl v1.1 Interface",
"Commands", "Alarms", "Errors"), over a pseudo-terminal (`transport="pty"`, `.port` is the
slave device path) or a TCP server on 127.0.0.1 (`transport="tcp"`, `.port` is a pyserial
``socket://127.0.0.1:PORT`` URL), from a background thread.

What it models, as GRBL 1.1h does it:

- line protocol: one ``ok`` / ``error:N`` per line terminated by ``\\n`` or ``\\r`` (so
  ``\\r\\n`` yields two replies, as on the real firmware), lines over 79 characters give
  ``error:11``; realtime bytes ``?``, ``!``, ``~`` and 0x18 are picked out of the stream at once;
- a 15-block planner: a motion line is answered ``ok`` once it is queued, not when the
  motion ends; a full planner holds back the reply; ``G4`` waits for the queue to drain;
- motion over time: each block is a trapezoid at the commanded feed (capped by ``$11x``
  max rate) with ``$12x`` acceleration, positions counted in ``$10x`` steps;
- status reports ``<Idle|MPos:...|FS:...|WCO:...>`` (``WPos`` when ``$10`` bit 0 is clear),
  with ``WCO`` and ``Ov`` on GRBL's refresh counters;
- feed hold (``Hold:1`` decelerating, ``Hold:0`` held, ``!`` while idle also gives
  ``Hold:0``), resume ``~``, soft reset (banner again; ``ALARM:3`` if it interrupts motion or
  a hold that has not finished decelerating, ``ALARM:6`` during homing; a completed hold
  keeps the position), ``$X`` unlock, ``$H`` homing (moves to machine zero at the ``$25``
  seek rate; ``error:5`` when ``$22=0``), homing lock at power-up when ``$22=1``;
- soft limits (``$20=1`` needs ``$22=1``): a target outside GRBL's machine space
  [-``$13x``, 0] gives ``ALARM:2``, ``[MSG:Reset to continue]`` and ignores everything but
  0x18 until reset, as the firmware's critical-event loop does;
- g-code subset: G0 G1 G4 G17 G18 G19 G20 G21 G53 G54 G90 G91 G94, M0 M1 M2 M3 M4 M5 M7
  M8 M9 M30, words F N P S T and the axis letters; anything else is ``error:20`` (the real
  firmware also knows arcs, probing, G10/G92/G28/G30, other work systems and jogging, which
  this emulator does not model). `$` commands: ``$``, ``$$``, ``$N=V``, ``$#``, ``$G``,
  ``$I``, ``$X``, ``$H``; others are ``error:3``.

Faults for tests: no banner, a stall mid-move (position frozen while the state stays
``Run``), an error reply to the next line, an injected ``ALARM:N``, line noise, replies cut
into small pieces, unsolicited status reports, hung serial handling, a dropped connection.

The emulated axes' units are the driver's degrees (1 unit = 1°). `position_deg` and the
`on_position` callback give the machine position of `turntable_axis`, so a simulated world
can turn with the emulated table.
"""
from __future__ import annotations

import errno
import logging
import math
import os
import re
import select
import socket
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np

log = logging.getLogger(__name__)

GRBL_VERSION = "1.1h"
RESET = 0x18
PLANNER_BLOCKS = 15          # BLOCK_BUFFER_SIZE 16, one kept free
LINE_BUFFER_SIZE = 80        # including the terminating NUL: 79 characters fit
_REPORT_WCO_BUSY, _REPORT_WCO_IDLE = 30, 10
_REPORT_OVR_BUSY, _REPORT_OVR_IDLE = 20, 10
_TICK_S = 0.003

#: GRBL 1.1 defaults (config/defaults.h, "DEFAULTS_GENERIC"), indexed by setting number.
#: Per-axis settings are $100+i, $110+i, $120+i, $130+i for axis i.
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
    20: 0, 21: 0, 22: 0, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
}
_INTEGER_SETTINGS = {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32}
_AXIS_DEFAULTS = {100: 250.0, 110: 500.0, 120: 10.0, 130: 200.0}

_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)")
_SETTING = re.compile(r"^\$(\d+)=(.*)$")


class GrblEmulator:
    """A GRBL 1.1 controller over a pty or a loopback TCP socket.

    Parameters
    ----------
    transport : "pty" or "tcp"
        Pseudo-terminal (`port` is ``/dev/pts/N``) or TCP server on 127.0.0.1 (`port` is
        ``socket://127.0.0.1:PORT``; one client at a time, a new one replaces the old).
    axes : str
        Axis letters in report order, "XYZ" for stock GRBL, "XYZA" for a 4-axis build.
    settings : dict, optional
        ``$N`` values overriding GRBL's defaults, e.g. ``{110: 36000, 120: 20000}``.
    work_offset : sequence of float, optional
        G54 work offset per axis (machine units), as stored in the controller's EEPROM.
    turntable_axis : str
        The axis whose machine position `position_deg` and `on_position` follow.
    on_position : callable, optional
        Called from the emulator thread with the turntable axis' machine position (degrees)
        whenever it changes; must not block.
    auto_report_interval_s : float, optional
        Push a status report this often without being asked, as a pendant polling the same
        link (or grblHAL's auto-report) would, interleaving reports with replies.
    version : str
        Version in the banner (``Grbl 1.1h ['$' for help]``); another one for tests of
        drivers that must refuse it.
    """

    def __init__(self, transport: Literal["pty", "tcp"] = "pty", *, axes: str = "XYZ",
                 settings: dict[int, float] | None = None,
                 work_offset: tuple[float, ...] | None = None, turntable_axis: str = "X",
                 on_position: Callable[[float], None] | None = None,
                 auto_report_interval_s: float | None = None,
                 version: str = GRBL_VERSION) -> None:
        if transport not in ("pty", "tcp"):
            raise ValueError(f"GrblEmulator: transport {transport!r} is neither 'pty' nor 'tcp'")
        if turntable_axis not in axes:
            raise ValueError(f"GrblEmulator: turntable_axis {turntable_axis!r} not in axes {axes!r}")
        self.transport = transport
        self.version = version
        self.axes = axes
        self._n = len(axes)
        self._turn = axes.index(turntable_axis)
        self.on_position = on_position
        self._auto_report = auto_report_interval_s
        self._settings = dict(DEFAULT_SETTINGS)
        for base, value in _AXIS_DEFAULTS.items():
            for i in range(self._n):
                self._settings[base + i] = value
        for key, value in (settings or {}).items():
            if key not in self._settings:
                raise ValueError(f"GrblEmulator: ${key} is not a GRBL 1.1 setting of {axes!r}")
            self._settings[key] = value
        self._wco = np.zeros(self._n) if work_offset is None else np.asarray(work_offset, float)
        if self._wco.shape != (self._n,):
            raise ValueError(f"GrblEmulator: work_offset needs {self._n} values for axes {axes!r}")

        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._out = bytearray()
        self._received_lines: list[str] = []
        self._received_realtime: list[bytes] = []
        # faults
        self._no_banner = False
        self._fail_next: int | None = None
        self._stall_fraction: float | None = None
        self._chunk: int | None = None
        self._drop_requested = False
        self._frozen = False
        self._last_auto_report = 0.0
        # transport handles
        self._master: int | None = None
        self._slave: int | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self.port = ""
        self._power_up(time.monotonic())

    # -- life cycle ------------------------------------------------------------------------

    def start(self) -> "GrblEmulator":
        """Open the transport and start serving. Returns self."""
        if self._thread is not None:
            return self
        if self.transport == "pty":
            self._master, self._slave = os.openpty()
            # Raw at once: a cooked slave would echo our own output back to us as input.
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.port = os.ttyname(self._slave)
            # The power-up banner is in the line before anyone opens it, as on a serial cable.
            with self._lock:
                out, self._out = bytes(self._out), bytearray()
            self._send(out, None)
        else:
            self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind(("127.0.0.1", 0))
            self._listener.listen(1)
            self.port = f"socket://127.0.0.1:{self._listener.getsockname()[1]}"
            with self._lock:
                self._out.clear()  # the power-up banner went out before anyone was listening
        self._thread = threading.Thread(target=self._serve, name=f"grbl-emulator-{self.port}",
                                        daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and release the transport. Idempotent."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_transport()

    def __enter__(self) -> "GrblEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- observation -----------------------------------------------------------------------

    @property
    def position_deg(self) -> float:
        """Machine position of the turntable axis now, degrees (thread-safe)."""
        with self._lock:
            return float(self._position(time.monotonic())[self._turn])

    @property
    def machine_position(self) -> np.ndarray:
        """Machine position of every axis now, shape (n_axes,), float64, machine units."""
        with self._lock:
            return self._position(time.monotonic()).copy()

    @property
    def state(self) -> str:
        """The state word of a status report now: "Idle", "Run", "Hold:0", "Alarm", ..."""
        with self._lock:
            self._advance(time.monotonic())
            return self._state_word()

    @property
    def received_lines(self) -> list[str]:
        """Every line received so far, as sent (without its terminator)."""
        with self._lock:
            return list(self._received_lines)

    @property
    def received_realtime(self) -> list[bytes]:
        """Every realtime byte received so far (``b"?"``, ``b"!"``, ``b"~"``, ``b"\\x18"``)."""
        with self._lock:
            return list(self._received_realtime)

    # -- fault injection -------------------------------------------------------------------

    def suppress_banner(self, on: bool = True) -> None:
        """Stay silent on reset: no ``Grbl 1.1h ['$' for help]`` (a wrong baud rate, a
        controller that is not GRBL)."""
        with self._lock:
            self._no_banner = on

    def stall_next_move(self, after_fraction: float = 0.5) -> None:
        """The next motion block stops dead after `after_fraction` of its length while the
        state stays ``Run`` (until a reset)."""
        if not 0.0 <= after_fraction < 1.0:
            raise ValueError(f"stall_next_move: after_fraction {after_fraction} not in [0, 1)")
        with self._lock:
            self._stall_fraction = after_fraction

    def fail_next_command(self, code: int = 20) -> None:
        """Answer ``error:code`` to the next line instead of executing it."""
        with self._lock:
            self._fail_next = int(code)

    def inject_alarm(self, code: int) -> None:
        """Raise ``ALARM:code`` now: motion stops dead, the planner is flushed; codes 1 (hard
        limit) and 2 (soft limit) also need a reset before anything else is accepted."""
        with self._lock:
            self._alarm(int(code), time.monotonic())

    def inject_noise(self, data: bytes = b"\xfe\x81#%g@rb\x00led\r\n") -> None:
        """Send `data` raw, between whole replies (EMI, a bootloader's garbage)."""
        with self._lock:
            self._out += data

    def fragment_output(self, chunk_bytes: int | None = 3) -> None:
        """Send output in pieces of `chunk_bytes` with a short pause between (None: whole)."""
        with self._lock:
            self._chunk = chunk_bytes

    def freeze(self, on: bool = True) -> None:
        """Hang the firmware's serial handling: bytes are received (and recorded) but neither
        answered nor acted on, realtime ones included; motion already queued goes on."""
        with self._lock:
            self._frozen = on

    def drop_connection(self) -> None:
        """Break the link: the TCP client is disconnected (a new one may connect); a pty is
        closed for good (the cable was pulled)."""
        with self._lock:
            self._drop_requested = True

    # -- transport (emulator thread) -------------------------------------------------------

    def _serve(self) -> None:
        while not self._stopping.is_set():
            try:
                data = self._poll(_TICK_S)
            except OSError as e:  # the transport died under us; nothing left to serve
                log.warning("GRBL emulator %s: transport failed: %s", self.port, e)
                return
            with self._lock:
                now = time.monotonic()
                for byte in data:
                    self._feed(byte, now)
                self._advance(now)
                self._run_lines(now)
                if (self._auto_report is not None and not self._critical
                        and now - self._last_auto_report >= self._auto_report):
                    self._last_auto_report = now
                    self._emit(self._status_report(now))
                out = bytes(self._out)
                self._out.clear()
                chunk = self._chunk
                position = float(self._position(now)[self._turn])
            if out:
                self._send(out, chunk)
            if self.on_position is not None and position != self._notified:
                self._notified = position
                try:
                    self.on_position(position)
                except Exception:  # the world's bug must not kill the controller
                    log.exception("GRBL emulator %s: on_position callback failed", self.port)

    def _poll(self, timeout: float) -> bytes:
        if self._drop_requested:
            self._drop_requested = False
            if self.transport == "pty":
                self._close_transport()
            elif self._client is not None:
                self._client.close()
                self._client = None
        if self.transport == "pty":
            if self._master is None:
                time.sleep(timeout)
                return b""
            ready, _, _ = select.select([self._master], [], [], timeout)
            if not ready:
                return b""
            try:
                return os.read(self._master, 4096)
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EIO):  # EIO: no slave open just now
                    return b""
                raise
        watch = [self._listener] + ([self._client] if self._client is not None else [])
        ready, _, _ = select.select(watch, [], [], timeout)
        data = b""
        if self._listener in ready:
            client, _ = self._listener.accept()
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._client is not None:
                self._client.close()
            self._client = client
        elif self._client is not None and self._client in ready:
            try:
                data = self._client.recv(4096)
            except ConnectionError:
                data = b""
            if not data:
                self._client.close()
                self._client = None
        return data

    def _send(self, data: bytes, chunk: int | None) -> None:
        pieces = [data] if not chunk else [data[i:i + chunk] for i in range(0, len(data), chunk)]
        for k, piece in enumerate(pieces):
            if k:
                time.sleep(0.0005)
            if self.transport == "pty":
                if self._master is None:
                    return
                view = memoryview(piece)
                deadline = time.monotonic() + 1.0
                while view and time.monotonic() < deadline:
                    try:
                        view = view[os.write(self._master, view):]
                    except BlockingIOError:
                        time.sleep(0.001)
            elif self._client is not None:
                try:
                    self._client.sendall(piece)
                except OSError:
                    self._client.close()
                    self._client = None
                    return

    def _close_transport(self) -> None:
        for fd_name in ("_master", "_slave"):
            fd = getattr(self, fd_name)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, fd_name, None)
        for sock_name in ("_client", "_listener"):
            sock = getattr(self, sock_name)
            if sock is not None:
                sock.close()
                setattr(self, sock_name, None)

    # -- firmware state --------------------------------------------------------------------

    def _power_up(self, now: float) -> None:
        self._pos = np.zeros(self._n)
        self._seg: _Segment | None = None
        self._seg_kind = ""            # "feed", "hold", "home"
        self._seg_target: np.ndarray | None = None
        self._queue: deque[tuple[np.ndarray, float]] = deque()
        self._stalled = False
        self._stall_t: float | None = None
        self._hold_complete = False
        self._critical = False
        self._soft_limit_pending = False
        self._ok_on_reset = False
        self._lines: deque[str] = deque()
        self._rx = bytearray()
        self._rx_overflow = False
        self._waiting: str | None = None     # "home", "dwell"
        self._dwell_until: float | None = None
        self._dwell_s = 0.0
        self._notified = math.nan
        # HOMING_INIT_LOCK: a controller with homing enabled starts locked.
        self._state = "Alarm" if self._settings[22] else "Idle"
        self._reinit(now)

    def _reinit(self, now: float) -> None:
        """What GRBL's main loop redoes after power-up or a soft reset."""
        self._motion = 0
        self._feed_rate = 0.0
        self._absolute = True
        self._inches = False
        self._gc_pos = self._pos.copy()
        self._wco_counter = 0
        self._ovr_counter = 0
        if not self._no_banner:
            self._out += f"\r\nGrbl {self.version} ['$' for help]\r\n".encode()
            if self._state == "Alarm":
                self._emit("[MSG:'$H'|'$X' to unlock]")

    def _emit(self, line: str) -> None:
        self._out += line.encode("ascii") + b"\r\n"

    def _state_word(self) -> str:
        if self._state == "Hold":
            return "Hold:0" if self._hold_complete else "Hold:1"
        return self._state

    def _setting_axis(self, base: int) -> np.ndarray:
        return np.array([self._settings[base + i] for i in range(self._n)], float)

    def _position(self, now: float) -> np.ndarray:
        if self._seg is None:
            return self._pos
        t = now - self._seg.t0
        if self._stall_t is not None:
            t = min(t, self._stall_t)
        return self._seg.point(t)

    def _velocity(self, now: float) -> float:
        if self._seg is None or self._stalled:
            return 0.0
        return self._seg.speed(now - self._seg.t0)

    # -- motion ----------------------------------------------------------------------------

    def _limits_for(self, direction: np.ndarray, feed: float) -> tuple[float, float]:
        """Speed (units/s) and acceleration (units/s²) along `direction` under GRBL's
        per-axis limits, as its planner's limit_value_by_axis_maximum does."""
        moving = np.abs(direction) > 1e-12
        rate = self._setting_axis(110)[moving] / 60.0 / np.abs(direction[moving])
        accel = self._setting_axis(120)[moving] / np.abs(direction[moving])
        return min(feed / 60.0, float(rate.min())), float(accel.min())

    def _start_segment(self, kind: str, start: np.ndarray, end: np.ndarray, feed: float,
                       t0: float) -> None:
        delta = end - start
        length = float(np.linalg.norm(delta))
        unit = delta / length if length > 0 else np.zeros(self._n)
        if length > 0:
            vmax, accel = self._limits_for(unit, feed)
        else:
            vmax, accel = 1.0, 1.0
        self._seg = _Segment.plan(start, unit, length, 0.0, vmax, accel, t0)
        self._seg_kind = kind
        self._seg_target = end
        self._seg_feed = feed
        self._stall_t = None
        if kind == "feed" and self._stall_fraction is not None:
            self._stall_t = self._seg.time_at(self._stall_fraction * length)
            self._stall_fraction = None

    def _advance(self, now: float) -> None:
        """Bring the motion up to time `now`, chaining queued blocks without losing time."""
        while True:
            seg = self._seg
            if seg is not None:
                if self._stall_t is not None and now - seg.t0 >= self._stall_t:
                    self._stalled = True
                    return
                if now < seg.t0 + seg.total:
                    return
                t_end = seg.t0 + seg.total
                self._pos = self._steps(seg.point(seg.total) if self._seg_kind == "hold"
                                        else self._seg_target)
                kind, self._seg = self._seg_kind, None
                if kind == "hold":
                    self._hold_complete = True
                    if self._soft_limit_pending:
                        self._soft_limit_pending = False
                        self._soft_limit_alarm()
                    return
                if kind == "home":
                    self._state = "Idle"
                    self._gc_pos = self._pos.copy()
                    self._waiting = None
                    self._emit("ok")
                    return
            else:
                t_end = now
            if self._state != "Run":
                return
            if not self._queue:
                self._state = "Idle"
                return
            target, feed = self._queue.popleft()
            self._start_segment("feed", self._pos.copy(), target, feed, t_end)

    def _steps(self, pos: np.ndarray) -> np.ndarray:
        """Positions the steppers can take: whole steps of $10x steps per unit."""
        steps = self._setting_axis(100)
        return np.round(pos * steps) / steps

    def _feed_hold(self, now: float) -> None:
        if self._state == "Idle":
            self._state, self._hold_complete = "Hold", True
        elif self._state == "Run":
            self._state, self._hold_complete = "Hold", False
            if self._seg is None or self._stalled:
                return  # a stalled axis never finishes decelerating: Hold:1 until reset
            seg, t = self._seg, now - self._seg.t0
            s, v = seg.distance(t), seg.speed(t)
            # The unfinished block goes back to the head of the queue, to resume from here.
            self._queue.appendleft((self._seg_target, self._seg_feed))
            remaining = seg.length - s
            stop = min(v * v / (2 * seg.accel), remaining)
            self._seg = _Segment.plan(seg.point(t), seg.unit, stop, v, max(v, 1e-9), seg.accel, now)
            self._seg_kind = "hold"
            self._seg_target = None
            self._stall_t = None

    def _resume(self, now: float) -> None:
        if self._state == "Hold" and self._hold_complete:
            self._hold_complete = False
            self._state = "Run" if self._queue else "Idle"
            self._advance(now)

    def _soft_reset(self, now: float) -> None:
        moving = (self._state in ("Run", "Home", "Jog")
                  or (self._state == "Hold" and not self._hold_complete))
        self._pos = self._steps(self._position(now)).copy()
        if moving and not self._critical:
            self._state = "Alarm"
            self._emit("ALARM:6" if self._waiting == "home" else "ALARM:3")
        if self._ok_on_reset:
            # The line that tripped a soft limit is answered once the critical loop is left.
            self._emit("ok")
        if self._state != "Alarm":
            self._state = "Idle"
        self._seg = None
        self._queue.clear()
        self._lines.clear()
        self._rx.clear()
        self._rx_overflow = False
        self._stalled = False
        self._stall_t = None
        self._hold_complete = False
        self._critical = False
        self._soft_limit_pending = False
        self._ok_on_reset = False
        self._waiting = None
        self._reinit(now)

    def _alarm(self, code: int, now: float) -> None:
        if self._critical:
            return
        self._pos = self._steps(self._position(now)).copy()
        self._seg = None
        self._queue.clear()
        self._stalled = False
        self._stall_t = None
        self._waiting = None
        self._state = "Alarm"
        self._emit(f"ALARM:{code}")
        if code in (1, 2):
            self._emit("[MSG:Reset to continue]")
            self._critical = True

    def _soft_limit_alarm(self) -> None:
        self._alarm(2, time.monotonic())
        self._ok_on_reset = True

    # -- input -----------------------------------------------------------------------------

    def _feed(self, byte: int, now: float) -> None:
        if self._frozen:
            if byte in (0x3F, 0x21, 0x7E, RESET):
                self._received_realtime.append(bytes([byte]))
            return
        if byte in (0x3F, 0x21, 0x7E, RESET) or byte >= 0x80:
            self._received_realtime.append(bytes([byte]))
            if byte == RESET:
                self._soft_reset(now)
            elif self._critical:
                pass  # the critical-event loop only watches for a reset
            elif byte == 0x3F:
                self._advance(now)
                self._emit(self._status_report(now))
            elif byte == 0x21:
                if self._state not in ("Alarm", "Home"):
                    self._advance(now)
                    self._feed_hold(now)
            elif byte == 0x7E:
                self._resume(now)
            return  # extended realtime bytes (overrides, jog cancel) are not modelled
        if self._critical:
            return
        if byte in (0x0A, 0x0D):
            line = self._rx.decode("ascii", "replace")
            self._received_lines.append(line)
            self._lines.append("\x00overflow" if self._rx_overflow else line)
            self._rx.clear()
            self._rx_overflow = False
            self._run_lines(now)
        elif len(self._rx) >= LINE_BUFFER_SIZE - 1:
            self._rx_overflow = True
        else:
            self._rx.append(byte)

    def _run_lines(self, now: float) -> None:
        while self._lines and not self._critical:
            self._advance(now)
            if self._waiting == "home":
                return
            if self._waiting == "dwell":
                if self._state != "Idle" or self._queue:
                    return
                if self._dwell_until is None:
                    self._dwell_until = now + self._dwell_s
                if now < self._dwell_until:
                    return
                self._waiting, self._dwell_until = None, None
                self._lines.popleft()
                self._emit("ok")
                continue
            reply = self._execute(self._lines[0], now)
            if reply is None:
                return  # the line waits (planner full, homing, dwell) and keeps its place
            self._lines.popleft()
            if reply:
                self._emit(reply)

    def _execute(self, raw: str, now: float) -> str | None:
        """Run one line; returns its reply, "" for none yet, or None to retry it later."""
        if raw == "\x00overflow":
            return "error:11"
        if self._fail_next is not None:
            code, self._fail_next = self._fail_next, None
            return f"error:{code}"
        # GRBL drops spaces and control characters, upper-cases, and strips comments.
        line = re.sub(r"\([^)]*\)|;.*$", "", raw)
        line = "".join(c for c in line if c > " " and c != "\x7f").upper()
        if not line:
            return "ok"
        if line.startswith("$"):
            return self._system_command(line, now)
        if self._state == "Alarm":
            return "error:9"
        return self._gcode(line, now)

    # -- $ commands ------------------------------------------------------------------------

    def _system_command(self, line: str, now: float) -> str | None:
        idle_or_alarm = self._state in ("Idle", "Alarm")
        if line == "$":
            self._emit("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            return "ok"
        if line == "$G":
            self._emit(f"[GC:G{self._motion} G54 G17 {'G20' if self._inches else 'G21'} "
                       f"{'G90' if self._absolute else 'G91'} G94 M5 M9 T0 "
                       f"F{self._feed_rate:.0f} S0]")
            return "ok"
        if line == "$I":
            self._emit(f"[VER:{self.version}.20190825:]")
            self._emit(f"[OPT:V,{PLANNER_BLOCKS},128]")
            return "ok"
        if line == "$#":
            zero = ",".join("0.000" for _ in range(self._n))
            self._emit(f"[G54:{self._fmt(self._wco)}]")
            for name in ("G55", "G56", "G57", "G58", "G59", "G28", "G30", "G92"):
                self._emit(f"[{name}:{zero}]")
            self._emit("[TLO:0.000]")
            self._emit(f"[PRB:{zero}:0]")
            return "ok"
        if not idle_or_alarm:
            return "error:8"
        if line == "$$":
            for key in sorted(self._settings):
                value = self._settings[key]
                text = f"{int(value)}" if key in _INTEGER_SETTINGS else f"{value:.3f}"
                self._emit(f"${key}={text}")
            return "ok"
        if line == "$X":
            if self._state == "Alarm":
                self._emit("[MSG:Caution: Unlocked]")
                self._state = "Idle"
            return "ok"
        if line == "$H":
            if not self._settings[22]:
                return "error:5"
            self._state = "Home"
            self._waiting = "home"
            self._start_segment("home", self._pos.copy(), np.zeros(self._n),
                                self._settings[25], now)
            return ""  # "ok" once the cycle is done (see _advance)
        match = _SETTING.match(line)
        if match:
            return self._store_setting(int(match.group(1)), match.group(2))
        return "error:3"

    def _store_setting(self, key: int, text: str) -> str:
        if key not in self._settings:
            return "error:3"
        if not _NUMBER.fullmatch(text.encode()):
            return "error:2"
        value = float(text)
        if value < 0:
            return "error:4"
        if key == 20 and value and not self._settings[22]:
            return "error:10"
        self._settings[key] = int(value) if key in _INTEGER_SETTINGS else value
        return "ok"

    # -- g-code ----------------------------------------------------------------------------

    def _gcode(self, line: str, now: float) -> str | None:
        words: dict[str, float] = {}
        g_codes: list[float] = []
        m_codes: list[float] = []
        data = line.encode("ascii", "replace")
        i = 0
        while i < len(data):
            letter = chr(data[i])
            if not "A" <= letter <= "Z":
                return "error:1"
            number = _NUMBER.match(data, i + 1)
            if number is None:
                return "error:2"
            value = float(number.group())
            i = number.end()
            if letter == "G":
                g_codes.append(value)
            elif letter == "M":
                m_codes.append(value)
            elif letter in words:
                return "error:25"
            else:
                words[letter] = value

        motion: int | None = None
        dwell = machine_coords = False
        groups: set[str] = set()
        for g in g_codes:
            if g != int(g):
                return "error:20"
            g = int(g)
            group = {0: "motion", 1: "motion", 4: "non-modal", 53: "non-modal", 17: "plane",
                     18: "plane", 19: "plane", 20: "units", 21: "units", 90: "distance",
                     91: "distance", 94: "feed-mode", 54: "coord"}.get(g)
            if group is None:
                return "error:20"
            if group in groups:
                return "error:21"
            groups.add(group)
            if g in (0, 1):
                motion = g
            elif g == 4:
                dwell = True
            elif g == 53:
                machine_coords = True
            elif g in (20, 21):
                self._inches = g == 20
            elif g in (90, 91):
                self._absolute = g == 90
        for m in m_codes:
            if m not in (0, 1, 2, 3, 4, 5, 7, 8, 9, 30):
                return "error:20"
        for letter in words:
            if letter not in self.axes and letter not in "FNPST":
                return "error:20"
        if "F" in words:
            if words["F"] < 0:
                return "error:4"
            self._feed_rate = words["F"] * (25.4 if self._inches else 1.0)
        if motion is not None:
            self._motion = motion
        axis_words = {a: v for a, v in words.items() if a in self.axes}

        if dwell:
            if "P" not in words:
                return "error:28"
            if words["P"] < 0:
                return "error:4"
            self._dwell_s = words["P"]
            self._waiting = "dwell"
            return None  # answered by _run_lines once the planner has drained and P has passed
        if machine_coords and self._motion not in (0, 1):
            return "error:30"
        if not axis_words:
            return "ok"
        if self._motion == 1 and self._feed_rate <= 0:
            return "error:22"
        if len(self._queue) >= PLANNER_BLOCKS:
            return None

        scale = 25.4 if self._inches else 1.0
        target = self._gc_pos.copy()
        for letter, value in axis_words.items():
            k = self.axes.index(letter)
            if machine_coords:
                target[k] = value * scale
            elif self._absolute:
                target[k] = value * scale + self._wco[k]
            else:
                target[k] += value * scale
        target = self._steps(target)

        if self._settings[20]:
            travel = self._setting_axis(130)
            if np.any(target > 0) or np.any(target < -travel):
                if self._state in ("Run", "Hold") and not self._hold_complete:
                    # Decelerate first so the position is kept, then alarm (limits_soft_check).
                    self._feed_hold(now)
                    self._soft_limit_pending = True
                    return ""
                self._soft_limit_alarm()
                return ""
        if np.allclose(target, self._gc_pos):
            return "ok"  # a zero-length block is never planned
        feed = self._feed_rate if self._motion == 1 else math.inf
        self._queue.append((target, feed))
        self._gc_pos = target
        if self._state == "Idle":
            self._state = "Run"
            self._advance(now)
        return "ok"

    # -- reports ---------------------------------------------------------------------------

    def _fmt(self, values: np.ndarray) -> str:
        return ",".join(f"{v:.3f}" for v in values)

    def _status_report(self, now: float) -> str:
        pos = self._steps(self._position(now))
        fields = [self._state_word()]
        if int(self._settings[10]) & 1:
            fields.append(f"MPos:{self._fmt(pos)}")
        else:
            fields.append(f"WPos:{self._fmt(pos - self._wco)}")
        if int(self._settings[10]) & 2:
            fields.append(f"Bf:{PLANNER_BLOCKS - len(self._queue)},{127 - len(self._rx)}")
        fields.append(f"FS:{self._velocity(now) * 60.0:.0f},0")
        busy = self._state in ("Run", "Hold", "Home", "Jog")
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = (_REPORT_WCO_BUSY if busy else _REPORT_WCO_IDLE) - 1
            if self._ovr_counter == 0:
                self._ovr_counter = 1
            fields.append(f"WCO:{self._fmt(self._wco)}")
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = (_REPORT_OVR_BUSY if busy else _REPORT_OVR_IDLE) - 1
            fields.append("Ov:100,100,100")
        return "<" + "|".join(fields) + ">"


@dataclass(frozen=True)
class _Segment:
    """Straight-line motion from rest or speed `v0` to rest, trapezoidal in time.

    Accelerates at `accel` from `v0` to `vpeak` (<= `vmax`), cruises, decelerates to rest
    after `length` units along `unit`; times are seconds from `t0` (time.monotonic())."""

    start: np.ndarray
    unit: np.ndarray
    length: float
    v0: float
    vmax: float
    accel: float
    t0: float
    vpeak: float
    t_acc: float
    t_cruise: float
    t_dec: float

    @staticmethod
    def plan(start: np.ndarray, unit: np.ndarray, length: float, v0: float, vmax: float,
             accel: float, t0: float) -> "_Segment":
        if length <= 0:
            return _Segment(start, unit, 0.0, 0.0, vmax, accel, t0, 0.0, 0.0, 0.0, 0.0)
        # Peak speed where the acceleration and deceleration ramps meet:
        # (vp² - v0²)/2a + vp²/2a = L; a hold (v0² = 2aL) is deceleration only.
        vpeak = min(vmax, math.sqrt(accel * length + 0.5 * v0 * v0))
        vpeak = max(vpeak, v0)
        d_acc = (vpeak ** 2 - v0 ** 2) / (2 * accel)
        d_dec = vpeak ** 2 / (2 * accel)
        cruise = max(length - d_acc - d_dec, 0.0)
        return _Segment(start, unit, length, v0, vmax, accel, t0, vpeak,
                        (vpeak - v0) / accel, cruise / vpeak, vpeak / accel)

    @property
    def total(self) -> float:
        return self.t_acc + self.t_cruise + self.t_dec

    def distance(self, t: float) -> float:
        t = min(max(t, 0.0), self.total)
        if t <= self.t_acc:
            return self.v0 * t + 0.5 * self.accel * t * t
        d_acc = self.v0 * self.t_acc + 0.5 * self.accel * self.t_acc ** 2
        if t <= self.t_acc + self.t_cruise:
            return d_acc + self.vpeak * (t - self.t_acc)
        td = t - self.t_acc - self.t_cruise
        return min(d_acc + self.vpeak * self.t_cruise + self.vpeak * td - 0.5 * self.accel * td * td,
                   self.length)

    def speed(self, t: float) -> float:
        if t <= 0 or t >= self.total:
            return 0.0 if t >= self.total else self.v0
        if t <= self.t_acc:
            return self.v0 + self.accel * t
        if t <= self.t_acc + self.t_cruise:
            return self.vpeak
        return max(self.vpeak - self.accel * (t - self.t_acc - self.t_cruise), 0.0)

    def point(self, t: float) -> np.ndarray:
        return self.start + self.unit * self.distance(t)

    def time_at(self, s: float) -> float:
        """Time at which `s` units have been covered (bisection on the monotonic profile)."""
        lo, hi = 0.0, self.total
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self.distance(mid) < s:
                lo = mid
            else:
                hi = mid
        return hi
