"""The GRBL turntable driver against an emulated GRBL 1.1 controller, over a pty and TCP.

Feeds are high (600 °/s, 20000 °/s²) so each move takes well under 0.3 s; time bounds are
tight so that a test fails if the driver waits for nothing or for too long.
"""
from __future__ import annotations

import logging
import re
import threading
import time

import pytest
import serial

from rig.config import RigDescription
from rig.drivers.grbl import GrblTurntable, StatusReport
from rig.errors import ConnectionLost, DeviceError, DeviceTimeout, LimitError, NotConnected
from rig.registry import build_device
from sim.firmware.grbl import GrblEmulator

pytestmark = pytest.mark.timeout(30)

FAST = {110: 60000.0, 120: 20000.0}   # $110 max rate °/min, $120 acceleration °/s²
FEED = 36000.0                         # °/min = 600 °/s
SPEED, ACCEL = FEED / 60.0, FAST[120]


def trapezoid_time(distance: float) -> float:
    """Duration of a rest-to-rest move at SPEED, ACCEL (cruise reached for > 18°)."""
    return distance / SPEED + SPEED / ACCEL


def driver_for(emu: GrblEmulator, **kw) -> GrblTurntable:
    # Generous reply bounds: the suite shares two cores with others; the tests that are about
    # a bound set their own.
    options = dict(port=emu.port, feed_deg_per_min=FEED, banner_timeout_s=1.0,
                   reply_timeout_s=1.0, poll_interval_s=0.01, move_timeout_s=3.0)
    options.update(kw)
    return GrblTurntable(**options)


@pytest.fixture(params=["pty", "tcp"])
def emulator(request):
    with GrblEmulator(request.param, settings=FAST) as emu:
        yield emu


@pytest.fixture
def turntable(emulator):
    table = driver_for(emulator)
    table.connect()
    yield table
    table.close()


def g1_lines(emu: GrblEmulator) -> list[str]:
    return [line for line in emu.received_lines if line.startswith("G1")]


# -- connection ------------------------------------------------------------------------------

def test_connect_resets_reads_banner_and_sets_modes(emulator):
    table = driver_for(emulator)
    assert table.status().state == "disconnected"
    table.connect()
    try:
        assert table.connected and table.version == "1.1h"
        assert b"\x18" in emulator.received_realtime
        assert "G21 G90 G94" in emulator.received_lines
        assert table.settings[110] == FAST[110]
        status = table.status()
        assert status.state == "idle" and status.detail["mpos"] == [0.0, 0.0, 0.0]
        assert status.detail["startup_alarm"] is None
    finally:
        table.close()
    assert not table.connected
    with pytest.raises(NotConnected):
        table.move_to(10)


def test_no_banner_is_connection_lost(emulator):
    emulator.suppress_banner()
    table = driver_for(emulator, banner_timeout_s=0.2)
    start = time.monotonic()
    with pytest.raises(ConnectionLost, match=r"no GRBL banner .* within 0.200 s"):
        table.connect()
    assert time.monotonic() - start < 0.8
    assert not table.connected


def test_other_grbl_versions_are_refused():
    with GrblEmulator("pty", version="0.9j") as emu:
        table = driver_for(emu)
        with pytest.raises(DeviceError, match="controller is Grbl 0.9j; this driver speaks GRBL 1.1"):
            table.connect()
        assert not table.connected


def test_a_controller_reporting_inches_is_refused():
    with GrblEmulator("tcp", settings={**FAST, 13: 1}) as emu:
        with pytest.raises(DeviceError, match=r"reports in inches \(\$13=1\)"):
            driver_for(emu).connect()


def test_unopenable_port_is_connection_lost():
    table = GrblTurntable(port="/dev/does-not-exist-grbl")
    with pytest.raises(ConnectionLost, match="cannot open '/dev/does-not-exist-grbl'"):
        table.connect()


def test_controller_locked_at_power_up_is_reported_and_unlocked():
    # $22=1: GRBL starts in alarm ("'$H'|'$X' to unlock") until homed or unlocked.
    with GrblEmulator("pty", settings={**FAST, 22: 1}) as emu:
        assert emu.state == "Alarm"
        with driver_for(emu) as table:
            assert table.status().detail["startup_alarm"].startswith("locked")
            assert "$X" in emu.received_lines
            assert table.move_to(-30) == pytest.approx(-30.0, abs=0.004)


# -- motion ----------------------------------------------------------------------------------

