"""Simulated devices: a Rig built from a description scans the rendered world, moves with a
trapezoidal profile in real time, and fails as the fault plan says while the Rig makes safe."""
from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np
import open3d as o3d
import pytest

from rig.config import HeadConfig, RigDescription, SimAxisConfig, SimCameraConfig, SimSceneConfig
from rig.errors import ConfigError, DeviceError, DeviceTimeout, LimitError
from rig.rig import Rig
from sim.devices import SimArm, SimCamera, SimProjector, SimTurntable, SimWorld, TrapezoidProfile
from sim.render import cast_view, render
from sim.scene import Scene


@pytest.fixture(scope="module")
def box_ply(tmp_path_factory):
    """A 60 × 40 × 90 mm box standing off-centre on the table (so turning the table shows)."""
    m = o3d.geometry.TriangleMesh.create_box(60.0, 40.0, 90.0)
    m.translate([10.0, -20.0, 0.0])
    path = tmp_path_factory.mktemp("mesh") / "box.ply"
    o3d.io.write_triangle_mesh(str(path), m)
    return str(path)


def describe(mesh, **kw):
    sim = SimSceneConfig(mesh=mesh, noise=kw.pop("noise", True), seed=3)
    return RigDescription(head=HeadConfig(resolution_scale=0.25), sim=sim, **kw)


def test_profile_is_trapezoidal_or_triangular_in_closed_form():
    p = TrapezoidProfile(10.0, 100.0, 360.0, 3600.0)
    assert p.duration_s == pytest.approx(90 / 360 + 360 / 3600)
    assert p.state(p.duration_s / 2) == pytest.approx((55.0, 360.0))
    assert p.state(0.05) == pytest.approx((10.0 + 0.5 * 3600 * 0.05 ** 2, 180.0))
    assert p.state(10.0) == (100.0, 0.0)
    short = TrapezoidProfile(5.0, -5.0, 360.0, 3600.0)
    assert short.duration_s == pytest.approx(2 * math.sqrt(10 / 3600))
    assert short.state(short.duration_s / 2)[1] == pytest.approx(-math.sqrt(10 * 3600))
    for x in (0.0, 3.0, 45.0, 88.0, 90.0):
        assert p.state(p.time_at(x))[0] == pytest.approx(10.0 + x)


def test_rig_from_description_shares_one_world_and_moves_in_profile_time(box_ply):
    desc = describe(box_ply)
    rig = Rig.from_description(desc)
    assert isinstance(rig.turntable, SimTurntable) and isinstance(rig.arm, SimArm)
    assert isinstance(rig.camera, SimCamera) and isinstance(rig.projector, SimProjector)
    world = rig.camera.world
    assert rig.projector.world is world and rig.turntable.world is world and rig.arm.world is world
    with rig:
        t0 = time.monotonic()
        assert rig.move_to(turntable_deg=90.0) == {"turntable": 90.0, "elevation": 0.0}
        took = time.monotonic() - t0
        expected = TrapezoidProfile(0, 90, desc.turntable.speed_deg_s, desc.turntable.accel_deg_s2).duration_s
        assert expected - 0.005 <= took <= expected + 0.5       # slack for a loaded machine
        assert world.turntable_deg == 90.0

        # During a move the reported position follows the profile.
        profile = TrapezoidProfile(0.0, 30.0, desc.arm.speed_deg_s, desc.arm.accel_deg_s2)
        mover = threading.Thread(target=rig.arm.move_to, args=(30.0,))
        start = time.monotonic()
        mover.start()
        time.sleep(profile.duration_s / 2)
        before = time.monotonic() - start
        pos = rig.arm.position
        after = time.monotonic() - start
        mover.join()
        # The move started between `start` and `before`; the read happened before `after`.
        assert profile.state(before - 0.05)[0] - 1e-9 <= pos <= profile.state(after)[0] + 1e-9
        assert 0.0 < pos < 30.0
        assert rig.arm.position == 30.0 and world.elevation_deg == 30.0
        assert rig.status()["arm"].state == "idle"


def test_soft_limits_refuse_before_anything_moves(box_ply):
    with Rig.from_description(describe(box_ply)) as rig:
        with pytest.raises(LimitError, match=r"arm: while moving to 85.*soft limits \[0.0°, 80.0°\]"):
            rig.move_to(turntable_deg=45.0, elevation_deg=85.0)
        assert rig.positions() == {"turntable": 0.0, "elevation": 0.0}


