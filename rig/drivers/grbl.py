"""The turntable on a GRBL 1.1 controller, spoken to over its serial line protocol.

GRBL (gnea/grbl wiki, "Grbl v1.1 Interface") answers every line it receives with ``ok`` or
``error:N`` once the line is parsed and its motion queued, not when the motion ends; the
end of a move is seen in the ``?`` realtime status reports (``<Idle|MPos:...>``). Pushed
lines (``ALARM:N``, ``[MSG:...]``, the ``Grbl 1.1h ['$' for help]`` banner after a reset)
may come at any time, in between replies. This driver reads one line at a time against a
deadline, sorts every line it reads into one of those kinds, and never waits without one.

The table's angle is mapped 1:1 onto one GRBL axis in millimetre mode (1 unit = 1°); GRBL's
steps per unit (``$10x``), maximum rate (``$11x``) and acceleration (``$12x``) are set for the
table's gearing on the controller. Targets and positions are in GRBL's work coordinates (the
frame of ``G90 G1``), computed from ``MPos`` and ``WCO``, or read from ``WPos`` when the
controller reports that (``$10``).

Faults: ``error:N`` replies and ``ALARM:N`` pushes become `DeviceError` with GRBL's own
explanation (tables below, from the GRBL 1.1 documentation); an alarm leaves the controller
locked until `reset_fault()` (soft reset, then ``$X``), `home()` or a new `connect()`. A move
that does not end in time raises `DeviceTimeout` after a feed hold and a reset, so the axis
does not keep turning. A closed or lost port raises `ConnectionLost` and leaves the driver
disconnected.
"""
from __future__ import annotations

import logging
import re
import threading
import time
from dataclasses import dataclass
from typing import Callable, NoReturn

import numpy as np
import serial

from rig.errors import ConnectionLost, DeviceError, DeviceTimeout
from rig.interfaces import DeviceStatus, Turntable

log = logging.getLogger(__name__)

#: GRBL 1.1 ``error:N`` codes (doc/csv/error_codes_en_US.csv of gnea/grbl).
ERROR_CODES: dict[int, str] = {
    1: "G-code words consist of a letter and a value; letter was not found",
    2: "missing the expected G-code word value or numeric value format is not valid",
    3: "Grbl '$' system command was not recognized or supported",
    4: "negative value received for an expected positive value",
    5: "homing cycle failure: homing is not enabled via settings ($22)",
    6: "minimum step pulse time must be greater than 3 µs",
    7: "EEPROM read failed; affected settings restored to defaults",
    8: "Grbl '$' command cannot be used unless Grbl is idle",
    9: "G-code commands are locked out during alarm or jog state",
    10: "soft limits cannot be enabled without homing also enabled",
    11: "maximum characters per line exceeded; the line was not executed",
    12: "a '$' setting value would make the step rate exceed the maximum supported",
    13: "safety door detected as opened and door state initiated",
    14: "build info or startup line exceeded the EEPROM line length limit; not stored",
    15: "jog target exceeds machine travel; jog command ignored",
    16: "jog command has no '=' or contains prohibited g-code",
    17: "laser mode requires PWM output",
    20: "unsupported or invalid g-code command found in block",
    21: "more than one g-code command from the same modal group found in block",
    22: "feed rate has not yet been set or is undefined",
    23: "g-code command in block requires an integer value",
    24: "more than one g-code command that requires axis words found in block",
    25: "repeated g-code word found in block",
    26: "no axis words found in block for a g-code command or modal state that requires them",
    27: "line number value is invalid",
    28: "g-code command is missing a required value word",
    29: "G59.x work coordinate systems are not supported",
    30: "G53 only allowed with G0 and G1 motion modes",
    31: "axis words found in block when no command or current modal state uses them",
    32: "G2 and G3 arcs require at least one in-plane axis word",
    33: "motion command target is invalid",
    34: "arc radius value is invalid",
    35: "G2 and G3 arcs require at least one in-plane offset word",
    36: "unused value words found in block",
    37: "G43.1 dynamic tool length offset is not assigned to the configured tool length axis",
    38: "tool number greater than max supported value",
}