def test_move_takes_the_time_of_the_motion_and_ends_on_target(turntable, emulator):
    start = time.monotonic()
    final = turntable.move_to(90.0)
    elapsed = time.monotonic() - start
    assert final == pytest.approx(90.0, abs=0.004)
    assert emulator.position_deg == pytest.approx(90.0, abs=0.004)
    assert turntable.position == pytest.approx(90.0, abs=0.004)
    # Returning before the axis has stopped, or long after, are both failures.
    assert trapezoid_time(90.0) - 0.01 <= elapsed <= trapezoid_time(90.0) + 0.3
    assert g1_lines(emulator) == ["G1 X90 F36000"]
    assert turntable.move_to(-12.5) == pytest.approx(-12.5, abs=0.004)
    assert turntable.move_to(-12.5) == pytest.approx(-12.5, abs=0.004)  # zero-length move


def test_on_position_follows_the_motion():
    seen: list[float] = []
    with GrblEmulator("tcp", settings=FAST, on_position=seen.append) as emu:
        with driver_for(emu) as table:
            table.move_to(120.0)
        time.sleep(0.02)
    moving = [p for p in seen if 0.0 < p < 120.0]
    assert len(moving) >= 10, "callback must report intermediate positions, not jumps"
    assert all(b >= a for a, b in zip(seen, seen[1:])), "a one-way move is monotonic"
    assert seen[-1] == pytest.approx(120.0, abs=0.004)


def test_work_offset_with_mpos_or_wpos_reports():
    # G54 offset of +10: G1 X30 is machine 40; positions are reported in the G1 frame.
    for mask in (3, 0):  # $10 bit 0: MPos (needs WCO) or WPos; bit 1 adds Bf:
        with GrblEmulator("pty", settings={**FAST, 10: mask}, work_offset=(10.0, 0.0, 0.0)) as emu:
            with driver_for(emu) as table:
                assert table.move_to(30.0) == pytest.approx(30.0, abs=0.004)
                assert emu.position_deg == pytest.approx(40.0, abs=0.004)
                status = table.status()
                assert status.detail["mpos"][0] == pytest.approx(40.0, abs=0.004)
                assert status.detail["position_deg"] == pytest.approx(30.0, abs=0.004)


def test_home_runs_the_homing_cycle_to_zero():
    with GrblEmulator("tcp", settings={**FAST, 22: 1, 25: 30000.0}) as emu:
        with driver_for(emu) as table:
            table.move_to(-60.0)
            start = time.monotonic()
            assert table.home() == pytest.approx(0.0, abs=0.004)
            assert time.monotonic() - start >= 60.0 / (30000.0 / 60.0)
            assert "$H" in emu.received_lines
            assert emu.machine_position.tolist() == [0.0, 0.0, 0.0]
            assert table.status().state == "idle"


def test_homing_that_does_not_finish_is_reset(caplog):
    with GrblEmulator("pty", settings={**FAST, 22: 1, 25: 100.0}) as emu:  # 100 °/min seek
        with driver_for(emu) as table:
            table.move_to(-60.0)
            with pytest.raises(DeviceTimeout, match=r"no end of the homing cycle within 0.300 s"):
                table.home(timeout_s=0.3)
            # A feed hold does not stop homing; the reset did (ALARM:6), then $X unlocked.
            assert table.last_alarm.startswith("ALARM:6: homing fail")
            assert emu.state == "Idle" and -60.0 < emu.position_deg < -59.0
            assert table.move_to(-50.0) == pytest.approx(-50.0, abs=0.004)


def test_home_without_homing_enabled_is_error_5(turntable):
    with pytest.raises(DeviceError, match=r"error:5 .*homing is not enabled"):
        turntable.home()
    assert turntable.move_to(5.0) == pytest.approx(5.0, abs=0.004)


def test_stop_during_a_move_holds_resets_and_leaves_the_controller_usable(turntable, emulator):
    outcome: dict = {}

    def long_move():
        try:
            turntable.move_to(900.0)
        except DeviceError as e:
            outcome["error"] = e

    mover = threading.Thread(target=long_move)
    mover.start()
    time.sleep(0.3)
    assert turntable.status().state == "moving"
    turntable.stop()
    mover.join(timeout=5)
    assert "interrupted by stop()" in str(outcome["error"])
    stopped_at = emulator.position_deg
    assert 60.0 < stopped_at < 800.0
    time.sleep(0.05)
    assert emulator.position_deg == stopped_at, "the axis must stay still after stop()"
    realtime = emulator.received_realtime
    assert realtime.index(b"!") < len(realtime) - 1 - realtime[::-1].index(b"\x18")
    # The hold completed before the reset, so GRBL kept the position: no ALARM:3.
    assert turntable.last_alarm is None
    assert turntable.position == pytest.approx(stopped_at, abs=0.004)
    assert turntable.move_to(0.0) == pytest.approx(0.0, abs=0.004)