def test_capture_after_show_sees_that_pattern(box_ply):
    with Rig.from_description(describe(box_ply)) as rig:
        rig.move_to(turntable_deg=20.0, elevation_deg=25.0)
        view = rig.camera.world.view()
        w, h = rig.projector.resolution
        white = rig.project_and_capture(np.full((h, w), 255, np.uint8)).astype(float)
        black = rig.project_and_capture(np.zeros((h, w), np.uint8)).astype(float)
        lit = view.mask & (view.albedo > 0.3)
        assert lit.sum() > 5000
        assert white[lit].mean() > 20 * max(black[lit].mean(), 1.0)
        half = np.zeros((h, w), np.uint8)
        half[:, : w // 2] = 255
        frame = rig.project_and_capture(half).astype(float)
        u = view.proj_uv[..., 0]
        left, right = lit & (u < w / 2 - 2), lit & (u > w / 2 + 2)
        assert left.sum() > 1000 and right.sum() > 1000
        assert np.allclose(frame[left], white[left], atol=8) and (frame[right] < 8).all()


def test_frames_are_renders_of_the_current_axis_positions(box_ply):
    desc = describe(box_ply, noise=False)
    with Rig.from_description(desc) as rig:
        world = rig.camera.world
        w, h = rig.projector.resolution
        pattern = np.tile((np.arange(w) % 16 * 16).astype(np.uint8), (h, 1))
        rig.projector.show(pattern)
        rig.move_to(turntable_deg=45.0, elevation_deg=20.0)
        expected = render(cast_view(world.scene, world.head, 45.0, 20.0), pattern, world.settings)
        assert np.array_equal(rig.camera.capture(), expected)
        # Emulated firmware drives the position attribute; the idle axis and the camera follow it.
        world.turntable_deg = 135.0
        assert rig.turntable.position == 135.0
        other = rig.camera.capture()
        assert np.array_equal(other, render(cast_view(world.scene, world.head, 135.0, 20.0), pattern, world.settings))
        assert not np.array_equal(other, expected)


def test_camera_settings_come_from_the_configuration(box_ply):
    desc = describe(box_ply, camera=SimCameraConfig(driver="sim", exposure_ms=40.0, gain=1.0, bit_depth=12))
    with Rig.from_description(desc) as rig:
        w, h = rig.projector.resolution
        frame = rig.project_and_capture(np.full((h, w), 255, np.uint8))
        assert frame.dtype == np.uint16 and frame.max() == 4095   # 40 ms saturates white
        rig.camera.exposure_ms = 5.0
        assert rig.camera.capture().max() < 4095
        with pytest.raises(ValueError, match="camera: .*exposure_ms"):
            rig.camera.exposure_ms = 0.0


def test_camera_error_fault_raises_and_the_rig_makes_safe(box_ply):
    with Rig.from_description(describe(box_ply)) as rig:
        world = rig.camera.world
        world.faults.add("camera", "capture", at=2, kind="error", reason="sensor overheated")
        w, h = rig.projector.resolution
        white = np.full((h, w), 255, np.uint8)
        rig.project_and_capture(white)
        # An arm move in progress elsewhere must be stopped by the rig's safe state.
        outcome = {}

        def move():
            try:
                rig.arm.move_to(60.0)
            except DeviceError as e:
                outcome["error"] = e

        mover = threading.Thread(target=move)
        mover.start()
        time.sleep(0.2)
        with pytest.raises(DeviceError, match="camera: while capturing a frame: sensor overheated") as err:
            rig.project_and_capture(white)
        assert err.value.device == "camera"
        assert not world.projector_image.any()             # blanked
        assert rig.status()["projector"].state == "dark"
        mover.join(timeout=5)
        assert "stopped at" in str(outcome["error"]) and outcome["error"].device == "arm"
        time.sleep(0.1)
        stopped_at = rig.arm.position
        assert 0.0 < stopped_at < 60.0
        time.sleep(0.1)
        assert rig.arm.position == stopped_at and rig.status()["arm"].state == "idle"
        assert world.faults.fired[0][1] == 2


def test_dropped_frame_times_out_once_and_a_hang_persists(box_ply):
    with Rig.from_description(describe(box_ply)) as rig:
        faults = rig.camera.world.faults
        faults.add("camera", "capture", at=1, kind="timeout")
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="camera: while capturing a frame: no answer within 0.05"):
            rig.camera.capture(timeout_s=0.05)
        assert 0.05 <= time.monotonic() - t0 < 1.0
        assert rig.camera.capture(timeout_s=0.05).shape == (270, 480)
        faults.add("camera", "capture", at=4, kind="hang")   # calls count from the start: 4th on
        assert rig.camera.capture(timeout_s=0.05) is not None
        for _ in range(2):
            with pytest.raises(DeviceTimeout):
                rig.camera.capture(timeout_s=0.02)
        faults.clear()
        assert rig.camera.capture(timeout_s=0.05) is not None


