"""The Modbus arm driver against its protocol peer: a pymodbus server emulating the drive.

Every test talks real Modbus TCP (or RTU over a pseudo-terminal pair) on loopback to
`sim.firmware.modbus_drive.ModbusDriveEmulator`; speeds are high so moves take well under
0.3 s.
"""
import os
import threading
import time

import pytest
from pymodbus.constants import ExcCodes

from rig.config import ModbusRegisters, RigDescription
from rig.drivers.modbus_arm import (LimitSwitchTripped, ModbusArm, RtuEndpoint, TcpEndpoint,
                                    parse_modbus_url)
from rig.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout, LimitError
from rig.registry import build_device
from sim.firmware.modbus_drive import (CMD_MOVE, CMD_STOP, ModbusDriveEmulator, _Motion,
                                       plan_trapezoid)

SPEED = 500.0    # deg/s: 80° in about 0.17 s
ACCEL = 20000.0  # deg/s²


def open_fds():
    fds = {}
    for fd in os.listdir("/proc/self/fd"):
        try:
            fds[fd] = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # the descriptor listdir itself used
            pass
    return set(fds.items())


@pytest.fixture(autouse=True)
def no_stray_threads_or_descriptors():
    threads, fds = set(threading.enumerate()), open_fds()
    yield
    deadline = time.monotonic() + 2
    while ((extra := set(threading.enumerate()) - threads) or open_fds() - fds) \
            and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not extra, f"threads left running: {extra}"
    assert not open_fds() - fds, f"sockets, ptys or pipes left open: {open_fds() - fds}"


@pytest.fixture
def drive():
    with ModbusDriveEmulator(accel_deg_s2=ACCEL) as d:
        yield d


def make_arm(url, **kw):
    kw.setdefault("speed_deg_s", SPEED)
    # Generous: a reply delayed by a loaded machine must not pass for a silent drive.
    kw.setdefault("timeout_s", 2.0)
    kw.setdefault("poll_interval_s", 0.005)
    kw.setdefault("move_timeout_s", 2.0)
    kw.setdefault("retries", 0)
    return ModbusArm("arm", url, **kw)


@pytest.fixture
def arm(drive):
    a = make_arm(drive.url)
    a.connect()
    yield a
    a.close()


# -- URL ------------------------------------------------------------------------------------

def test_urls_parse_into_endpoints():
    assert parse_modbus_url("tcp://192.168.0.20:502") == TcpEndpoint("192.168.0.20", 502)
    assert parse_modbus_url("tcp://drive.local") == TcpEndpoint("drive.local", 502)
    assert parse_modbus_url("tcp://[::1]:1502") == TcpEndpoint("::1", 1502)
    assert parse_modbus_url("rtu:///dev/ttyUSB1?baudrate=19200&parity=E&stopbits=2") == \
        RtuEndpoint("/dev/ttyUSB1", 19200, "E", 2, 8)
    assert parse_modbus_url("rtu://socket://127.0.0.1:5020") == RtuEndpoint("socket://127.0.0.1:5020")


@pytest.mark.parametrize("url, problem", [
    ("192.168.0.20:502", "not a URL"),
    ("udp://1.2.3.4:502", "neither tcp nor rtu"),
    ("tcp://:502", "host is missing"),
    ("tcp://host:99999", "port '99999'"),
    ("tcp://host:http", "port 'http'"),
    ("tcp://host:502/path", "no path"),
    ("rtu://", "serial port is missing"),
    ("rtu:///dev/ttyUSB1?baud=19200", "unknown option"),
    ("rtu:///dev/ttyUSB1?baudrate=fast", "baudrate='fast'"),
    ("rtu:///dev/ttyUSB1?parity=X", "parity='X'"),
    ("rtu:///dev/ttyUSB1?stopbits=3", "stopbits='3'"),
])
def test_a_bad_url_is_a_config_error_naming_the_problem(url, problem):
    with pytest.raises(ConfigError, match="url") as e:
        ModbusArm("arm", url)
    assert problem in str(e.value)