def test_stop_when_idle_and_close_leave_no_alarm(turntable, emulator):
    turntable.stop()
    assert turntable.status().state == "idle"
    assert turntable.move_to(3.0) == pytest.approx(3.0, abs=0.004)


def test_soft_limits_are_enforced_before_anything_is_sent(emulator):
    with driver_for(emulator, limits_deg=(0.0, 180.0)) as table:
        sent_before = emulator.received_lines
        with pytest.raises(LimitError, match=r"outside the soft limits \[0.0°, 180.0°\]"):
            table.move_to(200.0)
        with pytest.raises(LimitError):
            table.move_to(float("nan"))
        assert emulator.received_lines == sent_before
        assert g1_lines(emulator) == []


# -- faults ----------------------------------------------------------------------------------

def test_stall_mid_move_times_out_naming_target_and_position(emulator):
    turntable = driver_for(emulator, reply_timeout_s=0.3)
    turntable.connect()
    emulator.stall_next_move(after_fraction=0.5)
    start = time.monotonic()
    with pytest.raises(DeviceTimeout) as info:
        turntable.move_to(90.0, timeout_s=0.4)
    # Bounded: the move timeout, then at most the hold wait and a reset.
    assert 0.4 <= time.monotonic() - start < 0.4 + 0.3 + 1.0
    message = str(info.value)
    assert "moving to 90.000°" in message and "feed hold sent" in message
    reported = float(re.search(r"last reported position (-?[\d.]+)°", message).group(1))
    assert reported == pytest.approx(45.0, abs=0.01)
    assert "(Run)" in message
    assert b"!" in emulator.received_realtime
    # The stalled hold never completed, so the reset gave ALARM:3, which the driver unlocked.
    assert turntable.last_alarm.startswith("ALARM:3")
    assert "$X" in emulator.received_lines
    assert turntable.move_to(10.0) == pytest.approx(10.0, abs=0.004)
    turntable.close()


def test_error_reply_is_a_clear_device_error(turntable, emulator):
    emulator.fail_next_command(22)
    with pytest.raises(DeviceError, match=r"error:22 to 'G1 X10 F36000': feed rate has not"):
        turntable.move_to(10.0)
    assert turntable.move_to(10.0) == pytest.approx(10.0, abs=0.004)


def test_axis_missing_on_the_controller_is_error_20():
    with GrblEmulator("pty", settings=FAST) as emu:  # a stock 3-axis GRBL has no A
        with driver_for(emu, axis="A") as table:
            with pytest.raises(DeviceError, match=r"error:20 .*unsupported or invalid g-code"):
                table.move_to(10.0)


def test_soft_limit_alarm_locks_until_reset_fault():
    # GRBL's machine space with soft limits is [-$130, 0].
    with GrblEmulator("tcp", settings={**FAST, 22: 1, 20: 1, 130: 90.0}) as emu:
        with driver_for(emu) as table:
            with pytest.raises(DeviceError, match=r"ALARM:2: soft limit"):
                table.move_to(10.0)
            assert emu.state == "Alarm"
            start = time.monotonic()
            status = table.status()
            assert status.state == "alarm" and status.detail["alarm"].startswith("ALARM:2")
            assert time.monotonic() - start < 0.1, "a halted GRBL answers no '?': do not wait"
            with pytest.raises(DeviceError, match="halted .*until reset_fault"):
                table.position
            sent = len(g1_lines(emu))
            with pytest.raises(DeviceError, match="in alarm .*nothing was sent"):
                table.move_to(-10.0)
            assert len(g1_lines(emu)) == sent
            table.reset_fault()
            assert emu.received_lines[-2:] == ["$X", "G21 G90 G94"]
            assert table.status().state == "idle"
            assert table.move_to(-10.0) == pytest.approx(-10.0, abs=0.004)


