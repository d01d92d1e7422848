"""The arm's positioning drive over Modbus TCP or RTU (pymodbus synchronous clients).

The drive exposes holding registers (addresses from `rig.config.ModbusRegisters`; README,
"Arm register map"): target position (int32, 0.01°, high word first), speed (uint16,
0.1 °/s), command (1 move, 2 home, 3 stop, 4 reset fault), actual position (int32, 0.01°),
status bits (0 ready, 1 moving, 2 homed, 3 fault, 4 limit) and a fault code.

A move writes target, speed and the move command (one request when the three are
contiguous, as by default), then polls actual position, status and fault code (one read
when contiguous) until the drive is still within tolerance of the target, bounded in time;
on timeout it sends stop. One `ModbusArm` may be stopped from another thread while a move
waits: pymodbus serialises the transactions. Every failure comes out as a `rig.errors.DeviceError` naming the arm and
what it was doing: Modbus exception responses by name, a lost link as `ConnectionLost`, a
silent drive as `DeviceTimeout`, the drive's fault bit with its fault code, the limit bit
as `LimitSwitchTripped`.
"""
from __future__ import annotations

import enum
import logging
import time
from dataclasses import dataclass
from typing import Any, Callable
from urllib.parse import parse_qsl

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from rig.config import ModbusArmConfig, ModbusRegisters
from rig.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout
from rig.interfaces import Arm, DeviceStatus

log = logging.getLogger(__name__)

CMD_MOVE, CMD_HOME, CMD_STOP, CMD_RESET = 1, 2, 3, 4
_INT32 = ModbusTcpClient.DATATYPE.INT32


class StatusBits(enum.IntFlag):
    """The drive's status register."""

    READY = 1 << 0
    MOVING = 1 << 1
    HOMED = 1 << 2
    FAULT = 1 << 3
    LIMIT = 1 << 4


class LimitSwitchTripped(DeviceError):
    """The drive stopped on a hardware limit switch (its limit bit is set)."""


@dataclass(frozen=True)
class TcpEndpoint:
    """``tcp://host[:port]`` (port 502 by default)."""

    host: str
    port: int = 502


@dataclass(frozen=True)
class RtuEndpoint:
    """``rtu://PORT[?baudrate=19200&parity=N&stopbits=1&bytesize=8]``.

    PORT is a device path (``rtu:///dev/ttyUSB1``) or any pyserial URL
    (``rtu://socket://127.0.0.1:5020``)."""

    port: str
    baudrate: int = 19200
    parity: str = "N"
    stopbits: int = 1
    bytesize: int = 8


def parse_modbus_url(url: str) -> TcpEndpoint | RtuEndpoint:
    """Parse the arm's ``url`` setting; raise `ConfigError` naming what is wrong."""
    where = f"[arm] url = {url!r}"
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise ConfigError(f"{where}: not a URL; expected tcp://host:port or rtu:///dev/ttyX")
    scheme = scheme.lower()
    if scheme == "tcp":
        hostport, _, tail = rest.partition("/")
        if tail or "?" in hostport:
            raise ConfigError(f"{where}: a tcp URL has no path or query, only tcp://host:port")
        if hostport.startswith("["):  # IPv6 literal: [::1]:502
            host, bracket, after = hostport[1:].partition("]")
            if not bracket or (after and not after.startswith(":")):
                raise ConfigError(f"{where}: malformed IPv6 address")
            port_text = after[1:]
        else:
            host, _, port_text = hostport.rpartition(":") if ":" in hostport else (hostport, "", "")
        if not host:
            raise ConfigError(f"{where}: the host is missing")
        if not port_text:
            return TcpEndpoint(host)
        if not port_text.isdigit() or not 0 < int(port_text) < 65536:
            raise ConfigError(f"{where}: port {port_text!r} is not a number in 1..65535")
        return TcpEndpoint(host, int(port_text))
    if scheme == "rtu":
        port, _, query = rest.partition("?")
        if not port:
            raise ConfigError(f"{where}: the serial port is missing (rtu:///dev/ttyUSB1)")
        options: dict[str, Any] = {}
        for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=False):
            if key in options:
                raise ConfigError(f"{where}: {key} is given twice")
            options[key] = value
        unknown = set(options) - {"baudrate", "parity", "stopbits", "bytesize"}
        if unknown:
            raise ConfigError(f"{where}: unknown option(s) {sorted(unknown)}; "
                              "known: baudrate, parity, stopbits, bytesize")
        checks: dict[str, tuple[Callable[[str], Any], Callable[[Any], bool], str]] = {
            "baudrate": (int, lambda v: v > 0, "a positive integer"),
            "parity": (str.upper, lambda v: v in ("N", "E", "O"), "N, E or O"),
            "stopbits": (int, lambda v: v in (1, 2), "1 or 2"),
            "bytesize": (int, lambda v: v in (7, 8), "7 or 8"),
        }
        parsed = {}
        for key, value in options.items():
            convert, ok, expected = checks[key]
            try:
                parsed[key] = convert(value)
            except ValueError:
                parsed[key] = None
            if parsed[key] is None or not ok(parsed[key]):
                raise ConfigError(f"{where}: {key}={value!r} must be {expected}")
        return RtuEndpoint(port, **parsed)
    raise ConfigError(f"{where}: scheme {scheme!r} is neither tcp nor rtu")