def test_a_speed_the_register_cannot_hold_is_a_config_error():
    with pytest.raises(ConfigError, match="speed_deg_s = 7000"):
        ModbusArm("arm", "tcp://127.0.0.1:502", speed_deg_s=7000.0)
    with pytest.raises(ConfigError, match="speed_deg_s = 0.01"):
        ModbusArm("arm", "tcp://127.0.0.1:502", speed_deg_s=0.01)


# -- motion profile of the emulator ------------------------------------------------------------

@pytest.mark.parametrize("p0, v0, p1", [(0, 0, 40), (0, 0, 0.5), (0, 300, -10), (0, 400, 1),
                                        (5, -300, 10), (0, 600, 50), (10, 0, 10)])
def test_emulated_profile_ends_at_rest_on_target_within_bounds(p0, v0, p1):
    vmax, accel = 500.0, 20000.0
    m = _Motion(0.0, plan_trapezoid(p0, v0, p1, vmax, accel), p1)
    ts = [i * m.duration / 400 for i in range(401)]
    samples = [m.at(t) for t in ts]
    assert samples[-1] == pytest.approx((p1, 0.0), abs=1e-9)
    assert m.at(m.duration) == (p1, 0.0)
    for ph in m.phases:
        assert abs(ph.a) in (0.0, accel)
        assert abs(ph.at(ph.dt)[1]) <= max(vmax, abs(v0)) + 1e-9
    # Continuity: no jump in position between samples beyond what top speed allows.
    step = m.duration / 400
    for (pa, _), (pb, _) in zip(samples, samples[1:]):
        assert abs(pb - pa) <= max(vmax, abs(v0)) * step + 1e-9


def test_rest_to_rest_duration_is_the_trapezoid_closed_form():
    vmax, accel, d = 500.0, 20000.0, 40.0
    m = _Motion(0.0, plan_trapezoid(0, 0, d, vmax, accel), d)
    assert m.duration == pytest.approx(d / vmax + vmax / accel)
    m = _Motion(0.0, plan_trapezoid(0, 0, 2.0, vmax, accel), 2.0)  # triangle: 2√(d/a)
    assert m.duration == pytest.approx(2 * (2.0 / accel) ** 0.5)


# -- the driver against the emulated drive ----------------------------------------------------------

def test_connect_reads_the_drive(arm, drive):
    st = arm.status()
    assert st.connected and st.driver == "modbus" and st.state == "idle"
    assert st.detail["position_deg"] == 0.0 and st.detail["ready"] and not st.detail["homed"]
    assert drive.writes == []  # connecting only reads


def test_move_reaches_the_target_over_time_and_encodes_registers_high_word_first(drive):
    with make_arm(drive.url, limits_deg=(-10.0, 80.0)) as arm:
        t0 = time.monotonic()
        assert arm.move_to(40.0) == pytest.approx(40.0, abs=0.01)
        elapsed = time.monotonic() - t0
        assert drive.position_deg == pytest.approx(40.0, abs=1e-9)
        assert arm.position == pytest.approx(40.0, abs=0.005)
        # 40° at 500 °/s cannot take less than 0.08 s + the acceleration ramp.
        assert elapsed >= 40.0 / SPEED + SPEED / ACCEL - 0.005
        assert arm.move_to(-3.5) == pytest.approx(-3.5, abs=0.01)
    # Target (+40.00° = 4000 = 0x0000 0x0FA0; -3.50° = -350 = 0xFFFF 0xFEA2), speed
    # (500 °/s in 0.1 °/s) and the move command go in one request to contiguous registers.
    assert drive.writes == [(0, (0, 4000, 5000, CMD_MOVE)), (0, (0xFFFF, 0xFEA2, 5000, CMD_MOVE)),
                            (3, (CMD_STOP,))]  # the stop is close() making the arm safe


