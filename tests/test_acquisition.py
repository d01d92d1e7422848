"""Acquisition of one viewpoint from a simulated rig: stored stacks, latency checks, faults.

The camera that lags is a `SimCamera` subclass: on chosen captures it returns the image of
the pattern shown before the current one (a frame exposed before the projector switched),
or never delivers one chosen pattern (the projector dropped it) — faults a real rig shows.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import open3d as o3d
import pytest

from reconstruction.acquisition import (AcquisitionError, acquire_view, decode_view,
                                        reconstruct_view)
from reconstruction.calibration import Calibration
from reconstruction.decode import Correspondence
from reconstruction.hdr import WeightMap
from reconstruction.response import ProjectorResponse
from reconstruction.patterns import OpenCVGrayCodeSet, PatternSet, generate
from reconstruction.stack import load_stack
from rig.config import HeadConfig, RigDescription, SimSceneConfig
from rig.errors import DeviceError
from rig.rig import Rig
from sim.devices import SimCamera, SimWorld
from sim.render import OBJECT, render


@pytest.fixture(scope="module")
def box_ply(tmp_path_factory):
    mesh = o3d.geometry.TriangleMesh.create_box(110.0, 110.0, 150.0)
    mesh.translate([-55.0, -55.0, 20.0])
    mesh.rotate(mesh.get_rotation_matrix_from_xyz((0.0, 0.0, np.radians(30.0))), center=(0, 0, 0))
    path = tmp_path_factory.mktemp("acq") / "box.ply"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return str(path)


class LaggingCamera(SimCamera):
    """A simulated camera that, the first time each image of `late` is shown (or at every
    capture, if `late` is "all"), returns the image of the pattern projected before it; and
    which never shows `dropped`: it keeps showing the last other pattern instead."""

    def __init__(self, name: str, world: SimWorld, late=(), dropped: np.ndarray | None = None):
        super().__init__(name, world)
        self.late = late if late == "all" else [np.asarray(x) for x in late]
        self.dropped = dropped
        self._last_seen = world.projector_image

    def _is_late(self, image: np.ndarray) -> bool:
        if self.late == "all":
            return True
        for k, x in enumerate(self.late):
            if np.array_equal(x, image):
                del self.late[k]
                return True
        return False

    def _capture(self, timeout_s: float) -> np.ndarray:
        now = self.world.projector_image
        if self.dropped is not None and np.array_equal(now, self.dropped):
            now = self._last_seen
        elif self._is_late(now):
            previous, self._last_seen = self._last_seen, now
            return render(self.world.view(), previous, self.world.settings, None)
        self._last_seen = now
        return render(self.world.view(), now, self.world.settings, None)


def box_rig(box_ply: str, **camera) -> Rig:
    rig = Rig.from_description(RigDescription(head=HeadConfig(resolution_scale=0.25),
                                              sim=SimSceneConfig(mesh=box_ply, noise=False)))
    if camera:
        rig.camera = LaggingCamera("camera", rig.camera.world, **camera)
    return rig


def patterns_for(rig: Rig) -> PatternSet:
    w, h = rig.projector.resolution
    return PatternSet(width=w, height=h)


def test_a_stored_stack_decodes_and_reconstructs_without_the_rig(box_ply, tmp_path):
    rig = box_rig(box_ply)
    calls = []
    with rig:
        rig.move_to(turntable_deg=10.0, elevation_deg=5.0)
        ps = patterns_for(rig)
        stack = acquire_view(rig, ps, tmp_path / "view", progress=lambda *a: calls.append(a))
        world = rig.camera.world
        view = world.view()
    n = ps.layout().n_frames
    assert [c[0] for c in calls] == list(range(1, n + 1)) and calls[-1] == (n, n, "row_phase03")

    loaded = load_stack(tmp_path / "view")        # the rig is closed now
    assert np.array_equal(loaded.frames, stack.frames)
    meta = json.loads((tmp_path / "view" / "stack.json").read_text())["meta"]
    assert meta["positions_deg"] == {"turntable": 10.0, "elevation": 5.0}
    assert meta["exposure_ms"] == 10.0 and meta["gain"] == 1.0 and meta["bit_depth"] == 8
    assert len(meta["timestamps_s"]) == n and np.all(np.diff(meta["timestamps_s"]) >= 0)
    assert meta["frames_captured"] == n and meta["recaptures"] == {} and meta["latency_checked"]
    assert meta["hdr"] is None

    corr = decode_view(loaded)
    saved = Correspondence.load(tmp_path / "view" / "correspondence.npz")
    assert np.array_equal(corr.mask, saved.mask) and np.array_equal(corr.u[corr.mask], saved.u[saved.mask])
    # Faces lit at grazing incidence (irradiance < 0.15) stay below the shadow threshold.
    lit = view.mask & (view.surface == OBJECT) & (view.irradiance > 0.15)
    assert corr.mask[lit].mean() > 0.98

    head = world.head
    cloud = reconstruct_view(loaded, head, normals_knn=None)
    on = lit[cloud.pixels[:, 1], cloud.pixels[:, 0]]
    assert on.sum() > 0.98 * lit.sum()
    truth = view.points_camera[cloud.pixels[:, 1], cloud.pixels[:, 0]]
    err = np.linalg.norm(cloud.points - truth, axis=1)[on]
    # Quarter resolution (a projector pixel is ~1.8 mm at 500 mm), 8-bit, no noise.
    assert np.sqrt(np.mean(err ** 2)) < 0.2

    # The same through a Calibration (X_p = R X_c + T) as a calibration file would give.
    T = head.proj_from_cam
    calib = Calibration(head.camera.K, np.zeros(5), head.camera.size, head.projector.K,
                        np.zeros(5), head.projector.size, T[:3, :3], T[:3, 3])
    again = reconstruct_view(loaded, calib, normals_knn=None)
    assert np.allclose(again.points, cloud.points)
    # In the world frame from the encoder positions stored with the stack.
    pose = head.world_from_camera(meta["positions_deg"]["turntable"], meta["positions_deg"]["elevation"])
    world_cloud = reconstruct_view(loaded, head, world_from_camera=pose, normals_knn=None)
    assert world_cloud.frame == "world"
    assert np.allclose(world_cloud.points[on], view.points_world[cloud.pixels[on, 1], cloud.pixels[on, 0]],
                       atol=1.0)
    with pytest.raises(AcquisitionError, match="Calibration, a HeadGeometry"):
        reconstruct_view(loaded, "calib.yml")


def test_late_frames_are_caught_and_recaptured(box_ply):
    with box_rig(box_ply) as rig:
        ps = patterns_for(rig)
        clean = acquire_view(rig, ps)
    images, names = generate(ps)
    late = [names.index(n) for n in ("black", "col_gray01", "col_gray03_inv", "col_phase01",
                                      "row_phase00")]
    with box_rig(box_ply, late=[images[k] for k in late]) as rig:
        stack = acquire_view(rig, ps)
    assert np.array_equal(stack.frames, clean.frames)
    # A late pattern frame is caught at its inverse, which then seems to repeat it.
    assert set(stack.meta["recaptures"]) == {"black", "col_gray01_inv", "col_gray03_inv",
                                            "col_phase01", "row_phase00"}
    assert stack.meta["frames_captured"] > len(names)


def test_a_camera_always_one_frame_late_still_gives_the_right_stack(box_ply):
    with box_rig(box_ply) as rig:
        ps = patterns_for(rig)
        clean = acquire_view(rig, ps)
    with box_rig(box_ply, late="all") as rig:
        stack = acquire_view(rig, ps)
    assert np.array_equal(stack.frames, clean.frames)
    assert len(stack.meta["recaptures"]) > len(ps.layout().names) // 2


def test_a_frame_that_never_shows_its_pattern_is_named(box_ply):
    ps = None
    with box_rig(box_ply) as rig:
        ps = patterns_for(rig)
    images, names = generate(ps)
    k = names.index("col_gray02_inv")
    with box_rig(box_ply, dropped=images[k]) as rig:
        with pytest.raises(AcquisitionError, match=r"frame 7 \('col_gray02_inv'\).*2 recaptures"):
            acquire_view(rig, ps)
    k = names.index("row_phase02")
    with box_rig(box_ply, dropped=images[k]) as rig:
        with pytest.raises(AcquisitionError, match="row_phase02.*copy of the previous"):
            acquire_view(rig, ps)


def test_an_axis_that_moves_during_the_stack_is_refused(box_ply):
    with box_rig(box_ply) as rig:
        world = rig.camera.world

        def nudge(done, planned, name):
            if done == 5:
                world.turntable_deg += 0.5

        with pytest.raises(AcquisitionError, match="turntable moved from 0.000° to 0.500°"):
            acquire_view(rig, patterns_for(rig), progress=nudge)


def test_bad_requests_are_named(box_ply, tmp_path):
    with box_rig(box_ply) as rig:
        ps = patterns_for(rig)
        with pytest.raises(AcquisitionError, match="hdr='hdr'"):
            acquire_view(rig, ps, hdr="hdr")
        with pytest.raises(AcquisitionError, match="640x400 projector, the rig's is 320x200"):
            acquire_view(rig, PatternSet(width=640, height=400))
        with pytest.raises(AcquisitionError, match="needs a scanrig PatternSet"):
            acquire_view(rig, OpenCVGrayCodeSet(width=320, height=200), hdr="weights")
        with pytest.raises(AcquisitionError, match="exposures_ms"):
            acquire_view(rig, ps, hdr="exposures", exposures_ms=[10.0, -1.0])
        (tmp_path / "file").write_text("")
        with pytest.raises(AcquisitionError, match="not a directory"):
            acquire_view(rig, ps, tmp_path / "file")
        # A camera fault mid-stack comes out as the rig's DeviceError, projector made safe.
        rig.camera.world.faults.add("camera", "capture", at=4, kind="error", reason="sensor fault")
        with pytest.raises(DeviceError, match="camera: while capturing a frame: sensor fault"):
            acquire_view(rig, ps)
        assert not rig.camera.world.projector_image.any()


def test_opencv_graycode_stacks_are_captured_and_checked_too(box_ply):
    ocv = OpenCVGrayCodeSet(width=320, height=200)
    images, names = generate(ocv)
    late = [images[names.index(n)] for n in ("white", "col_gray03_inv")]
    with box_rig(box_ply, late=late) as rig:
        view = rig.camera.world.view()
        stack = acquire_view(rig, ocv)
    # White and black come last in this layout but are captured (and checked) first.
    assert set(stack.meta["recaptures"]) == {"black", "col_gray03_inv"}
    corr = decode_view(stack)
    lit = view.mask & (view.surface == OBJECT)
    m = corr.mask & lit
    err = np.hypot(corr.u - view.proj_uv[..., 0], corr.v - view.proj_uv[..., 1])[m]
    # 1-px stripes at 1.5 camera pixels per projector pixel: many pixels straddle a stripe edge.
    assert m.sum() > 0.5 * lit.sum() and np.percentile(err, 99) < 1.0


def test_weight_maps_survive_a_camera_always_one_frame_late(box_ply, tmp_path):
    # At 25 ms the faces turned to the projector saturate; the weight map brings them back.
    # An uncorrected projector gamma of 2.2 makes the first map too bright (the uniform
    # levels are darker than assumed), so the refinement must see the weighted white right.
    def run(rig, out):
        rig.camera.exposure_ms = 25.0
        world = rig.camera.world
        world.settings = dataclasses.replace(world.settings, gamma=2.2)
        return acquire_view(rig, patterns_for(rig), out, hdr="weights")

    with box_rig(box_ply) as rig:
        clean = run(rig, tmp_path / "clean")
    with box_rig(box_ply, late="all") as rig:
        late = run(rig, tmp_path / "late")
    first = clean.meta["hdr"]["saturated_fraction"][0]
    assert first > 0.1 and clean.meta["hdr"]["iterations"] >= 2
    # A late copy of the dim uniform frame would show no saturation and stop the refinement
    # at once; it is caught, and the late camera's first weighted white shows what the clean
    # one did.
    assert late.meta["hdr"]["saturated_fraction"][0] == pytest.approx(first)
    assert late.meta["hdr"]["saturated_fraction"][-1] < 0.002
    # A late copy of the previous weighted white is not caught: it costs one more cut, so
    # the map may come out darker, never brighter.
    w_clean = WeightMap.load(tmp_path / "clean" / "hdr_weights.npz").weights
    w_late = WeightMap.load(tmp_path / "late" / "hdr_weights.npz").weights
    assert np.all(w_late <= w_clean + 1e-6) and w_late.min() < 0.9


def test_a_measured_projector_response_linearises_the_patterns(box_ply):
    gamma = ProjectorResponse(np.linspace(0, 1, 5), np.linspace(0, 1, 5) ** 2.2, 2.2, model="gamma")
    errors = {}
    with box_rig(box_ply) as rig:
        world = rig.camera.world
        world.settings = dataclasses.replace(world.settings, gamma=2.2)
        view = world.view()
        lit = view.mask & (view.surface == OBJECT) & (view.irradiance > 0.25)
        for label, response in (("raw", None), ("corrected", gamma)):
            stack = acquire_view(rig, patterns_for(rig), response=response)
            corr = decode_view(stack)
            m = corr.mask & lit
            assert m.sum() > 0.98 * lit.sum()
            err = np.hypot(corr.u - view.proj_uv[..., 0], corr.v - view.proj_uv[..., 1])[m]
            errors[label] = float(np.sqrt(np.mean(err ** 2)))
            assert stack.meta["response_corrected"] is (response is not None)
    # Sinusoids through x ** 2.2 gain harmonics that shift the phase; sent through the
    # inverse response they are sinusoids again.
    assert errors["corrected"] < 0.75 * errors["raw"]