class ModbusArm(Arm):
    """The arm's elevation axis on a Modbus positioning drive.

    Parameters
    ----------
    name : str
        Device name used in errors.
    url : str
        ``tcp://host[:port]`` or ``rtu://PORT?baudrate=19200&parity=N&stopbits=1``.
    unit : int
        Modbus device id of the drive.
    limits_deg : (float, float) or None
        Soft limits, degrees; enforced before anything is sent.
    speed_deg_s : float
        Speed of moves and homing, deg/s (sent with 0.1 °/s resolution).
    timeout_s : float
        Time to wait for each Modbus reply, seconds.
    poll_interval_s : float
        Period of status polling during a move, seconds.
    move_timeout_s : float
        Default bound on a move or homing, seconds.
    registers : ModbusRegisters
        Holding-register addresses.
    tolerance_deg : float
        How close to the target the drive must come to end a move, degrees.
    retries : int
        Times pymodbus resends a request that got no reply.
    """

    driver = "modbus"

    def __init__(self, name: str, url: str, *, unit: int = 1,
                 limits_deg: tuple[float, float] | None = (0.0, 80.0),
                 speed_deg_s: float = 20.0, timeout_s: float = 1.0,
                 poll_interval_s: float = 0.05, move_timeout_s: float = 60.0,
                 registers: ModbusRegisters | None = None, tolerance_deg: float = 0.05,
                 retries: int = 1) -> None:
        super().__init__(name, limits_deg, move_timeout_s)
        self.url = url
        self.endpoint = parse_modbus_url(url)
        self.unit = unit
        if not 0 < round(speed_deg_s * 10) <= 0xFFFF:
            raise ConfigError(f"[{name}] speed_deg_s = {speed_deg_s} does not fit the drive's "
                              "speed register (0.1 °/s steps, 0.1 to 6553.5 °/s)")
        self.speed_deg_s = speed_deg_s
        self.timeout_s = timeout_s
        self.poll_interval_s = poll_interval_s
        self.registers = registers or ModbusRegisters()
        self.tolerance_deg = tolerance_deg
        self.retries = retries
        self._client: ModbusTcpClient | ModbusSerialClient | None = None

    @classmethod
    def from_config(cls, kind: str, section: ModbusArmConfig, description: Any,
                    context: dict) -> "ModbusArm":
        """Build from the rig description's ``[arm]`` section (see `rig.registry`)."""
        return cls(kind, section.url, unit=section.unit, limits_deg=section.limits_deg,
                   speed_deg_s=section.speed_deg_s, timeout_s=section.timeout_s,
                   poll_interval_s=section.poll_interval_s,
                   move_timeout_s=section.move_timeout_s, registers=section.registers)

    # -- link -------------------------------------------------------------------------------

    def _connect(self) -> None:
        ep = self.endpoint
        if isinstance(ep, TcpEndpoint):
            client: ModbusTcpClient | ModbusSerialClient = ModbusTcpClient(
                ep.host, port=ep.port, timeout=self.timeout_s, retries=self.retries)
        else:
            client = ModbusSerialClient(ep.port, baudrate=ep.baudrate, parity=ep.parity,
                                        stopbits=ep.stopbits, bytesize=ep.bytesize,
                                        timeout=self.timeout_s, retries=self.retries)
        if not client.connect():
            client.close()
            raise ConnectionLost(self.name, "connecting", f"cannot open {self.url}")
        self._client = client
        try:
            self._read_state("connecting")  # the drive answers at this unit, registers exist
        except DeviceError:
            self._close()
            raise

    def _close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def close(self) -> None:
        """Stop the axis and release the link; a link already lost is only logged."""
        try:
            super().close()
        except ConnectionLost as e:
            log.warning("%s", e)

    def _call(self, action: str, request: Callable[..., Any], address: int,
              *args: Any, **kwargs: Any) -> Any:
        """One Modbus transaction; every failure becomes a `DeviceError` for `action`."""
        try:
            reply = request(address, *args, device_id=self.unit, **kwargs)
        except ConnectionException as e:
            raise ConnectionLost(self.name, action, f"link to {self.url} lost: {e}") from None
        except ModbusIOException as e:
            if "no response" in str(e).lower():
                raise DeviceTimeout(self.name, action,
                                    f"no reply from unit {self.unit} at {self.url} "
                                    f"({self.retries + 1} attempt(s), {self.timeout_s} s each)"
                                    ) from None
            raise DeviceError(self.name, action, f"Modbus I/O error: {e}") from None
        except ModbusException as e:
            raise DeviceError(self.name, action, f"Modbus error: {e}") from None
        except OSError as e:  # pymodbus lets a reset socket or a vanished port through
            raise ConnectionLost(self.name, action, f"link to {self.url} lost: {e}") from None
        if reply.isError():
            code = getattr(reply, "exception_code", 0)
            try:
                code_name = ExcCodes(code).name
            except ValueError:
                code_name = "unknown exception"
            raise DeviceError(self.name, action,
                              f"drive answered Modbus exception {code} ({code_name}) to "
                              f"function {reply.function_code & 0x7F} at register {address} "
                              f"(unit {self.unit})")
        return reply

    def _read(self, action: str, address: int, count: int) -> list[int]:
        return self._call(action, self._client.read_holding_registers, address,
                          count=count).registers

    def _write(self, action: str, address: int, values: list[int]) -> None:
        if len(values) == 1:
            self._call(action, self._client.write_register, address, values[0])
        else:
            self._call(action, self._client.write_registers, address, values)

    # -- drive state ------------------------------------------------------------------------

    def _read_state(self, action: str) -> "_DriveState":
        r = self.registers
        if r.status == r.actual + 2 and r.fault == r.actual + 3:
            regs = self._read(action, r.actual, 4)
            actual, status, fault = regs[0:2], regs[2], regs[3]
        else:
            # Status first: once it says "still", the position read after it is final.
            status = self._read(action, r.status, 1)[0]
            actual = self._read(action, r.actual, 2)
            fault = self._read(action, r.fault, 1)[0]
        position = ModbusTcpClient.convert_from_registers(actual, _INT32) / 100.0
        return _DriveState(position, StatusBits(status), fault)

    def _check_faults(self, state: "_DriveState", action: str) -> None:
        if state.fault:
            raise DeviceError(self.name, action,
                              f"drive fault, code {state.fault_code} (0x{state.fault_code:04X}), "
                              f"at {state.position:.2f}°; reset_fault() clears it")
        if state.limit:
            raise LimitSwitchTripped(self.name, action,
                                     f"hardware limit switch tripped at {state.position:.2f}°")

    def _command(self, action: str, command: int) -> None:
        self._write(action, self.registers.command, [command])

    def _send_speed(self, action: str) -> None:
        self._write(action, self.registers.speed, [round(self.speed_deg_s * 10)])

    def _wait(self, action: str, timeout_s: float, done: Callable[["_DriveState", bool], bool],
              short: Callable[["_DriveState"], str]) -> float:
        """Poll until `done(state, seen_moving)`; a drive that stopped without being done
        raises `DeviceError` with `short(state)`; past `timeout_s`, send stop and raise."""
        deadline = time.monotonic() + timeout_s
        seen_moving = False
        while True:
            state = self._read_state(action)
            self._check_faults(state, action)
            if done(state, seen_moving):
                return state.position
            if state.moving:
                seen_moving = True
            elif seen_moving:
                raise DeviceError(self.name, action, short(state))
            now = time.monotonic()
            if now >= deadline:
                try:
                    self._command(f"{action} (stopping after a timeout)", CMD_STOP)
                    stopped = "stop sent"
                except DeviceError as e:
                    stopped = f"stop could not be sent: {e.reason}"
                raise DeviceTimeout(self.name, action,
                                    f"not finished after {timeout_s} s; at {state.position:.2f}°, "
                                    f"status {state.describe()}; {stopped}")
            time.sleep(min(self.poll_interval_s, deadline - now))

    # -- Axis -------------------------------------------------------------------------------

    def _move_to(self, deg: float, timeout_s: float) -> float:
        action = f"moving to {deg:.3f}°"
        target = round(deg * 100)
        if not -2**31 <= target < 2**31:
            raise DeviceError(self.name, action, "target does not fit the int32 register")
        r = self.registers
        target_regs = ModbusTcpClient.convert_to_registers(target, _INT32)
        speed = round(self.speed_deg_s * 10)
        if r.speed == r.target + 2 and r.command == r.target + 3:
            # One request, so the drive never acts on a target without its speed.
            self._write(action, r.target, [*target_regs, speed, CMD_MOVE])
        else:
            self._write(action, r.speed, [speed])
            self._write(action, r.target, target_regs)
            self._command(action, CMD_MOVE)
        return self._wait(
            action, timeout_s,
            lambda s, _: not s.moving and abs(s.position - deg) <= self.tolerance_deg,
            lambda s: f"drive stopped at {s.position:.2f}°, short of the target")

    def _home(self, timeout_s: float) -> float:
        self._send_speed("homing")
        self._command("homing", CMD_HOME)
        # The drive clears "homed" when it accepts the home command (register map).
        return self._wait("homing", timeout_s, lambda s, _: s.homed and not s.moving,
                          lambda s: f"drive stopped at {s.position:.2f}° without homing")

    def _stop(self) -> None:
        self._command("stopping", CMD_STOP)

    def reset_fault(self) -> None:
        """Clear the drive's fault and limit bits; raise if the fault persists."""
        self._require("resetting a fault")
        self._command("resetting a fault", CMD_RESET)
        state = self._read_state("resetting a fault")
        if state.fault:
            raise DeviceError(self.name, "resetting a fault",
                              f"fault code {state.fault_code} persists after reset")

    @property
    def position(self) -> float:
        self._require("reading its position")
        return self._read_state("reading its position").position

    def status(self) -> DeviceStatus:
        if not self._connected:
            return DeviceStatus(self.name, self.driver, False, "disconnected", {"url": self.url})
        s = self._read_state("reading its status")
        state = ("fault" if s.fault else "limit" if s.limit else "moving" if s.moving
                 else "idle" if s.ready else "not ready")
        detail = {"url": self.url, "unit": self.unit, "position_deg": s.position,
                  "fault_code": s.fault_code,
                  **{b.name.lower(): b in s.bits for b in StatusBits}}
        return DeviceStatus(self.name, self.driver, True, state, detail)


@dataclass(frozen=True)
class _DriveState:
    """One read of the drive's actual position (degrees), status bits and fault code."""

    position: float
    bits: StatusBits
    fault_code: int

    ready = property(lambda self: StatusBits.READY in self.bits)
    moving = property(lambda self: StatusBits.MOVING in self.bits)
    homed = property(lambda self: StatusBits.HOMED in self.bits)
    fault = property(lambda self: StatusBits.FAULT in self.bits)
    limit = property(lambda self: StatusBits.LIMIT in self.bits)

    def describe(self) -> str:
        names = [b.name.lower() for b in StatusBits if b in self.bits]
        return f"0x{int(self.bits):04X} ({', '.join(names) or 'no bits set'})"