def test_a_scattered_register_map_is_written_and_read_register_by_register():
    regs = ModbusRegisters(target=100, speed=110, command=120, actual=200, status=210, fault=220)
    with ModbusDriveEmulator(registers=regs, accel_deg_s2=ACCEL) as drive:
        with make_arm(drive.url, registers=regs) as arm:
            assert arm.move_to(12.34) == pytest.approx(12.34, abs=0.01)
            assert arm.home() == pytest.approx(0.0, abs=0.01)
            assert arm.status().detail["homed"]
        assert drive.writes == [(110, (5000,)), (100, (0, 1234)), (120, (CMD_MOVE,)),
                                (110, (5000,)), (120, (2,)), (120, (CMD_STOP,))]


def test_status_reports_moving_mid_move(drive):
    with make_arm(drive.url, speed_deg_s=100.0) as arm:  # 0.8 s
        seen = []
        mover = threading.Thread(target=lambda: seen.append(arm.move_to(80.0)))
        mover.start()
        try:
            deadline = time.monotonic() + 1
            while drive.position_deg < 10 and time.monotonic() < deadline:
                time.sleep(0.002)
            st = arm.status()
        finally:
            mover.join()
        assert st.state == "moving" and st.detail["moving"]
        assert 10 <= st.detail["position_deg"] < 80
        assert seen == [pytest.approx(80.0, abs=0.01)]


def test_home_returns_to_the_home_switch_and_sets_homed():
    with ModbusDriveEmulator(start_deg=30.0, home_deg=2.0, accel_deg_s2=ACCEL) as drive:
        with make_arm(drive.url) as arm:
            assert not arm.status().detail["homed"]
            assert arm.home() == pytest.approx(2.0, abs=0.01)
            st = arm.status()
            assert st.detail["homed"] and st.state == "idle"
            assert drive.position_deg == pytest.approx(2.0)


def test_stop_mid_move_decelerates_and_ends_the_move_short(drive):
    with make_arm(drive.url, speed_deg_s=100.0) as arm:  # 0–80° in 0.8 s
        errors = []

        def move():
            try:
                arm.move_to(80.0)
            except DeviceError as e:
                errors.append(e)

        mover = threading.Thread(target=move)
        mover.start()
        try:
            deadline = time.monotonic() + 1
            while drive.position_deg < 10 and time.monotonic() < deadline:
                time.sleep(0.002)
            arm.stop()
            at_stop = drive.position_deg
        finally:
            mover.join()
        assert len(errors) == 1 and "short of the target" in str(errors[0])
        assert errors[0].device == "arm" and "moving to 80.000°" in str(errors[0])
        final = arm.position
        # Braking from 100 °/s at 20000 °/s² takes 0.25° more.
        assert at_stop <= final <= at_stop + 100.0 ** 2 / (2 * ACCEL) + 0.02
        assert 10 <= final < 79
        assert not drive.moving and CMD_STOP in drive.commands


def test_soft_limits_are_enforced_before_anything_is_sent(arm, drive):
    requests = drive.requests
    for target in (80.5, -1.0, float("nan")):
        with pytest.raises(LimitError, match="arm"):
            arm.move_to(target)
    assert drive.writes == [] and drive.requests == requests


def test_a_stalled_move_times_out_and_sends_stop(arm, drive):
    drive.stall(at_deg=20.0)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"not finished after 0\.2 s.*stop sent") as e:
        arm.move_to(60.0, timeout_s=0.2)
    assert 0.2 <= time.monotonic() - t0 < 2.0
    assert "at 20.00°" in str(e.value)
    assert drive.commands[-1] == CMD_STOP and not drive.moving
    assert drive.position_deg == pytest.approx(20.0)


