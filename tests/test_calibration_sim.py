"""Calibration from views the simulator renders: the true camera, projector and mounting
must come back. The board is a mesh in front of the default head (half resolution: camera
960×540, projector 640×400), with lens distortion on both devices; OpenCV Gray-code stacks
are rendered with sensor noise, decoded, and calibrated like a real capture."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from reconstruction.board import Chessboard
from reconstruction.calibration import Calibration, calibrate_from_dirs, calibrate_procam
from reconstruction.patterns import OpenCVGrayCodeSet
from reconstruction.stack import save_stack
from rig.head import HeadGeometry
from sim_chessboard import POSES, pose, simulated_frames, view_from_frames

BOARD = Chessboard(9, 7, 25.0)


def _head() -> HeadGeometry:
    base = HeadGeometry.default().scaled(0.5)
    camera = dataclasses.replace(base.camera, dist=(-0.08, 0.05, 0.0005, -0.0003, 0.0))
    projector = dataclasses.replace(base.projector, dist=(0.03, -0.04, 0.0, 0.0, 0.0))
    return HeadGeometry(camera, projector, base.proj_from_cam, base.radius_mm, base.centre_height_mm)


HEAD = _head()


@pytest.fixture(scope="module")
def stacks() -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [simulated_frames(HEAD, BOARD, pose(rv, c, BOARD), rng) for rv, c in POSES]


@pytest.fixture(scope="module")
def calibration(stacks) -> Calibration:
    views = [view_from_frames(f, HEAD, f"pose {k}") for k, f in enumerate(stacks)]
    return calibrate_procam(views, BOARD, HEAD.projector.size)


def test_true_models_are_recovered(calibration):
    cam, proj, proj_from_cam = calibration.to_head_models()
    for est, true in ((cam, HEAD.camera), (proj, HEAD.projector)):
        assert est.size == true.size
        assert est.fx == pytest.approx(true.fx, rel=2e-3)
        assert est.fy == pytest.approx(true.fy, rel=2e-3)
        assert abs(est.cx - true.cx) < 1.0 and abs(est.cy - true.cy) < 1.0
        assert abs(est.dist[0] - true.dist[0]) < 0.01 and abs(est.dist[1] - true.dist[1]) < 0.05
    true_T = HEAD.proj_from_cam[:3, 3]
    assert np.linalg.norm(calibration.T) == pytest.approx(np.linalg.norm(true_T), rel=2e-3)
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(calibration.R @ HEAD.proj_from_cam[:3, :3].T)[0])) < 0.1
    assert np.allclose(proj_from_cam[:3, 3], calibration.T)
    geometry = calibration.to_head_geometry(HEAD.radius_mm, HEAD.centre_height_mm)
    # The calibrated head puts the projector where the true one is, to a fraction of a mm.
    true_centre = HEAD.world_from_projector(0.0, 30.0)[:3, 3]
    assert np.linalg.norm(geometry.world_from_projector(0.0, 30.0)[:3, 3] - true_centre) < 0.5
    # Rendered with noise and decoded to whole projector pixels: a few hundredths of a pixel.
    assert calibration.stereo_rms < 0.1
    assert calibration.points_per_view.tolist() == [63] * len(POSES)


def test_capture_directories_calibrate_like_the_views(stacks, tmp_path):
    """Stacks saved by reconstruction.stack and read back through calibrate_from_dirs."""
    dirs = []
    for k, frames in enumerate(stacks[:3]):
        save_stack(tmp_path / f"pose{k}", frames, OpenCVGrayCodeSet(width=640, height=400))
        dirs.append(tmp_path / f"pose{k}")
    from_dirs = calibrate_from_dirs(dirs, "opencv-graycode", HEAD.projector.size, str(BOARD))
    views = [view_from_frames(f, HEAD) for f in stacks[:3]]
    direct = calibrate_procam(views, BOARD, HEAD.projector.size)
    assert from_dirs.view_names == [f"pose{k}" for k in range(3)]
    assert np.allclose(from_dirs.camera_K, direct.camera_K) and np.allclose(from_dirs.T, direct.T)