def test_injected_alarm_mid_move_then_home_recovers():
    with GrblEmulator("pty", settings={**FAST, 22: 1, 25: 60000.0}) as emu:
        with driver_for(emu) as table:
            timer = threading.Timer(0.05, emu.inject_alarm, args=(1,))
            timer.start()
            with pytest.raises(DeviceError, match=r"ALARM:1: hard limit triggered"):
                table.move_to(-300.0)
            timer.join()
            halted = emu.position_deg
            assert -300.0 < halted < 0.0
            assert table.status().state == "alarm"
            table.make_safe()  # an alarm already halted the axis: nothing to do, no error
            assert table.home() == pytest.approx(0.0, abs=0.004)
            assert "$H" in emu.received_lines
            assert table.move_to(-5.0) == pytest.approx(-5.0, abs=0.004)


def test_garbled_lines_and_fragmented_replies_are_survived(emulator, caplog):
    emulator.fragment_output(3)
    with driver_for(emulator, reply_timeout_s=1.0) as table:
        emulator.inject_noise()
        emulator.inject_noise(b"<Idle|MPos:garbage>\r\n")
        with caplog.at_level(logging.WARNING, logger="rig.drivers.grbl"):
            assert table.move_to(45.0) == pytest.approx(45.0, abs=0.004)
        assert table.garbled_lines == 2
        assert "ignoring unexpected line from GRBL" in caplog.text


def test_unsolicited_reports_interleaved_with_replies():
    with GrblEmulator("pty", settings=FAST, auto_report_interval_s=0.002) as emu:
        with driver_for(emu) as table:
            for target in (30.0, -30.0, 0.0):
                assert table.move_to(target) == pytest.approx(target, abs=0.004)
            assert table.settings[120] == FAST[120]


def test_a_controller_that_stops_answering_mid_move_times_out():
    with GrblEmulator("pty", settings=FAST) as emu:
        table = driver_for(emu, reply_timeout_s=0.2)
        table.connect()
        timer = threading.Timer(0.05, emu.freeze)
        timer.start()
        start = time.monotonic()
        with pytest.raises(DeviceTimeout, match=r"no status report within 0.200 s; "
                                                r"stopping failed: .*no status report"):
            table.move_to(900.0)
        assert time.monotonic() - start < 0.05 + 3 * 0.2 + 0.3
        timer.join()
        assert emu.received_realtime[-3:] == [b"?", b"!", b"?"]  # unanswered, hold, unanswered
        emu.freeze(False)
        table.reset_fault()
        assert table.move_to(0.0) == pytest.approx(0.0, abs=0.004)
        table.close()


def test_connection_lost_mid_move(emulator):
    table = driver_for(emulator)
    table.connect()
    timer = threading.Timer(0.05, emulator.drop_connection)
    timer.start()
    with pytest.raises(ConnectionLost, match="link to .* lost"):
        table.move_to(900.0)
    timer.join()
    assert not table.connected
    assert table.status().state == "disconnected"
    table.close()  # never raises for a lost link
    assert table.make_safe() is None
    if emulator.transport == "tcp":  # a TCP peer accepts the next connection
        table.connect()
        assert table.position == pytest.approx(emulator.position_deg, abs=0.01)
        table.close()


# -- configuration ---------------------------------------------------------------------------

RIG_TOML = """
[turntable]
driver = "grbl"
port = "{port}"
feed_deg_per_min = 36000
limits_deg = [-360, 360]
banner_timeout_s = 1.0
reply_timeout_s = 0.5
poll_interval_s = 0.01
move_timeout_s = 2
"""


def test_build_device_from_rig_description():
    with GrblEmulator("tcp", settings=FAST) as emu:
        description = RigDescription.from_toml(RIG_TOML.format(port=emu.port))
        table = build_device("turntable", description.turntable, description, {})
        assert isinstance(table, GrblTurntable) and table.name == "turntable"
        assert table.limits_deg == (-360.0, 360.0) and table.poll_interval_s == 0.01
        with table:
            assert table.move_to(270.0) == pytest.approx(270.0, abs=0.004)
            with pytest.raises(LimitError):
                table.move_to(400.0)


def test_rig_drives_a_grbl_turntable():
    pytest.importorskip("sim.devices", reason="simulated devices for the other three kinds")
    from rig.rig import Rig
    with GrblEmulator("tcp", settings=FAST) as emu:
        rig = Rig.from_description(RigDescription.from_toml(RIG_TOML.format(port=emu.port)))
        with rig:
            assert rig.move_to(turntable_deg=90.0)["turntable"] == pytest.approx(90.0, abs=0.004)
            assert rig.status()["turntable"].state == "idle"
            emu.stall_next_move(0.3)
            rig.turntable.move_timeout_s = 0.3
            with pytest.raises(DeviceTimeout, match="turntable: while moving to 180.000°"):
                rig.move_to(turntable_deg=180.0)
            assert emu.state == "Idle"  # held, reset and unlocked: the table is not turning
            rig.turntable.move_timeout_s = 2.0
            assert rig.move_to(turntable_deg=0.0)["turntable"] == pytest.approx(0.0, abs=0.004)