def test_a_stalled_homing_times_out_and_sends_stop():
    with ModbusDriveEmulator(start_deg=40.0, accel_deg_s2=ACCEL) as drive:
        with make_arm(drive.url) as arm:
            drive.stall(at_deg=30.0)
            with pytest.raises(DeviceTimeout, match=r"arm: while homing: not finished .* at 30\.00°"):
                arm.home(timeout_s=0.2)
            assert drive.commands[-1] == CMD_STOP and not arm.status().detail["homed"]


def test_a_drive_fault_is_a_device_error_with_its_code_until_reset(arm, drive):
    drive.raise_fault(0x2310)
    st = arm.status()
    assert st.state == "fault" and st.detail["fault_code"] == 0x2310 and not st.detail["ready"]
    with pytest.raises(DeviceError, match=r"drive fault, code 8976 \(0x2310\)"):
        arm.move_to(10.0)
    assert drive.position_deg == 0.0  # a faulted drive does not move
    arm.reset_fault()
    assert arm.move_to(10.0) == pytest.approx(10.0, abs=0.01)


def test_a_fault_mid_move_ends_the_wait_at_once(drive):
    with make_arm(drive.url, speed_deg_s=100.0) as arm:  # 0–80° would take 0.8 s
        drive.raise_fault(7, at_deg=15.0)
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match=r"code 7 .* at 15\.00°"):
            arm.move_to(80.0)
        assert time.monotonic() - t0 < 0.6
        assert arm.position == 15.0 and arm.status().state == "fault"


def test_the_limit_switch_bit_stops_the_move():
    with ModbusDriveEmulator(travel_deg=(-2.0, 50.0), accel_deg_s2=ACCEL) as drive:
        with make_arm(drive.url) as arm:
            with pytest.raises(LimitSwitchTripped, match=r"limit switch tripped at 50\.00°"):
                arm.move_to(70.0)
            assert drive.position_deg == 50.0
            assert arm.status().state == "limit"
            arm.reset_fault()
            assert arm.status().state == "idle"
            assert arm.move_to(20.0) == pytest.approx(20.0, abs=0.01)
            with pytest.raises(LimitSwitchTripped):  # the switch trips again on the way out
                arm.move_to(60.0)
            assert arm.move_to(20.0) == pytest.approx(20.0, abs=0.01)  # a move clears it too


@pytest.mark.parametrize("code", [ExcCodes.ILLEGAL_ADDRESS, ExcCodes.DEVICE_FAILURE,
                                  ExcCodes.DEVICE_BUSY])
def test_a_modbus_exception_response_is_a_device_error_naming_it(arm, drive, code):
    drive.fail_next(1, code)
    with pytest.raises(DeviceError, match=rf"moving to 10\.000°.*exception {int(code)} \({code.name}\)"):
        arm.move_to(10.0)
    assert drive.writes == []  # the first request (target, speed and command) was refused
    assert arm.move_to(10.0) == pytest.approx(10.0, abs=0.01)


def test_the_next_n_requests_fail_then_the_drive_answers_again(arm, drive):
    drive.fail_next(2, ExcCodes.DEVICE_BUSY)
    for _ in range(2):
        with pytest.raises(DeviceError, match="DEVICE_BUSY"):
            arm.position
    assert arm.position == 0.0


def test_registers_the_drive_does_not_have_are_named_on_connect(drive):
    arm = make_arm(drive.url, registers=ModbusRegisters(actual=20, status=22, fault=23))
    with pytest.raises(DeviceError, match=r"connecting.*ILLEGAL_ADDRESS.*register 20"):
        arm.connect()
    assert not arm.connected


def test_a_unit_the_drive_is_not_is_named_on_connect(drive):
    arm = make_arm(drive.url, unit=7)
    with pytest.raises(DeviceError, match=r"GATEWAY_NO_RESPONSE.*unit 7"):
        arm.connect()


