"""The real turntable and arm drivers, over their emulated firmware, run a simulated scan:
GRBL over a pty and a Modbus drive over TCP move the simulated world; the structured-light
acquisition captures through the simulated camera and projector; the views land on the true
surface when placed by the positions the real drivers report."""
import time

import numpy as np
import open3d as o3d
import pytest

from reconstruction.acquisition import acquire_view, reconstruct_view
from reconstruction.patterns import PatternSet
from reconstruction.triangulate import to_world
from rig.config import HeadConfig, RigDescription, SimSceneConfig
from rig.drivers.grbl import GrblTurntable
from rig.drivers.modbus_arm import ModbusArm
from rig.rig import Rig
from sim.devices import SimCamera, SimProjector, SimWorld
from sim.figures import make_figure
from sim.firmware.grbl import GrblEmulator
from sim.firmware.modbus_drive import ModbusDriveEmulator


def wait_for(get, value, timeout=2.0):
    deadline = time.monotonic() + timeout
    while abs(get() - value) > 1e-3 and time.monotonic() < deadline:
        time.sleep(0.01)
    return get()


def test_a_scan_through_grbl_and_modbus_firmware(tmp_path):
    fig = make_figure("humanoid", "rest", resolution_mm=3)
    fig.save(tmp_path / "fig")
    desc = RigDescription(head=HeadConfig(resolution_scale=0.25),
                          sim=SimSceneConfig(mesh=str(tmp_path / "fig" / "mesh.ply"), noise=False))
    world = SimWorld.from_description(desc)
    head = world.head
    fast = {110: 60000.0, 120: 20000.0}
    with GrblEmulator("pty", settings=fast, on_position=lambda d: setattr(world, "turntable_deg", d)) as grbl, \
            ModbusDriveEmulator(on_position=lambda d: setattr(world, "elevation_deg", d), tick_s=0.005) as drive:
        table = GrblTurntable(port=grbl.port, feed_deg_per_min=36000.0, banner_timeout_s=2.0,
                              reply_timeout_s=1.0, poll_interval_s=0.01, move_timeout_s=10.0)
        arm = ModbusArm("arm", drive.url, speed_deg_s=500.0, poll_interval_s=0.01, timeout_s=2.0,
                        move_timeout_s=10.0)
        rig = Rig(SimProjector("projector", world), SimCamera("camera", world), table, arm, desc)
        w, h = head.projector.size
        patterns = PatternSet(width=w, height=h, period_px=4)
        vertices = o3d.core.Tensor(fig.vertices.astype(np.float32))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(vertices, o3d.core.Tensor(fig.faces.astype(np.uint32)))
        with rig:
            for tt, el in ((30.0, 20.0), (210.0, 35.0)):
                pos = rig.move_to(tt, el)
                assert pos["turntable"] == pytest.approx(tt, abs=0.01)
                assert pos["elevation"] == pytest.approx(el, abs=0.05)
                # The firmware, not the simulator, moved the world.
                assert wait_for(lambda: world.turntable_deg, pos["turntable"]) == pytest.approx(pos["turntable"], abs=1e-3)
                assert wait_for(lambda: world.elevation_deg, pos["elevation"]) == pytest.approx(pos["elevation"], abs=1e-3)
                stack = acquire_view(rig, patterns, tmp_path / f"view_{tt:.0f}")
                cloud = to_world(reconstruct_view(stack, head, normals_knn=None),
                                 head.world_from_camera(pos["turntable"], pos["elevation"]))
                on_figure = cloud.points[cloud.points[:, 2] > 2.0]
                d = scene.compute_distance(o3d.core.Tensor(on_figure.astype(np.float32))).numpy()
                assert len(on_figure) > 2000
                # 0.15 mm RMS here at quarter resolution; a view misplaced by 0.5° would be
                # off by more than a millimetre.
                assert np.sqrt(np.mean(d ** 2)) < 0.25 and np.percentile(d, 99) < 0.6
