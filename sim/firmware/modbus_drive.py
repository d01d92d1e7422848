"""An emulated Modbus positioning drive: the protocol peer of `rig.drivers.modbus_arm`.

A real pymodbus server (TCP on 127.0.0.1, or RTU over a pseudo-terminal) runs in a
background thread and serves the arm drive's holding registers (README, "Arm register map";
addresses from `rig.config.ModbusRegisters`):

=========  ======================  =====================================================
register   content                 meaning
=========  ======================  =====================================================
target     int32, 2 regs, hi first target position, 0.01°
speed      uint16                  speed of moves and homing, 0.1 °/s
command    uint16                  1 move, 2 home, 3 stop, 4 reset fault (0 is ignored)
actual     int32, 2 regs, hi first actual position, 0.01° (read only)
status     uint16 bits             0 ready, 1 moving, 2 homed, 3 fault, 4 limit (read only)
fault      uint16                  fault code, 0 when none (read only)
=========  ======================  =====================================================

The axis moves with a trapezoidal velocity profile (speed from the register, capped by the
drive's own maximum; constant acceleration) computed in closed form from the time of the
command, so a read at any moment sees where the axis is, and a new command given mid-move
blends from the current position and velocity. A move that would leave the hardware travel
range stops hard at its end and sets the limit bit. Faults can be injected: Modbus exception
responses, a stall (the motor stops turning while the drive still reports moving), a drive
fault with a code, dropped connections, a stopped server.

The server runs pymodbus 3.16's `SimDevice` / `SimData` datastore; its `action` hook updates
the motion registers before every read and interprets every write.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import select
import struct
import threading
import time
import tty
from dataclasses import dataclass
from typing import Callable

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from rig.config import ModbusRegisters

log = logging.getLogger(__name__)

# Command register values.
CMD_MOVE, CMD_HOME, CMD_STOP, CMD_RESET = 1, 2, 3, 4
# Status register bits.
READY, MOVING, HOMED, FAULT, LIMIT = (1 << i for i in range(5))


@dataclass(frozen=True)
class _Phase:
    """Constant acceleration from time `t` (s, from the start of the motion) for `dt` s."""

    t: float
    p: float   # position at the start of the phase, degrees
    v: float   # velocity at the start, deg/s
    a: float   # acceleration, deg/s²
    dt: float

    def at(self, tau: float) -> tuple[float, float]:
        return self.p + self.v * tau + 0.5 * self.a * tau * tau, self.v + self.a * tau


def plan_trapezoid(p0: float, v0: float, p1: float, vmax: float, accel: float) -> list[_Phase]:
    """Time-optimal motion from (`p0`, `v0`) to rest at `p1` under |v| <= vmax, |a| <= accel.

    Parameters
    ----------
    p0, p1 : float
        Start and target position, degrees.
    v0 : float
        Velocity at the start, deg/s (non-zero when a command arrives mid-move).
    vmax, accel : float
        Speed (deg/s) and acceleration (deg/s²) bounds, both > 0.

    Returns
    -------
    list of _Phase
        Consecutive constant-acceleration phases: braking first when the axis is moving away
        from the target, too fast, or cannot stop before it; then accelerate, cruise, brake
        (a triangle when the distance is too short to reach `vmax`). Empty when at rest on the
        target already.
    """
    phases: list[_Phase] = []
    t, p, v = 0.0, p0, v0

    def add(a: float, dt: float, v_end: float) -> None:
        nonlocal t, p, v
        if dt > 0:
            phases.append(_Phase(t, p, v, a, dt))
            p = p + v * dt + 0.5 * a * dt * dt
            t += dt
        v = v_end  # exact, so that "at rest" is exactly zero and not 1e-17

    # At most: brake (away / overshoot / too fast), then the final trapezoid.
    for _ in range(4):
        d = p1 - p
        s = math.copysign(1.0, d if d != 0 else (v if v != 0 else 1.0))
        u, dist = s * v, s * d
        if u < 0 or u * u / (2 * accel) > dist + 1e-12:
            add(-math.copysign(accel, v), abs(v) / accel, 0.0)
            continue
        if u > vmax * (1 + 1e-9):
            add(-s * accel, (u - vmax) / accel, s * vmax)
            continue
        u = min(u, vmax)
        vp = min(vmax, math.sqrt(accel * dist + 0.5 * u * u))
        add(s * accel, (vp - u) / accel, s * vp)
        if vp > 0:
            add(0.0, (dist - (vp * vp - u * u) / (2 * accel) - vp * vp / (2 * accel)) / vp, s * vp)
        add(-s * accel, vp / accel, 0.0)
        break
    return phases


def plan_stop(p0: float, v0: float, accel: float) -> tuple[list[_Phase], float]:
    """Braking at `accel` (deg/s²) from (`p0` deg, `v0` deg/s): the phases and where it ends."""
    if v0 == 0:
        return [], p0
    dt = abs(v0) / accel
    return [_Phase(0.0, p0, v0, -math.copysign(accel, v0), dt)], p0 + 0.5 * v0 * dt


class _Motion:
    """One planned motion, started at monotonic time `t0`, ending at rest at `target`."""

    def __init__(self, t0: float, phases: list[_Phase], target: float) -> None:
        self.t0 = t0
        self.phases = phases
        self.target = target
        self.duration = phases[-1].t + phases[-1].dt if phases else 0.0

    def at(self, t: float) -> tuple[float, float]:
        """Position (deg) and velocity (deg/s) at monotonic time `t`."""
        tau = t - self.t0
        for ph in self.phases:
            if tau < ph.t + ph.dt:
                return ph.at(max(tau - ph.t, 0.0))
        return self.target, 0.0

    def first_crossing(self, x: float, direction: int) -> float | None:
        """Earliest monotonic time at which the path reaches `x` moving in `direction`
        (+1 upwards, -1 downwards, 0 either way), or None if it never does."""
        if not self.phases:
            return None
        for ph in self.phases:
            c = ph.p - x
            if ph.a == 0:
                roots = [-c / ph.v] if ph.v != 0 else []
            else:
                disc = ph.v * ph.v - 2 * ph.a * c
                if disc < 0:
                    continue
                r = math.sqrt(disc)
                roots = sorted(((-ph.v - r) / ph.a, (-ph.v + r) / ph.a))
            for tau in roots:
                if not -1e-12 <= tau <= ph.dt + 1e-12:
                    continue
                vel = ph.v + ph.a * tau
                if direction == 0 or direction * vel > 0 or (vel == 0 and direction * ph.a > 0):
                    return self.t0 + ph.t + max(tau, 0.0)
        return None


def _int32_registers(value: int) -> list[int]:
    return list(struct.unpack(">HH", struct.pack(">i", value)))


def _int32_value(registers: list[int]) -> int:
    return struct.unpack(">i", struct.pack(">HH", *registers))[0]


class _PtyLink:
    """Two pseudo-terminals joined back to back, like a null-modem cable.

    The server opens `server_port` and the driver opens `client_port`; a thread copies bytes
    between the two master ends, as `socat pty pty` would.
    """

    def __init__(self) -> None:
        self._masters: list[int] = []
        # Held open (never read) so that a pty is never hung up between a user's close and
        # the next open: a hung-up master reads EIO and its wake-ups become unreliable.
        self._slaves: list[int] = []
        self.ports: list[str] = []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo or line discipline: Modbus RTU is binary
            os.set_blocking(master, False)
            self.ports.append(os.ttyname(slave))
            self._masters.append(master)
            self._slaves.append(slave)
        self.server_port, self.client_port = self.ports
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._pump, name="modbus-pty-link", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        a, b = self._masters
        peer = {a: b, b: a}
        while True:
            ready, _, _ = select.select([a, b, self._wake_r], [], [])
            if self._wake_r in ready:
                return
            for fd in ready:
                try:
                    os.write(peer[fd], os.read(fd, 4096))
                except BlockingIOError:
                    pass  # nothing to read after all, or nobody drains the other end: lost

    def close(self) -> None:
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=2)
        for fd in (*self._masters, *self._slaves, self._wake_r, self._wake_w):
            os.close(fd)


class ModbusDriveEmulator:
    """A Modbus positioning drive on loopback, for driver tests and simulated rigs.

    Parameters
    ----------
    unit : int
        Modbus device id the drive answers to; other ids get exception 0x0B (gateway target
        failed to respond).
    registers : ModbusRegisters
        Register addresses, as the driver is configured.
    transport : {"tcp", "rtu"}
        Modbus TCP on 127.0.0.1 (ephemeral port) or Modbus RTU over a pseudo-terminal pair.
    start_deg, home_deg : float
        Position at power-up and position of the home switch, degrees.
    travel_deg : (float, float)
        Hardware travel range (limit switches), degrees.
    max_speed_deg_s, accel_deg_s2 : float
        The drive's speed cap and acceleration, deg/s and deg/s².
    homed : bool
        Whether the drive starts with its reference set.
    on_position : callable(float) or None
        Called with the position (degrees) from the server thread whenever it changed, at
        most every `tick_s` seconds; lets a simulated world follow the emulated arm.
    tick_s : float
        Period of the `on_position` updates, seconds.

    Use as a context manager (or `start()` / `close()`); `url` is what the driver connects
    to: ``tcp://127.0.0.1:PORT`` or ``rtu:///dev/pts/N?baudrate=...``.
    """

    def __init__(self, *, unit: int = 1, registers: ModbusRegisters | None = None,
                 transport: str = "tcp", start_deg: float = 0.0, home_deg: float = 0.0,
                 travel_deg: tuple[float, float] = (-5.0, 95.0),
                 max_speed_deg_s: float = 2000.0, accel_deg_s2: float = 20000.0,
                 homed: bool = False, on_position: Callable[[float], None] | None = None,
                 tick_s: float = 0.02, baudrate: int = 115200) -> None:
        if transport not in ("tcp", "rtu"):
            raise ValueError(f"transport {transport!r} is neither 'tcp' nor 'rtu'")
        if not travel_deg[0] <= start_deg <= travel_deg[1]:
            raise ValueError(f"start_deg {start_deg} lies outside travel_deg {travel_deg}")
        self.unit = unit
        self.registers = registers or ModbusRegisters()
        self.transport = transport
        self.home_deg = home_deg
        self.travel_deg = travel_deg
        self.max_speed_deg_s = max_speed_deg_s
        self.accel_deg_s2 = accel_deg_s2
        self.on_position = on_position
        self.tick_s = tick_s
        self.baudrate = baudrate
        self._device = SimDevice(id=unit, simdata=self._layout(), action=self._action)

        self._lock = threading.RLock()
        self._pos = float(start_deg)
        self._motion: _Motion | None = None
        self._events: list[tuple[float, str, float]] = []  # (time, kind, position), sorted
        self._homing = False
        self._homed = homed
        self._stalled = False
        self._stall_pending = False      # a stall() waits for a motion
        self._stall_at: float | None = None  # ... at this position (None: at once)
        self._limit = False
        self._fault_code = 0
        self._fault_pending: tuple[int, float] | None = None  # (code, at_deg)
        self._fail_remaining = 0
        self._fail_code = ExcCodes.DEVICE_FAILURE
        self._silent = False
        self._writes: list[tuple[int, tuple[int, ...]]] = []
        self._commands: list[int] = []
        self._requests = 0

        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._ticker: asyncio.Task | None = None
        self._pty: _PtyLink | None = None
        self.url: str = ""

    # -- register layout --------------------------------------------------------------------

    def _layout(self) -> list[SimData]:
        r = self.registers
        spans = {"target": (r.target, 2), "speed": (r.speed, 1), "command": (r.command, 1),
                 "actual": (r.actual, 2), "status": (r.status, 1), "fault": (r.fault, 1)}
        taken: dict[int, str] = {}
        for name, (addr, n) in spans.items():
            for a in range(addr, addr + n):
                if a in taken:
                    raise ValueError(f"registers: {name} ({addr}) overlaps {taken[a]} at {a}")
                taken[a] = name
        rw = DataType.REGISTERS
        return [SimData(r.target, count=2, datatype=rw),
                SimData(r.speed, datatype=rw), SimData(r.command, datatype=rw),
                SimData(r.actual, count=2, datatype=rw, readonly=True),
                SimData(r.status, datatype=rw, readonly=True),
                SimData(r.fault, datatype=rw, readonly=True)]

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> "ModbusDriveEmulator":
        """Start the server thread and wait until it listens. Idempotent."""
        if self._thread is not None:
            return self
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="modbus-drive",
                                        daemon=True)
        self._thread.start()
        try:
            asyncio.run_coroutine_threadsafe(self._serve(), self._loop).result(timeout=10)
        except BaseException:
            self.close()
            raise
        return self

    async def _serve(self) -> None:
        devices = [self._device]
        if self.unit != 0:
            # id 0 catches every other unit: answer as a gateway whose target is absent.
            devices.append(SimDevice(id=0, simdata=[SimData(0, count=65535,
                                                            datatype=DataType.REGISTERS)],
                                     action=_absent_unit))
        if self.transport == "tcp":
            self._server = ModbusTcpServer(devices, address=("127.0.0.1", 0),
                                           trace_packet=self._trace_packet)
            await self._server.serve_forever(background=True)
            port = self._server.transport.sockets[0].getsockname()[1]
            self.url = f"tcp://127.0.0.1:{port}"
        else:
            self._pty = _PtyLink()
            self._server = ModbusSerialServer(devices, port=self._pty.server_port,
                                              baudrate=self.baudrate, reconnect_delay=0.0,
                                              trace_packet=self._trace_packet)
            await self._server.serve_forever(background=True)
            self.url = f"rtu://{self._pty.client_port}?baudrate={self.baudrate}&parity=N&stopbits=1"
        self._ticker = asyncio.get_running_loop().create_task(self._tick())

    def close(self) -> None:
        """Stop the server (clients see the connection drop) and its thread. Idempotent."""
        if self._loop is None:
            return
        loop, self._loop = self._loop, None
        if self._thread is not None and self._thread.is_alive():
            try:
                asyncio.run_coroutine_threadsafe(self._shutdown(), loop).result(timeout=5)
            finally:
                loop.call_soon_threadsafe(loop.stop)
                self._thread.join(timeout=5)
        loop.close()
        self._thread = None
        if self._pty is not None:
            self._pty.close()
            self._pty = None

    async def _shutdown(self) -> None:
        if self._ticker is not None:
            self._ticker.cancel()
        if self._server is not None:
            await self._server.shutdown()
        # Let the transports' close callbacks run before the loop stops.
        await asyncio.sleep(0)

    def __enter__(self) -> "ModbusDriveEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- what the world and the tests see ---------------------------------------------------

    @property
    def position_deg(self) -> float:
        """Current position, degrees (thread-safe)."""
        with self._lock:
            self._advance(time.monotonic())
            return self._pos

    @property
    def moving(self) -> bool:
        """Whether the drive reports "moving" (in motion, or stalled), thread-safe."""
        with self._lock:
            self._advance(time.monotonic())
            return self._motion is not None or self._stalled

    @property
    def writes(self) -> list[tuple[int, tuple[int, ...]]]:
        """Every write request served: (start address, values)."""
        with self._lock:
            return list(self._writes)

    @property
    def commands(self) -> list[int]:
        """Every value written to the command register, in order."""
        with self._lock:
            return list(self._commands)

    @property
    def requests(self) -> int:
        """Number of requests that reached the drive (reads and writes)."""
        with self._lock:
            return self._requests

    # -- fault injection --------------------------------------------------------------------

    def fail_next(self, n: int = 1, code: ExcCodes = ExcCodes.DEVICE_FAILURE) -> None:
        """Answer the next `n` requests with Modbus exception `code` instead of serving them."""
        with self._lock:
            self._fail_remaining = n
            self._fail_code = ExcCodes(code)

    def stall(self, at_deg: float | None = None) -> None:
        """Jam the motor: now (or when the axis reaches `at_deg`) it stops turning while the
        drive goes on reporting "moving", until a stop or reset command."""
        with self._lock:
            now = time.monotonic()
            self._advance(now)
            self._stall_pending, self._stall_at = True, at_deg
            if self._motion is not None:
                self._replan_events(now)
                if at_deg is None:
                    self._advance(now)

    def raise_fault(self, code: int, at_deg: float | None = None) -> None:
        """Trip a drive fault now (or when the axis reaches `at_deg`): the axis stops dead,
        the fault bit and fault `code` are set, motion commands are ignored until a reset."""
        if not 0 < code <= 0xFFFF:
            raise ValueError(f"fault code {code} must lie in 1..65535")
        with self._lock:
            now = time.monotonic()
            self._advance(now)
            if at_deg is None:
                self._trip(code)
                return
            self._fault_pending = (code, at_deg)
            if self._motion is not None:
                self._replan_events(now)
                self._advance(now)

    def _trip(self, code: int) -> None:
        self._halt()
        self._homing = False
        self._fault_code = code
        self._fault_pending = None

    def silence(self, silent: bool = True) -> None:
        """Stop answering (requests are neither served nor replied to), or answer again."""
        with self._lock:
            self._silent = silent

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        # pymodbus passes every frame through here; an empty reply is sent as nothing.
        with self._lock:
            return b"" if sending and self._silent else data

    def drop_connections(self) -> None:
        """Close every client connection now; the server keeps accepting new ones."""
        if self._loop is None or self._server is None:
            return

        async def drop() -> None:
            for conn in list(self._server.active_connections.values()):
                conn.close()
            # The sockets close in the loop's next callbacks; let them run before returning.
            for _ in range(3):
                await asyncio.sleep(0)

        asyncio.run_coroutine_threadsafe(drop(), self._loop).result(timeout=5)

    # -- the drive's behaviour --------------------------------------------------------------

    async def _action(self, function_code: int, start: int, address: int, count: int,
                      registers: list[int], values: list[int] | None) -> ExcCodes | None:
        with self._lock:
            if self._silent:
                return None
            self._requests += 1
            if self._fail_remaining > 0:
                self._fail_remaining -= 1
                return self._fail_code
            now = time.monotonic()
            self._advance(now)
            if values is not None:
                self._writes.append((address, tuple(values)))
                lo = address - start
                before = registers[lo:lo + len(values)]
                # The command acts on the target and speed written along with it.
                registers[lo:lo + len(values)] = values
                cmd = self.registers.command
                if address <= cmd < address + len(values):
                    self._commands.append(values[cmd - address])
                    refused = self._command(values[cmd - address], registers, start, now)
                    if refused is not None:
                        registers[lo:lo + len(values)] = before
                        return refused
            self._publish(registers, start)
        return None

    def _command(self, command: int, registers: list[int], start: int,
                 now: float) -> ExcCodes | None:
        r = self.registers
        if command == 0:
            return None
        if command == CMD_RESET:
            self._fault_code = 0
            self._limit = False
            self._stalled = False
            return None
        if command == CMD_STOP:
            self._stalled = False
            self._homing = False
            if self._motion is not None:
                p, v = self._motion.at(now)
                self._start_motion(now, *plan_stop(p, v, self.accel_deg_s2))
            return None
        if command not in (CMD_MOVE, CMD_HOME):
            return ExcCodes.ILLEGAL_VALUE
        speed = registers[r.speed - start] / 10.0
        if speed <= 0:
            return ExcCodes.ILLEGAL_VALUE
        if self._fault_code:
            return None  # a faulted drive ignores motion commands until reset
        if command == CMD_MOVE:
            target = _int32_value(registers[r.target - start:r.target - start + 2]) / 100.0
            self._homing = False
        else:
            target = self.home_deg
            self._homing = True
            self._homed = False
        self._limit = False
        if self._stalled:
            return None  # a jammed motor does not turn whatever it is told
        p, v = self._motion.at(now) if self._motion is not None else (self._pos, 0.0)
        vmax = min(speed, self.max_speed_deg_s)
        self._start_motion(now, plan_trapezoid(p, v, target, vmax, self.accel_deg_s2), target)
        return None

    def _start_motion(self, now: float, phases: list[_Phase], target: float) -> None:
        self._motion = _Motion(now, phases, target)
        self._replan_events(now)
        self._advance(now)

    def _replan_events(self, now: float) -> None:
        """Times at which the current motion hits a limit switch or jams."""
        m = self._motion
        lo, hi = self.travel_deg
        events = []
        for x, direction in ((hi, +1), (lo, -1)):
            t = m.first_crossing(x, direction)
            if t is not None:
                events.append((t, "limit", x))
        if self._stall_pending:
            if self._stall_at is None:
                events.append((now, "stall", m.at(now)[0]))
            else:
                t = m.first_crossing(self._stall_at, 0)
                if t is not None:
                    events.append((max(t, now), "stall", self._stall_at))
        if self._fault_pending is not None:
            t = m.first_crossing(self._fault_pending[1], 0)
            if t is not None:
                events.append((max(t, now), "fault", self._fault_pending[1]))
        self._events = sorted(events)

    def _advance(self, now: float) -> None:
        """Bring the state up to time `now`: arrivals, limit switches, stalls."""
        m = self._motion
        if m is None:
            return
        if self._events and self._events[0][0] <= now:
            _, kind, x = self._events[0]
            self._pos = x
            self._halt()
            if kind == "limit":
                self._limit = True
                self._homing = False
            elif kind == "fault":
                self._trip(self._fault_pending[0])
            else:
                self._stall_pending = False
                self._stalled = True
            return
        if now >= m.t0 + m.duration:
            self._pos = m.target
            self._motion = None
            self._events = []
            if self._homing:
                self._homing = False
                self._homed = True
            return
        self._pos = m.at(now)[0]

    def _halt(self) -> None:
        self._motion = None
        self._events = []

    def _publish(self, registers: list[int], start: int) -> None:
        r = self.registers
        status = 0 if self._fault_code else READY
        if self._motion is not None or self._stalled:
            status |= MOVING
        if self._homed:
            status |= HOMED
        if self._fault_code:
            status |= FAULT
        if self._limit:
            status |= LIMIT
        registers[r.actual - start:r.actual - start + 2] = _int32_registers(round(self._pos * 100))
        registers[r.status - start] = status
        registers[r.fault - start] = self._fault_code

    async def _tick(self) -> None:
        last = None
        while True:
            with self._lock:
                self._advance(time.monotonic())
                pos = self._pos
            if self.on_position is not None and pos != last:
                last = pos
                try:
                    self.on_position(pos)
                except Exception:  # the world's bug must not kill the drive
                    log.exception("on_position callback failed")
            await asyncio.sleep(self.tick_s)


async def _absent_unit(function_code: int, start: int, address: int, count: int,
                       registers: list[int], values: list[int] | None) -> ExcCodes:
    return ExcCodes.GATEWAY_NO_RESPONSE