def test_a_silent_drive_is_a_timeout(drive):
    with make_arm(drive.url, timeout_s=0.3) as arm:
        drive.silence()
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match=r"no reply from unit 1 .*1 attempt\(s\), 0\.3 s each"):
            arm.position
        assert 0.3 <= time.monotonic() - t0 < 2.0
        drive.silence(False)


def test_a_stopped_server_is_connection_lost_and_close_still_succeeds(arm, drive):
    drive.close()
    with pytest.raises(ConnectionLost, match="arm: while reading its position"):
        arm.position
    with pytest.raises(ConnectionLost):
        arm.move_to(10.0)
    arm.close()  # must not raise for a lost link
    assert not arm.connected


def test_dropped_connections_are_connection_lost_then_the_driver_reconnects(arm, drive):
    drive.drop_connections()
    with pytest.raises(ConnectionLost):
        arm.position
    assert arm.move_to(5.0) == pytest.approx(5.0, abs=0.01)


def test_connecting_to_nothing_is_connection_lost(drive):
    url = drive.url
    drive.close()
    with pytest.raises(ConnectionLost, match="connecting"):
        make_arm(url).connect()


def test_a_serial_port_that_does_not_exist_is_connection_lost():
    with pytest.raises(ConnectionLost, match=r"connecting: cannot open rtu:///dev/no-such-tty"):
        make_arm("rtu:///dev/no-such-tty?baudrate=19200").connect()


def test_rtu_over_a_pseudo_terminal():
    with ModbusDriveEmulator(transport="rtu", accel_deg_s2=ACCEL) as drive:
        assert drive.url.startswith("rtu:///dev/")
        with make_arm(drive.url) as arm:
            assert arm.move_to(25.0) == pytest.approx(25.0, abs=0.01)
            assert arm.home() == pytest.approx(0.0, abs=0.01)
        assert drive.commands == [CMD_MOVE, 2, CMD_STOP]


def test_on_position_follows_the_move():
    seen = []
    with ModbusDriveEmulator(accel_deg_s2=ACCEL, on_position=seen.append, tick_s=0.005) as drive:
        with make_arm(drive.url, speed_deg_s=200.0) as arm:
            arm.move_to(40.0)
        deadline = time.monotonic() + 1
        while (not seen or seen[-1] != 40.0) and time.monotonic() < deadline:
            time.sleep(0.005)
    assert seen[0] == 0.0 and seen[-1] == 40.0
    assert any(0 < p < 40 for p in seen)  # it saw the arm on its way
    assert seen == sorted(seen)


def test_built_from_a_rig_description_through_the_registry():
    regs = ModbusRegisters(target=40, speed=42, command=43, actual=50, status=52, fault=53)
    with ModbusDriveEmulator(unit=3, registers=regs, accel_deg_s2=ACCEL) as drive:
        description = RigDescription.from_toml(f"""
[arm]
driver = "modbus"
url = "{drive.url}"
unit = 3
limits_deg = [0, 70]
speed_deg_s = {SPEED}
timeout_s = 2
poll_interval_s = 0.01
move_timeout_s = 2
[arm.registers]
target = 40
speed = 42
command = 43
actual = 50
status = 52
fault = 53
""")
        arm = build_device("arm", description.arm, description, {})
        assert isinstance(arm, ModbusArm) and arm.name == "arm" and arm.limits_deg == (0.0, 70.0)
        with arm:
            assert arm.move_to(35.0) == pytest.approx(35.0, abs=0.01)
            with pytest.raises(LimitError):
                arm.move_to(75.0)
        assert drive.position_deg == pytest.approx(35.0)
        assert drive.writes[0] == (40, (0, 3500, 5000, CMD_MOVE))


def test_a_bad_url_in_a_rig_description_fails_when_the_driver_is_built():
    description = RigDescription.from_toml('[arm]\ndriver = "modbus"\nurl = "tcp://:502"\n')
    with pytest.raises(ConfigError, match=r"\[arm\] url = 'tcp://:502': the host is missing"):
        build_device("arm", description.arm, description, {})