def test_stalled_turntable_times_out_where_it_stalled(box_ply):
    desc = describe(box_ply, turntable=SimAxisConfig(driver="sim", move_timeout_s=0.6))
    with Rig.from_description(desc) as rig:
        rig.turntable.world.faults.add("turntable", "move", at=1, kind="stall", fraction=0.25)
        with pytest.raises(DeviceTimeout, match=r"turntable: while moving to 90.000°: .*stalled; at 22.500°"):
            rig.move_to(turntable_deg=90.0)
        assert rig.turntable.position == pytest.approx(22.5)
        assert rig.status()["turntable"].state == "idle"     # made safe: the stall is cleared
        assert rig.move_to(turntable_deg=30.0)["turntable"] == 30.0


def test_a_move_longer_than_its_timeout_is_braked_by_the_rig(box_ply):
    desc = describe(box_ply, turntable=SimAxisConfig(driver="sim", move_timeout_s=0.1))
    with Rig.from_description(desc) as rig:
        with pytest.raises(DeviceTimeout, match="move was still running"):
            rig.move_to(turntable_deg=180.0)
        time.sleep(0.15)                                     # 360 °/s braked at 3600 °/s² takes 0.1 s
        a = rig.turntable.position
        time.sleep(0.05)
        assert rig.turntable.position == a and 10.0 < a < 180.0


def test_bad_fault_plans_and_scene_configurations_are_named(box_ply):
    world = SimWorld.from_description(describe(box_ply))
    with pytest.raises(ValueError, match="'camera' has no operation 'move'"):
        world.faults.add("camera", "move")
    with pytest.raises(ValueError, match="a stall needs an axis motion"):
        world.faults.add("camera", "capture", kind="stall")
    with pytest.raises(ValueError, match="kind 'explode'"):
        world.faults.add("arm", "move", kind="explode")
    with pytest.raises(ConfigError, match="both mesh and figure"):
        SimWorld.from_description(RigDescription.simulated(mesh=box_ply, figure="humanoid:rest"))
    with pytest.raises(ConfigError, match=r"\[sim\] mesh = '/nonexistent.ply'"):
        SimWorld.from_description(RigDescription.simulated(mesh="/nonexistent.ply"))


def test_a_procedural_figure_stands_in_the_simulated_world():
    figures = pytest.importorskip("sim.figures")
    world = SimWorld.from_description(RigDescription.simulated(figure="humanoid:rest"))
    fig = figures.make_figure("humanoid", "rest")
    assert np.array_equal(world.scene.faces, fig.faces)
    assert np.allclose(world.scene.albedo, fig.albedo)
    with pytest.raises(ConfigError, match=r"\[sim\] figure = 'dragon:rest'"):
        SimWorld.from_description(RigDescription.simulated(figure="dragon:rest"))


def test_a_real_driver_over_emulated_firmware_turns_the_simulated_world(box_ply):
    """The GRBL driver talks to the GRBL emulator; the emulator's position drives the world."""
    from rig.drivers.grbl import GrblTurntable
    from sim.firmware.grbl import GrblEmulator

    world = SimWorld.from_description(describe(box_ply, noise=False))
    fast = {110: 60000.0, 120: 20000.0}
    with GrblEmulator("tcp", settings=fast, on_position=lambda deg: setattr(world, "turntable_deg", deg)) as emu:
        table = GrblTurntable(port=emu.port, feed_deg_per_min=36000.0, banner_timeout_s=1.0,
                              reply_timeout_s=0.5, poll_interval_s=0.01, move_timeout_s=5.0)
        rig = Rig(SimProjector("projector", world), SimCamera("camera", world), table,
                  SimArm("arm", world, speed_deg_s=120.0))
        with rig:
            rig.move_to(turntable_deg=60.0, elevation_deg=15.0)
            deadline = time.monotonic() + 1.0
            while world.turntable_deg != pytest.approx(60.0, abs=1e-6) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert world.turntable_deg == pytest.approx(60.0, abs=1e-6)
            w, h = rig.projector.resolution
            white = np.full((h, w), 255, np.uint8)
            expected = render(cast_view(world.scene, world.head, 60.0, 15.0), white, world.settings)
            assert np.array_equal(rig.project_and_capture(white), expected)


