"""Projector-camera calibration: board strings, local homographies on closed-form data, input
checks, file round trips, and the real procam-chessboard captures against the reference
calibration made from them. Recovery of known models from rendered views is in
test_calibration_sim.py."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from reconstruction.board import BoardError, Chessboard, parse_board
from reconstruction.calibration import (Calibration, CalibrationError, ProcamView, calibrate_from_dirs,
                                        calibrate_procam, load_view, project_corners)
from reconstruction.decode import Correspondence
from reconstruction.response import ProjectorResponse
from rig.head import PinholeModel

DATA = Path("/work/shared/data/procam-chessboard")


# -- board descriptions ---------------------------------------------------------------------

def test_board_string_parses_and_prints_back():
    b = parse_board("chessboard:9x7:75")
    assert (b.cols, b.rows, b.square_mm) == (9, 7, 75.0)
    assert str(b) == "chessboard:9x7:75"
    assert Chessboard.parse(" Chessboard:4x3:12.5 ").square_mm == 12.5
    pts = b.object_points()
    assert pts.shape == (63, 3) and pts.dtype == np.float32
    assert np.allclose(pts[1], [75, 0, 0]) and np.allclose(pts[9], [0, 75, 0]) and np.all(pts[:, 2] == 0)


@pytest.mark.parametrize("text", ["chessboard:9x7", "checkers:9x7:75", "chessboard:9x7:-3",
                                  "chessboard:1x7:75", "chessboard:9by7:75", ""])
def test_bad_board_string_is_named(text):
    with pytest.raises(BoardError, match="chessboard"):
        parse_board(text)


# -- local homographies -------------------------------------------------------------------

def test_local_homography_maps_corner_with_subpixel_accuracy():
    rng = np.random.default_rng(0)
    H = np.array([[0.93, 0.08, 41.0], [-0.05, 1.1, 17.0], [2e-4, -1e-4, 1.0]])
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    q = H @ np.stack([xx.ravel(), yy.ravel(), np.ones(xx.size)])
    u, v = (q[0] / q[2]).reshape(h, w), (q[1] / q[2]).reshape(h, w)
    u, v = np.rint(u), np.rint(v)                     # whole projector pixels, as Gray code gives
    bad = rng.random((h, w)) < 0.03                   # a few wildly wrong decodes
    u[bad] += rng.integers(-40, 40, bad.sum())
    mask = rng.random((h, w)) > 0.2                   # and some undecoded pixels
    corr = Correspondence(np.where(mask, u, np.nan), np.where(mask, v, np.nan), mask,
                          mask.astype(np.float32), (300, 300))
    corners = np.array([[40.3, 50.7], [100.55, 60.1], [80.9, 90.25]])
    truth = H @ np.column_stack([corners, np.ones(3)]).T
    truth = (truth[:2] / truth[2]).T
    proj, ok = project_corners(corners, corr, half_window=15)
    assert ok.all()
    assert np.max(np.linalg.norm(proj - truth, axis=1)) < 0.05
    # Without RANSAC the wrong decodes pull the estimate off by far more.
    plain, _ = project_corners(corners, corr, half_window=15, ransac_px=None)
    assert np.max(np.linalg.norm(plain - truth, axis=1)) > 0.2
    # A corner next to the image edge or on undecoded pixels is rejected, not guessed.
    empty = Correspondence(np.full((h, w), np.nan), np.full((h, w), np.nan), np.zeros((h, w), bool),
                           np.zeros((h, w), np.float32), (300, 300))
    _, ok = project_corners(corners, empty)
    assert not ok.any()


def _blank_view(name: str, size=(800, 600), proj_size=(640, 400)) -> ProcamView:
    w, h = size
    nan = np.full((h, w), np.nan, np.float32)
    corr = Correspondence(nan, nan.copy(), np.zeros((h, w), bool), np.zeros((h, w), np.float32), proj_size)
    return ProcamView(np.full((h, w), 128, np.uint8), corr, name)


def test_calibration_inputs_are_checked():
    views = [_blank_view(f"v{i}") for i in range(3)]
    with pytest.raises(CalibrationError, match="at least 3"):
        calibrate_procam(views[:2], "chessboard:9x7:25", (640, 400))
    with pytest.raises(CalibrationError, match="v0: correspondence is for a"):
        calibrate_procam(views, "chessboard:9x7:25", (1024, 768))
    with pytest.raises(CalibrationError, match="v0: chessboard:9x7:25 not found"):
        calibrate_procam(views, "chessboard:9x7:25", (640, 400))
    odd = ProcamView(np.zeros((10, 10), np.uint8), views[0].correspondence, "odd")
    with pytest.raises(CalibrationError, match="odd: image"):
        calibrate_procam([odd, *views[1:]], "chessboard:9x7:25", (640, 400))


# -- files ----------------------------------------------------------------------------------

CAM = PinholeModel(800, 600, 900.0, 905.0, 405.0, 296.0, (-0.12, 0.09, 0.0008, -0.0005, 0.0))
PROJ = PinholeModel(640, 400, 780.0, 782.0, 322.0, 260.0, (0.03, -0.04, 0.0, 0.0, 0.0))
R_TRUE = cv2.Rodrigues(np.array([0.01, 0.2, -0.02]))[0]
T_TRUE = np.array([-176.0, 2.0, 37.0])


def _some_calibration() -> Calibration:
    levels = np.linspace(0, 1, 5)
    return Calibration(
        camera_K=CAM.K, camera_dist=np.array(CAM.dist), camera_size=CAM.size,
        projector_K=PROJ.K, projector_dist=np.array(PROJ.dist), projector_size=PROJ.size,
        R=R_TRUE, T=T_TRUE, camera_rms=0.11, projector_rms=0.22, stereo_rms=0.33,
        camera_view_rms=[0.1, 0.12, 0.11], projector_view_rms=[0.2, 0.25, 0.21],
        stereo_view_rms=[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], camera_std=[1, 2, 3, 4],
        projector_std=[5, 6, 7, 8], view_names=["a", "b", "c"], points_per_view=[63, 60, 58],
        board="chessboard:9x7:25", response=ProjectorResponse(levels, levels ** 2.2, 2.2))


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_save_load_round_trip(tmp_path, suffix):
    c = _some_calibration()
    path = tmp_path / f"calib{suffix}"
    c.save(path)
    d = Calibration.load(path)
    for name in ("camera_K", "camera_dist", "projector_K", "projector_dist", "R", "T", "camera_view_rms",
                 "projector_view_rms", "stereo_view_rms", "camera_std", "projector_std", "points_per_view"):
        assert np.allclose(getattr(d, name), getattr(c, name)), name
    assert (d.camera_size, d.projector_size) == (c.camera_size, c.projector_size)
    assert (d.camera_rms, d.projector_rms, d.stereo_rms) == (0.11, 0.22, 0.33)
    assert d.view_names == ["a", "b", "c"] and d.board == "chessboard:9x7:25"
    assert d.response.gamma == 2.2 and np.allclose(d.response.output, c.response.output)
    # OpenCV users read it with plain FileStorage under procam-calibration's key names.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert np.allclose(fs.getNode("cam_int").mat(), CAM.K)
    assert np.allclose(fs.getNode("roration").mat(), R_TRUE)
    assert fs.getNode("rms").real() == 0.33
    fs.release()


def test_yaml_is_opencv_yaml(tmp_path):
    _some_calibration().save(tmp_path / "c.yml")
    assert (tmp_path / "c.yml").read_text().startswith("%YAML")


def test_reference_file_loads():
    ref = Calibration.load(DATA / "calibration_result.xml", projector_size=(1024, 768))
    assert ref.camera_size == (1280, 1024)
    assert ref.camera_K[0, 0] == pytest.approx(3452.39, abs=0.01)
    assert ref.stereo_rms == pytest.approx(0.8566, abs=1e-4)
    assert ref.T[1] == pytest.approx(-630.457, abs=1e-3)
    with pytest.raises(CalibrationError, match="pass projector_size"):
        Calibration.load(DATA / "calibration_result.xml")


def test_bad_files_are_named(tmp_path):
    with pytest.raises(CalibrationError, match="no such calibration file"):
        Calibration.load(tmp_path / "nope.yml")
    (tmp_path / "junk.yml").write_text("%YAML:1.0\n---\nfoo: 1\n")
    with pytest.raises(CalibrationError, match="missing img_shape"):
        Calibration.load(tmp_path / "junk.yml")


# -- the real captures ----------------------------------------------------------------------

needs_data = pytest.mark.skipif(not (DATA / "capture_0").is_dir(), reason="procam-chessboard data absent")


@pytest.fixture(scope="module")
def real_views() -> list[ProcamView]:
    return [load_view(DATA / f"capture_{i}", "opencv-graycode", (1024, 768)) for i in range(5)]


@pytest.fixture(scope="module")
def real_calibration(real_views) -> Calibration:
    return calibrate_procam(real_views, "chessboard:9x7:75", (1024, 768))


@needs_data
def test_real_captures_beat_the_reference(real_calibration):
    c = real_calibration
    ref = Calibration.load(DATA / "calibration_result.xml", projector_size=(1024, 768))
    # The reference's 0.857 px counts projector errors in pixels twice our size (its projector
    # intrinsics are those of a 2048×1536 device); ours is lower even counted that way.
    assert c.stereo_rms < 0.3
    cam_sq = c.stereo_view_rms[:, 0] ** 2 @ c.points_per_view
    proj_sq = c.stereo_view_rms[:, 1] ** 2 @ c.points_per_view
    in_ref_units = math.sqrt((cam_sq + 4 * proj_sq) / (2 * c.points_per_view.sum()))
    assert in_ref_units < 0.5 < ref.stereo_rms
    # Camera intrinsics agree with the reference within their own uncertainty.
    assert c.camera_K[0, 0] == pytest.approx(ref.camera_K[0, 0], rel=3e-3)
    assert c.camera_K[1, 1] == pytest.approx(ref.camera_K[1, 1], rel=3e-3)
    assert np.all(np.abs(c.camera_K[:2, 2] - ref.camera_K[:2, 2]) < 2.5 * c.camera_std[2:])
    # Projector intrinsics are the reference's at half scale (fx ≈ 3954 / 2).
    assert c.projector_K[0, 0] == pytest.approx(ref.projector_K[0, 0] / 2, rel=0.05)
    assert c.view_names == [f"capture_{i}" for i in range(5)]
    assert c.points_per_view.sum() >= 290


@needs_data
def test_real_calibration_triangulates_the_board_to_scale(real_calibration, real_views):
    """Corners triangulated from camera + projector lie 75 mm apart on a plane, in every view."""
    c = real_calibration
    board = parse_board(c.board)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([c.R, c.T.reshape(3, 1)])
    for view in real_views:
        corners = board.find_corners(view.image)
        proj, ok = project_corners(corners, view.correspondence)
        a = cv2.undistortPoints(corners.reshape(-1, 1, 2), c.camera_K, c.camera_dist).reshape(-1, 2)
        b = cv2.undistortPoints(proj.reshape(-1, 1, 2), c.projector_K, c.projector_dist).reshape(-1, 2)
        X = cv2.triangulatePoints(P1, P2, a.T, b.T)
        X = (X[:3] / X[3]).T.reshape(board.rows, board.cols, 3)
        ok = ok.reshape(board.rows, board.cols)
        # Distances between neighbours that both mapped into the projector.
        steps = np.concatenate([np.linalg.norm(np.diff(X, axis=0), axis=2)[ok[1:] & ok[:-1]],
                                np.linalg.norm(np.diff(X, axis=1), axis=2)[ok[:, 1:] & ok[:, :-1]]])
        assert abs(np.mean(steps) - 75.0) < 0.2, view.name    # scale (measured within 0.07 mm)
        assert np.std(steps) < 0.3, view.name                 # shape (measured 0.11-0.12 mm)
        pts = X[ok]
        # Out-of-plane RMS, measured 0.4-0.65 mm: the printed board on its stand is not quite
        # flat; a wrong pose or distortion bends it by millimetres.
        flat = np.linalg.svd(pts - pts.mean(0), compute_uv=False)[2] / math.sqrt(len(pts))
        assert flat < 1.0, view.name


@needs_data
def test_real_calibration_round_trips_and_summarises(real_calibration, tmp_path):
    real_calibration.save(tmp_path / "calib.yml")
    back = Calibration.load(tmp_path / "calib.yml")
    assert np.allclose(back.camera_K, real_calibration.camera_K)
    s = json.loads(json.dumps(real_calibration.summary()))
    assert s["stereo_rms"] == pytest.approx(real_calibration.stereo_rms)
    assert {"camera_rms", "projector_rms", "stereo_rms"} <= s.keys()


def test_capture_dir_errors_are_named(tmp_path):
    with pytest.raises(CalibrationError, match="not a directory"):
        load_view(tmp_path / "missing", "opencv-graycode", (1024, 768))
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"graycode_{i:02d}.png"), np.zeros((8, 8), np.uint8))
    with pytest.raises(CalibrationError,
                       match="3 PNG files, the OpenCV Gray-code layout for a 1024x768 projector has 42"):
        load_view(tmp_path, "opencv-graycode", (1024, 768))
    with pytest.raises(CalibrationError, match="layout 'phase'"):
        load_view(tmp_path, "phase", (1024, 768))
    with pytest.raises(CalibrationError, match="at least 3 capture directories, got 2"):
        calibrate_from_dirs([tmp_path, tmp_path], "opencv-graycode", (1024, 768), "chessboard:9x7:75")


# -- ChArUco --------------------------------------------------------------------------------

CHARUCO = "charuco:10x8:30:22:DICT_5X5_100"
K_CAM = np.array([[900.0, 0, 400.0], [0, 900.0, 300.0], [0, 0, 1]])
K_PROJ = np.array([[800.0, 0, 320.0], [0, 800.0, 330.0], [0, 0, 1]])
R_PC = cv2.Rodrigues(np.array([0.0, 0.15, 0.0]))[0]
T_PC = np.array([-150.0, 0.0, 20.0])


def _charuco_view(board, rvec, tvec, hide_right: float = 0.0) -> tuple[ProcamView, np.ndarray]:
    """A distortion-free camera's view of the printed board in a given pose (board mm → camera
    px is the homography K [r1 r2 t]) and its whole-pixel projector coordinates. Returns the
    view and the true camera pixel of every corner."""
    R = cv2.Rodrigues(np.asarray(rvec, float))[0]
    t = np.asarray(tvec, float)
    H_cam = K_CAM @ np.column_stack([R[:, 0], R[:, 1], t])
    H_proj = K_PROJ @ np.column_stack([(R_PC @ R)[:, 0], (R_PC @ R)[:, 1], R_PC @ t + T_PC])
    px_per_mm = 8.0
    printed = board.image((int(board.squares_x * board.square_mm * px_per_mm),
                           int(board.squares_y * board.square_mm * px_per_mm)))
    # Printed pixel centre i sits at (i + 0.5) / px_per_mm on the board.
    s = 1.0 / px_per_mm
    mm_from_printed = np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1]])
    image = cv2.warpPerspective(cv2.GaussianBlur(printed, (0, 0), 2.0), H_cam @ mm_from_printed, (800, 600),
                                flags=cv2.INTER_LINEAR, borderValue=90)
    if hide_right:
        image[:, int(800 * (1 - hide_right)):] = 90
    yy, xx = np.mgrid[0:600, 0:800].astype(np.float64)
    q = (H_proj @ np.linalg.inv(H_cam)) @ np.stack([xx.ravel(), yy.ravel(), np.ones(xx.size)])
    uv = np.rint((q[:2] / q[2]).T.reshape(600, 800, 2))
    mask = (image > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < 640) & (uv[..., 1] >= 0) & (uv[..., 1] < 480)
    u = np.where(mask, uv[..., 0], np.nan).astype(np.float32)
    v = np.where(mask, uv[..., 1], np.nan).astype(np.float32)
    corr = Correspondence(u, v, mask, mask.astype(np.float32), (640, 480))
    obj = board.object_points().astype(np.float64)
    truth = H_cam @ np.column_stack([obj[:, :2], np.ones(len(obj))]).T
    return ProcamView(image, corr, f"charuco {tvec}"), (truth[:2] / truth[2]).T


CHARUCO_POSES = [((0.3, -0.25, 0.05), (-150, -110, 560)), ((-0.35, 0.2, -0.1), (-140, -120, 600)),
                 ((0.1, 0.4, 0.1), (-120, -110, 540)), ((-0.2, -0.4, 0.0), (-160, -100, 620)),
                 ((0.4, 0.1, -0.2), (-130, -130, 580))]


def test_charuco_corners_are_found_with_their_ids_even_when_part_is_hidden():
    board = parse_board(CHARUCO)
    assert str(board) == CHARUCO and board.n_corners == 63
    for hide in (0.0, 0.35):
        view, truth = _charuco_view(board, *CHARUCO_POSES[0], hide_right=hide)
        corners, ids = board.detect(view.image)
        err = np.linalg.norm(corners - truth[ids], axis=1)
        # ChArUco corners come from cornerSubPix: 0.1 px RMS here; a wrong id would be 30+ px.
        assert np.sqrt(np.mean(err ** 2)) < 0.15 and err.max() < 0.4
        if hide:
            assert 15 <= len(ids) < 63 and np.all(truth[ids, 0] < 800 * (1 - hide))
        else:
            assert len(ids) == 63


def test_charuco_views_calibrate():
    board = parse_board(CHARUCO)
    views = [_charuco_view(board, rv, t, hide_right=0.3 if k == 1 else 0.0)[0]
             for k, (rv, t) in enumerate(CHARUCO_POSES)]
    zero = cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    calib = calibrate_procam(views, CHARUCO, (640, 480), calib_flags=zero)
    assert calib.points_per_view[1] < 63 <= calib.points_per_view.max()
    assert np.allclose(np.diag(calib.camera_K)[:2], 900.0, rtol=3e-3)
    assert np.allclose(np.diag(calib.projector_K)[:2], 800.0, rtol=3e-3)
    assert np.linalg.norm(calib.T) == pytest.approx(np.linalg.norm(T_PC), rel=3e-3)
    assert calib.board == CHARUCO


def test_bad_charuco_string_is_named():
    with pytest.raises(BoardError, match="charuco"):
        parse_board("charuco:10x8:30")
    with pytest.raises(BoardError, match="smaller than the square"):
        parse_board("charuco:10x8:30:35")
    with pytest.raises(BoardError, match="not an OpenCV ArUco dictionary"):
        parse_board("charuco:10x8:30:22:DICT_NOPE")