# -- protocol details the emulator must get right --------------------------------------------

def test_status_report_parsing():
    report = StatusReport.parse("<Hold:1|WPos:1.000,-2.500,3.000|Bf:15,128|FS:500,0|WCO:0,0,1>")
    assert (report.state, report.substate, report.word) == ("Hold", 1, "Hold:1")
    assert report.wpos == (1.0, -2.5, 3.0) and report.mpos is None
    assert report.wco == (0.0, 0.0, 1.0) and report.feed == 500.0
    for bad in ("<Idle>", "<Walking|MPos:0,0,0>", "<Idle|MPos:a,b,c>", "Idle|MPos:0,0,0"):
        with pytest.raises(ValueError):
            StatusReport.parse(bad)


def _exchange(port: serial.SerialBase, data: bytes, wait: float = 0.05) -> bytes:
    port.write(data)
    time.sleep(wait)
    return _drain(port)


def _drain(port: serial.SerialBase) -> bytes:
    out = bytearray()
    while port.in_waiting:  # a socket:// port counts 1 while anything is waiting
        out += port.read(port.in_waiting)
    return bytes(out)


def test_emulator_reset_alarms_only_when_motion_is_interrupted():
    with GrblEmulator("pty", settings=FAST) as emu:
        with serial.serial_for_url(emu.port, 115200, timeout=0.2) as port:
            port.reset_input_buffer()
            assert b"Grbl 1.1h ['$' for help]" in _exchange(port, b"\x18")
            assert _exchange(port, b"\r\n") == b"ok\r\nok\r\n"  # one reply per terminator
            assert _exchange(port, b"!?").startswith(b"<Hold:0|")  # hold while idle
            assert b"ALARM" not in _exchange(port, b"\x18")
            # Reset in the middle of a move: ALARM:3 before the banner, then locked.
            _exchange(port, b"G1 X500 F36000\n")
            reply = _exchange(port, b"\x18")
            assert reply.index(b"ALARM:3") < reply.index(b"Grbl 1.1h")
            assert b"[MSG:'$H'|'$X' to unlock]" in reply
            assert _exchange(port, b"G1 X0 F100\n") == b"error:9\r\n"
            assert _exchange(port, b"$X\n") == b"[MSG:Caution: Unlocked]\r\nok\r\n"
            # A hold that has finished decelerating keeps the position through a reset.
            _exchange(port, b"G1 X0 F36000\n")
            _exchange(port, b"!", wait=0.1)
            held = emu.position_deg
            assert b"ALARM" not in _exchange(port, b"\x18")
            assert emu.position_deg == held and emu.state == "Idle"


def test_emulator_planner_replies_before_motion_ends_and_resume_continues():
    with GrblEmulator("tcp", settings=FAST) as emu:
        with serial.serial_for_url(emu.port, 115200, timeout=0.2) as port:
            _exchange(port, b"\x18")
            assert _exchange(port, b"G1 X200 F36000\n", wait=0.02) == b"ok\r\n"
            assert emu.state == "Run" and 0.0 < emu.position_deg < 200.0
            _exchange(port, b"!", wait=0.1)
            held = emu.position_deg
            assert emu.state == "Hold:0" and held < 200.0
            _exchange(port, b"~", wait=0.45)
            assert emu.state == "Idle" and emu.position_deg == pytest.approx(200.0, abs=0.004)
            assert _exchange(port, b"G4 P0.1\n", wait=0.02) == b""  # dwell answers when done
            time.sleep(0.12)
            assert _drain(port) == b"ok\r\n"
            assert _exchange(port, b"$20=1\n") == b"error:10\r\n"  # soft limits need homing
            assert _exchange(port, b"G1 X1 X2\n") == b"error:25\r\n"
            assert _exchange(port, b"G0 G1 X1\n") == b"error:21\r\n"
            assert _exchange(port, b"$Q\n") == b"error:3\r\n"
            assert _exchange(port, b"X" * 90 + b"\n") == b"error:11\r\n"