def test_an_axis_that_will_not_stop_is_reported_and_the_others_are_still_made_safe(box_ply):
    with Rig.from_description(describe(box_ply)) as rig:
        world = rig.camera.world
        world.faults.add("turntable", "stop", at=1, kind="error", reason="drive not answering")
        w, h = rig.projector.resolution
        rig.projector.show(np.full((h, w), 255, np.uint8))
        mover = threading.Thread(target=lambda: pytest.raises(DeviceError, rig.arm.move_to, 60.0))
        mover.start()
        time.sleep(0.2)
        assert rig.make_safe() == ["turntable"]
        mover.join(timeout=5)
        time.sleep(0.1)                                      # 60 °/s brakes in 17 ms
        assert not world.projector_image.any() and not rig.arm.moving


def test_time_scale_runs_motion_faster_than_real_time(box_ply):
    with Rig.from_description(describe(box_ply)) as rig:
        rig.turntable.world.time_scale = 10.0
        # three half turns, 1.8 s simulated: 0.18 s at ten times real time, so the bound
        # leaves over a second for a loaded machine's scheduling
        t0 = time.monotonic()
        for target in (180.0, 0.0, 180.0):
            rig.move_to(turntable_deg=target)
        took = time.monotonic() - t0
        full = 3 * TrapezoidProfile(0.0, 180.0, 360.0, 3600.0).duration_s
        assert full / 10 - 0.015 <= took < 0.8 * full
        assert rig.turntable.position == 180.0


def test_placing_a_new_scene_drops_the_casts_of_the_old_one(box_ply):
    desc = describe(box_ply, noise=False)
    with Rig.from_description(desc) as rig:
        world = rig.camera.world
        w, h = rig.projector.resolution
        rig.projector.show(np.full((h, w), 255, np.uint8))
        rig.move_to(turntable_deg=30.0, elevation_deg=20.0)
        box = rig.camera.capture()
        figures = pytest.importorskip("sim.figures")
        fig = figures.make_figure("humanoid", "rest", resolution_mm=4.0)
        world.place(Scene.from_arrays(fig.vertices, fig.faces, fig.albedo, table_texture=world.scene.table_texture))
        # Same viewpoint, so only a dropped cache makes the camera see the figure.
        frame = rig.camera.capture()
        expected = render(cast_view(world.scene, world.head, 30.0, 20.0), world.projector_image, world.settings)
        assert np.array_equal(frame, expected) and not np.array_equal(frame, box)
        # With a seed, the noise of the frames that follow is that seed's.
        world.settings = dataclasses.replace(world.settings, noise=True)
        world.place(world.scene, seed=7)
        noisy = rig.camera.capture()
        world.place(world.scene, seed=7)
        assert np.array_equal(rig.camera.capture(), noisy) and not np.array_equal(noisy, frame)


def test_a_move_read_as_done_ends_at_its_target(box_ply, monkeypatch):
    """The axis reads its motion once per sync: on a loaded machine the clock can pass the
    profile's end between two readings, and a position read before the end must not stay
    behind as the rest position (the API's home once returned 2.8e-8° for 0°)."""
    import sim.devices as devices
    with Rig.from_description(describe(box_ply)) as rig:
        rig.move_to(elevation_deg=12.5)
        arm = rig.arm
        profile = TrapezoidProfile(12.5, 0.0, arm.speed_deg_s, arm.accel_deg_s2)
        clock = iter([0.0, profile.duration_s - 1e-4, profile.duration_s + 1e-4] + [profile.duration_s + 1.0] * 10)
        monkeypatch.setattr(devices.time, "monotonic", lambda: next(clock))
        with arm._lock:
            arm._motion = devices._Motion(profile, 1.0)
        while arm._motion is not None:
            arm.sync()
        assert arm.world.elevation_deg == 0.0