#: GRBL 1.1 ``ALARM:N`` codes (doc/csv/alarm_codes_en_US.csv of gnea/grbl).
ALARM_CODES: dict[int, str] = {
    1: "hard limit triggered; machine position is likely lost, re-homing is recommended",
    2: "soft limit: g-code motion target exceeds machine travel; machine position retained",
    3: "reset while in motion; machine position is likely lost, re-homing is recommended",
    4: "probe fail: probe not in the expected initial state before the probe cycle",
    5: "probe fail: probe did not contact the workpiece within the programmed travel",
    6: "homing fail: the active homing cycle was reset",
    7: "homing fail: safety door was opened during the homing cycle",
    8: "homing fail: pull-off travel failed to clear the limit switch",
    9: "homing fail: could not find the limit switch within the search distance",
    10: "homing fail: second limit switch of a dual axis not found",
}

_STATES = {"Idle": "idle", "Run": "moving", "Jog": "moving", "Home": "moving",
           "Hold": "hold", "Door": "hold", "Alarm": "alarm", "Check": "idle", "Sleep": "alarm"}
_AXES = "XYZA"
_BANNER = re.compile(r"Grbl (\d+\.\d+[a-z]?) \['\$' for help\]")
_STATUS = re.compile(r"<([A-Za-z]+)(?::(\d+))?((?:\|[^|<>]*)*)>")
_ERROR = re.compile(r"error:(\d+)")
_ALARM = re.compile(r"ALARM:(\d+)")
_SETTING = re.compile(r"\$(\d+)=(-?\d+(?:\.\d*)?)")
_PORT_TIMEOUT_S = 0.02      # longest single blocking read; every wait loops on its own deadline
_MAX_PARTIAL_LINE = 512     # GRBL lines are < 100 bytes; more without a newline is noise


def error_text(code: int) -> str:
    return ERROR_CODES.get(code, "unknown GRBL error code")


def alarm_text(code: int) -> str:
    return ALARM_CODES.get(code, "unknown GRBL alarm code")


@dataclass(frozen=True)
class StatusReport:
    """One parsed GRBL 1.1 realtime status report.

    Attributes
    ----------
    state : str
        Machine state word: "Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home",
        "Sleep".
    substate : int or None
        The code after the colon (``Hold:0`` held, ``Hold:1`` still decelerating).
    mpos, wpos, wco : tuple of float or None
        Machine position, work position and work coordinate offset, one value per axis in
        GRBL units; a report carries MPos or WPos, and WCO only now and then.
    feed : float or None
        Current feed rate, units/min (``FS:`` or ``F:``).
    """

    state: str
    substate: int | None
    mpos: tuple[float, ...] | None
    wpos: tuple[float, ...] | None
    wco: tuple[float, ...] | None
    feed: float | None

    @property
    def word(self) -> str:
        return self.state if self.substate is None else f"{self.state}:{self.substate}"

    @staticmethod
    def parse(line: str) -> "StatusReport":
        """Parse ``<State|Field:values|...>``; raises ValueError naming what is malformed."""
        match = _STATUS.fullmatch(line)
        if match is None or match.group(1) not in _STATES:
            raise ValueError(f"not a GRBL 1.1 status report: {line!r}")
        values: dict[str, tuple[float, ...]] = {}
        for field_text in match.group(3).split("|")[1:]:
            key, sep, data = field_text.partition(":")
            if key in ("MPos", "WPos", "WCO", "FS", "F"):
                if not sep:
                    raise ValueError(f"status report field {field_text!r} has no values: {line!r}")
                try:
                    values[key] = tuple(float(v) for v in data.split(","))
                except ValueError:
                    raise ValueError(f"status report field {field_text!r} is not numeric: "
                                     f"{line!r}") from None
        if "MPos" not in values and "WPos" not in values:
            raise ValueError(f"status report has neither MPos nor WPos: {line!r}")
        feed = values.get("FS", values.get("F"))
        return StatusReport(match.group(1), None if match.group(2) is None else int(match.group(2)),
                            values.get("MPos"), values.get("WPos"), values.get("WCO"),
                            None if feed is None else feed[0])


def _num(x: float) -> str:
    """A g-code number: fixed point, 3 decimals at most (GRBL reads no exponents)."""
    text = f"{x:.3f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


class GrblTurntable(Turntable):
    """A turntable driven as one axis of a GRBL 1.1 controller.

    One move at a time; `status()`, `position` and `stop()` may be called from other threads
    while it runs (each waits for at most the one exchange in flight, and a `stop()` makes the
    running `move_to` raise).

    Parameters
    ----------
    name : str
        Device name used in errors.
    port : str
        Serial device (``/dev/ttyUSB0``) or any pyserial URL (``socket://127.0.0.1:2323``).
    baudrate : int
        GRBL 1.1 speaks 115200 baud unless rebuilt.
    axis : "X", "Y", "Z" or "A"
        The GRBL axis the table's stepper is wired to.
    feed_deg_per_min : float
        Feed of every move, °/min (GRBL caps it at the axis' ``$11x`` maximum rate).
    limits_deg : (float, float) or None
        Soft limits checked before anything is sent; None for a table that turns freely.
    move_timeout_s : float
        Default bound on a move or a homing cycle.
    banner_timeout_s : float
        Time for the banner to arrive after a soft reset (an Arduino that reboots when the
        port opens needs about 2 s).
    reply_timeout_s : float
        Time for an ``ok`` / ``error`` reply or a status report.
    poll_interval_s : float
        Pause between status polls while a move runs (GRBL recommends at most 5–10 Hz on
        an 8-bit controller; faster polls cost it CPU time).
    """

    driver = "grbl"

    def __init__(self, name: str = "turntable", port: str = "/dev/ttyUSB0",
                 baudrate: int = 115200, axis: str = "X", feed_deg_per_min: float = 3600.0,
                 limits_deg: tuple[float, float] | None = None, move_timeout_s: float = 60.0,
                 banner_timeout_s: float = 5.0, reply_timeout_s: float = 2.0,
                 poll_interval_s: float = 0.05) -> None:
        super().__init__(name, limits_deg, move_timeout_s)
        if axis not in _AXES:
            raise ValueError(f"{name}: GRBL axis {axis!r} is not one of {list(_AXES)}")
        for label, value in (("feed_deg_per_min", feed_deg_per_min),
                             ("banner_timeout_s", banner_timeout_s),
                             ("reply_timeout_s", reply_timeout_s),
                             ("poll_interval_s", poll_interval_s)):
            if not value > 0:
                raise ValueError(f"{name}: {label} must be > 0, got {value}")
        self.port = port
        self.baudrate = baudrate
        self.axis = axis
        self.feed_deg_per_min = float(feed_deg_per_min)
        self.banner_timeout_s = banner_timeout_s
        self.reply_timeout_s = reply_timeout_s
        self.poll_interval_s = poll_interval_s
        self._index = _AXES.index(axis)
        self._ser: serial.SerialBase | None = None
        self._rx = bytearray()
        # Re-entrant: a stop() from another thread waits for at most one exchange in flight.
        self._lock = threading.RLock()
        self._stops = 0
        self._wco: np.ndarray | None = None
        self._alarm: int | None = None   # code of the alarm the controller is in; 0: no code
        self._critical = False           # "[MSG:Reset to continue]": only a reset is heard
        self.version: str | None = None
        self.settings: dict[int, float] = {}
        self.garbled_lines = 0
        self.startup_alarm: str | None = None
        self.last_alarm: str | None = None

    @classmethod
    def from_config(cls, kind: str, section, description, context: dict) -> "GrblTurntable":
        """Registry factory: a `rig.config.GrblTurntableConfig` section → a driver."""
        return cls(name=kind, port=section.port, baudrate=section.baudrate, axis=section.axis,
                   feed_deg_per_min=section.feed_deg_per_min, limits_deg=section.limits_deg,
                   move_timeout_s=section.move_timeout_s,
                   banner_timeout_s=section.banner_timeout_s,
                   reply_timeout_s=section.reply_timeout_s,
                   poll_interval_s=section.poll_interval_s)

    # -- life cycle ------------------------------------------------------------------------

    def _connect(self) -> None:
        action = f"connecting to {self.port}"
        try:
            self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate,
                                              timeout=_PORT_TIMEOUT_S,
                                              write_timeout=self.reply_timeout_s)
        except (serial.SerialException, OSError, ValueError) as e:
            raise ConnectionLost(self.name, action, f"cannot open {self.port!r}: {e}") from None
        self._rx.clear()
        self._alarm, self._critical, self._wco = None, False, None
        self.startup_alarm = None
        try:
            with self._lock:
                try:
                    self._ser.reset_input_buffer()  # a power-up banner or stale replies
                except (serial.SerialException, OSError) as e:
                    self._lose(action, e)
                self._reset(action, connecting=True)
                self.settings = self._read_settings(action)
                if int(self.settings.get(13, 0)):
                    raise DeviceError(self.name, action,
                                      "the controller reports in inches ($13=1); set $13=0 so "
                                      "that 1 unit = 1°")
                self._query(action)
        except BaseException:
            self._drop_port()
            raise

    def _close(self) -> None:
        self._drop_port()

    def close(self) -> None:
        """Stop the axis and release the port; a link lost on the way is logged, not raised."""
        try:
            super().close()
        except ConnectionLost as e:
            log.warning("%s", e)

    def make_safe(self) -> None:
        """Stop the axis; a link that is already gone cannot be commanded and is left be."""
        if self._connected and self._ser is not None:
            self._stop()

    def _drop_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def _lose(self, action: str, err: Exception) -> NoReturn:
        self._drop_port()
        self._connected = False
        raise ConnectionLost(self.name, action, f"link to {self.port} lost: {err}") from None

    # -- motion ----------------------------------------------------------------------------

    @property
    def position(self) -> float:
        self._require("reading its position")
        with self._lock:
            self._absorb("reading its position")
            if self._critical:
                raise DeviceError(self.name, "reading its position",
                                  f"controller is halted ({self._alarm_phrase()}) and reports "
                                  f"nothing until reset_fault()")
            return self._work_position(self._query("reading its position", alarms_ok=True),
                                       "reading its position")

    def _move_to(self, deg: float, timeout_s: float) -> float:
        action = f"moving to {deg:.3f}°"
        deadline = time.monotonic() + timeout_s
        with self._lock:
            stops = self._stops
            self._absorb(action)
            self._require_unlocked(action)
            try:
                self._command(f"G1 {self.axis}{_num(deg)} F{_num(self.feed_deg_per_min)}", action,
                              min(self.reply_timeout_s, timeout_s))
            except DeviceTimeout as e:
                raise DeviceTimeout(self.name, action, e.reason + self._halt(action)) from None
        moved, idle_polls = False, 0
        while True:
            with self._lock:
                if self._stops != stops:
                    raise DeviceError(self.name, action, "interrupted by stop()")
                try:
                    report = self._query(action)
                except DeviceTimeout as e:
                    # A controller that stops answering may still be turning the table.
                    raise DeviceTimeout(self.name, action, e.reason + self._halt(action)) from None
            pos = self._work_position(report, action)
            if report.state == "Alarm":
                self._alarm = self._alarm if self._alarm is not None else 0
                raise DeviceError(self.name, action,
                                  f"controller went into alarm at {pos:.3f}° "
                                  f"({self._alarm_phrase()}); call reset_fault() or home()")
            if report.state == "Idle":
                idle_polls += 1
                at_target = abs(pos - deg) <= self._tolerance()
                if at_target:
                    return pos
                if moved or idle_polls >= 3:
                    raise DeviceError(self.name, action,
                                      f"controller is idle at {pos:.3f}°, not at the target "
                                      f"(tolerance {self._tolerance():.4f}°)")
            else:
                moved = True
            now = time.monotonic()
            if now >= deadline:
                with self._lock:
                    note = self._halt(action)
                raise DeviceTimeout(self.name, action,
                                    f"move did not finish within {timeout_s:.3f} s; last reported "
                                    f"position {pos:.3f}° ({report.word}); feed hold sent{note}")
            time.sleep(min(self.poll_interval_s, deadline - now))

    def _home(self, timeout_s: float) -> float:
        action = "homing"
        with self._lock:
            self._absorb(action)
            if self._critical or self._alarm is not None:
                self._reset(action)
            try:
                self._command("$H", action, timeout_s, what="end of the homing cycle")
            except DeviceTimeout as e:
                # A feed hold is ignored while homing; only a reset (ALARM:6) ends the cycle.
                raise DeviceTimeout(self.name, action, e.reason + self._reset_quietly(action)) from None
            self._alarm = None
            return self._work_position(self._query(action), action)

    def _stop(self) -> None:
        self._stops += 1
        with self._lock:
            action = "stopping"
            self._absorb(action, resets_ok=True)
            if self._critical or self._alarm is not None:
                # An alarm has already halted the axis; unlocking it is reset_fault()'s call.
                return
            self._halt(action, raise_errors=True)

    def reset_fault(self) -> None:
        """Clear an alarm: soft reset (needed after a hard or soft limit), then ``$X``.

        Leaves the controller idle and unlocked at the position it reports. After ALARM:1 or
        ALARM:3 the position may be off by lost steps; `home()` re-references it."""
        self._require("resetting a fault")
        with self._lock:
            self._reset("resetting a fault")

    # -- status ----------------------------------------------------------------------------

    def status(self) -> DeviceStatus:
        if not self._connected or self._ser is None:
            return DeviceStatus(self.name, self.driver, False, "disconnected", {"port": self.port})
        detail: dict = {"port": self.port, "axis": self.axis, "version": self.version,
                        "garbled_lines": self.garbled_lines, "startup_alarm": self.startup_alarm,
                        "last_alarm": self.last_alarm}
        try:
            with self._lock:
                self._absorb("reading its status")
                if self._critical:
                    # GRBL's critical-event loop answers nothing, not even "?", until a reset.
                    return DeviceStatus(self.name, self.driver, True, "alarm", {
                        **detail, "grbl_state": "Alarm", "alarm": self._alarm_phrase(),
                        "error": "halted until reset_fault() (GRBL: 'Reset to continue')"})
                report = self._query("reading its status", alarms_ok=True)
                mpos, wpos = self._positions(report, "reading its status")
        except ConnectionLost as e:
            return DeviceStatus(self.name, self.driver, False, "disconnected",
                                {**detail, "error": e.reason})
        except DeviceError as e:
            state = "alarm" if self._critical or self._alarm is not None else "fault"
            return DeviceStatus(self.name, self.driver, True, state,
                                {**detail, "alarm": self._alarm_phrase(), "error": e.reason})
        state = _STATES[report.state]
        if self._alarm is not None and state != "alarm":
            self._alarm = None
        return DeviceStatus(self.name, self.driver, True, state, {
            **detail, "grbl_state": report.word, "mpos": mpos.tolist(), "wpos": wpos.tolist(),
            "position_deg": float(wpos[self._index]), "feed_deg_per_min": report.feed,
            "alarm": self._alarm_phrase() if state == "alarm" else None})

    # -- protocol --------------------------------------------------------------------------

    def _reset(self, action: str, connecting: bool = False) -> None:
        """Soft reset, wait for the banner, unlock an alarm the reset leaves, restore modes."""
        self._write(b"\x18", action)
        _, version = self._wait(action, self.banner_timeout_s, lambda k: k == "banner",
                                "GRBL banner (\"Grbl 1.1x ['$' for help]\") after a soft reset (wrong "
                                "port or baud rate, or not a GRBL controller)",
                                resets_ok=True, alarms_ok=True, no_reply=ConnectionLost)
        if not version.startswith("1.1"):
            raise DeviceError(self.name, action,
                              f"controller is Grbl {version}; this driver speaks GRBL 1.1")
        self.version = version
        self._critical = False
        report = self._query(action, resets_ok=True, alarms_ok=True)
        if report.state == "Alarm" or self._alarm is not None:
            phrase = self._alarm_phrase()
            if connecting:
                self.startup_alarm = phrase
                log.warning("%s: controller at %s was locked (%s); unlocking with $X",
                            self.name, self.port, phrase)
            else:
                log.warning("%s: while %s: reset left the controller in alarm (%s); unlocking "
                            "with $X", self.name, action, phrase)
            self._command("$X", action, self.reply_timeout_s)
            self._alarm = None
        self._command("G21 G90 G94", action, self.reply_timeout_s)

    def _halt(self, action: str, raise_errors: bool = False) -> str:
        """Feed hold, wait for it to complete, then reset to flush the planner.

        Returns "" or, unless `raise_errors`, a note on what failed."""
        try:
            self._write(b"!", action)
            deadline = time.monotonic() + self.reply_timeout_s
            while True:
                report = self._query(action, alarms_ok=True)
                if report.state in ("Idle", "Alarm") or report.word == "Hold:0":
                    break
                if time.monotonic() >= deadline:
                    log.warning("%s: while %s: feed hold did not complete within %.2f s (%s); "
                                "resetting anyway", self.name, action, self.reply_timeout_s,
                                report.word)
                    break
                time.sleep(self.poll_interval_s)
            if not self._critical:
                self._reset(action)
            return ""
        except DeviceError as e:
            if raise_errors or isinstance(e, ConnectionLost):
                raise
            return f"; stopping failed: {e.reason}"

    def _reset_quietly(self, action: str) -> str:
        try:
            self._reset(action)
            return "; controller reset"
        except ConnectionLost:
            raise
        except DeviceError as e:
            return f"; reset failed: {e.reason}"

    def _read_settings(self, action: str) -> dict[int, float]:
        settings: dict[int, float] = {}
        for kind, payload in self._command("$$", action, self.reply_timeout_s):
            if kind == "setting":
                settings[payload[0]] = payload[1]
        return settings

    def _command(self, line: str, action: str, timeout_s: float,
                 what: str | None = None) -> list[tuple[str, object]]:
        """Send one line, wait for its ``ok``; returns the pushed lines read before it."""
        self._write(line.encode("ascii") + b"\n", action)
        info: list[tuple[str, object]] = []

        def accept(kind: str) -> bool:
            return kind in ("ok", "error")

        kind, payload = self._wait(action, timeout_s, accept, what or f"reply to {line!r}",
                                   collect=info)
        if kind == "error":
            raise DeviceError(self.name, action,
                              f"GRBL answered error:{payload} to {line!r}: {error_text(payload)}")
        return info

    def _query(self, action: str, resets_ok: bool = False, alarms_ok: bool = False) -> StatusReport:
        self._write(b"?", action)
        _, report = self._wait(action, self.reply_timeout_s, lambda k: k == "status",
                               "status report", resets_ok=resets_ok, alarms_ok=alarms_ok)
        return report

    def _absorb(self, action: str, resets_ok: bool = False) -> None:
        """Read what has arrived unasked (pushed alarms, late replies) without waiting."""
        self._wait(action, 0.0, lambda k: False, "", alarms_ok=True, resets_ok=resets_ok,
                   no_reply=None)

    def _wait(self, action: str, timeout_s: float, accept: Callable[[str], bool], what: str, *,
              resets_ok: bool = False, alarms_ok: bool = False, collect: list | None = None,
              no_reply: type[DeviceError] | None = DeviceTimeout) -> tuple[str, object]:
        """Read lines until one of a kind `accept` wants, handling every other line on the way.

        Raises `no_reply` (DeviceTimeout by default) naming `what` when `timeout_s` passes;
        with `no_reply=None` returns ("", None) instead."""
        deadline = time.monotonic() + timeout_s
        while True:
            line = self._read_line(deadline, action)
            if line is None:
                if no_reply is None:
                    return "", None
                raise no_reply(self.name, action, f"no {what} within {timeout_s:.3f} s")
            kind, payload = self._classify(line)
            if kind == "garbled":
                self.garbled_lines += 1
                log.warning("%s: while %s: ignoring unexpected line from GRBL: %r",
                            self.name, action, line)
                continue
            if kind == "status":
                self._note_wco(payload)
            elif kind == "alarm":
                self._alarm = payload
                self.last_alarm = f"ALARM:{payload}: {alarm_text(payload)}"
            elif kind == "msg":
                self._note_message(payload, action)
            elif kind == "banner":
                self._wco = None  # the first report after a reset carries WCO again
            if accept(kind):
                return kind, payload
            if kind == "alarm" and not alarms_ok:
                raise DeviceError(self.name, action,
                                  f"ALARM:{payload}: {alarm_text(payload)}; call reset_fault() "
                                  f"or home() to unlock")
            if kind == "banner" and not resets_ok:
                raise DeviceError(self.name, action,
                                  f"controller reset unexpectedly (banner {line!r}): queued "
                                  f"motion and modal state are lost")
            if kind in ("msg", "setting") and collect is not None:
                collect.append((kind, payload))
            elif kind in ("ok", "error"):
                log.info("%s: while %s: ignoring %r that answers no pending line",
                            self.name, action, line)

    def _classify(self, line: str) -> tuple[str, object]:
        if line == "ok":
            return "ok", None
        if line.startswith("<"):
            try:
                return "status", StatusReport.parse(line)
            except ValueError:
                return "garbled", None
        for kind, pattern in (("error", _ERROR), ("alarm", _ALARM)):
            match = pattern.fullmatch(line)
            if match:
                return kind, int(match.group(1))
        match = _BANNER.fullmatch(line)
        if match:
            return "banner", match.group(1)
        if line.startswith("[") and line.endswith("]"):
            return "msg", line[1:-1]
        match = _SETTING.fullmatch(line)
        if match:
            return "setting", (int(match.group(1)), float(match.group(2)))
        if line.startswith(">") and (line.endswith(":ok") or ":error:" in line):
            return "msg", line  # a startup block ($N) being executed
        return "garbled", None

    def _note_message(self, payload: str, action: str) -> None:
        if payload == "MSG:Reset to continue":
            self._critical = True
        elif payload == "MSG:'$H'|'$X' to unlock":
            self._alarm = self._alarm if self._alarm is not None else 0
        elif payload == "MSG:Caution: Unlocked":
            self._alarm = None
        elif payload.startswith("MSG:"):
            log.info("%s: while %s: GRBL says %s", self.name, action, payload[4:])

    def _note_wco(self, report: StatusReport) -> None:
        if report.wco is not None:
            self._wco = np.asarray(report.wco, float)

    def _read_line(self, deadline: float, action: str) -> str | None:
        """The next non-empty line, or None once `deadline` (time.monotonic()) has passed."""
        while True:
            end = self._rx.find(b"\n")
            if end >= 0:
                raw = bytes(self._rx[:end])
                del self._rx[:end + 1]
                text = raw.decode("ascii", "replace").strip()
                if text:
                    return text
                continue
            if len(self._rx) > _MAX_PARTIAL_LINE:
                self.garbled_lines += 1
                log.warning("%s: while %s: discarding %d bytes without a line end from GRBL",
                            self.name, action, len(self._rx))
                self._rx.clear()
            block = time.monotonic() < deadline
            if not self._fill(action, block) and not block:
                return None

    def _fill(self, action: str, block: bool) -> bool:
        ser = self._ser
        if ser is None:
            raise ConnectionLost(self.name, action, f"port {self.port} is closed")
        try:
            waiting = ser.in_waiting
            if waiting:
                data = ser.read(waiting)
            elif block:
                data = ser.read(1)  # returns at the first byte or after _PORT_TIMEOUT_S
            else:
                return False
        except (serial.SerialException, OSError) as e:
            self._lose(action, e)
        self._rx += data
        return bool(data)

    def _write(self, data: bytes, action: str) -> None:
        ser = self._ser
        if ser is None:
            raise ConnectionLost(self.name, action, f"port {self.port} is closed")
        try:
            ser.write(data)
        except (serial.SerialException, OSError) as e:
            self._lose(action, e)

    # -- positions -------------------------------------------------------------------------

    def _positions(self, report: StatusReport, action: str) -> tuple[np.ndarray, np.ndarray]:
        """(MPos, WPos), each (n_axes,) float64 in GRBL units (= degrees on our axis)."""
        wco = self._wco
        if wco is None:
            wco = np.zeros(len(report.mpos or report.wpos))
        if report.mpos is not None:
            mpos = np.asarray(report.mpos, float)
            wpos = mpos - wco
        else:
            wpos = np.asarray(report.wpos, float)
            mpos = wpos + wco
        if len(mpos) <= self._index:
            raise DeviceError(self.name, action,
                              f"status report has {len(mpos)} axes; axis {self.axis} is missing")
        return mpos, wpos

    def _work_position(self, report: StatusReport, action: str) -> float:
        return float(self._positions(report, action)[1][self._index])

    def _tolerance(self) -> float:
        """How far a finished move may lie from its target: half a step plus the 0.001
        rounding of reports."""
        steps = self.settings.get(100 + self._index)
        return 0.01 if not steps else 0.5 / steps + 0.0015

    def _alarm_phrase(self) -> str:
        if self._alarm is None:
            return "no alarm"
        if self._alarm == 0:
            return "locked: homing or $X required"
        return f"ALARM:{self._alarm}: {alarm_text(self._alarm)}"

    def _require_unlocked(self, action: str) -> None:
        if self._critical or self._alarm is not None:
            raise DeviceError(self.name, action,
                              f"controller is in alarm ({self._alarm_phrase()}); call "
                              f"reset_fault() or home() first; nothing was sent")
