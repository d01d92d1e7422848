"""Projector-camera calibration benchmark.

Real data: the five procam-chessboard captures (1280×1024 camera, 1024×768 projector, OpenCV
Gray code, 9×7 corners of 75 mm). Peer: ``calibration_result.xml`` beside them, made by the
procam-calibration scripts (Moreno–Taubin local homographies, cornerSubPix corners,
calibrateCamera per device, stereoCalibrate with intrinsics fixed), stereo RMS 0.857 px.
Its projector intrinsics are those of a 2048×1536 device (fx 3954 where ours is 1894; our
corners scaled ×2 refit with its intrinsics land on its R, T), so its RMS counts projector
residuals at twice our pixel size. Figures are given both ways: ``*_reference_units`` scales
our projector residuals ×2 like theirs; ``peer_model_*`` refits the peer's intrinsics
(projector halved to 1024×768 pixels) on our corners.

Simulator: a 9×7 board of 25 mm squares rendered in 8 poses in front of the full-resolution
default head (camera 1920×1080, projector 1280×800) with lens distortion on both; errors of
the recovered models against the truth.

Prints one JSON object per line. Run: ``.venv/bin/python bench/bench_calibration.py [--no-sim]``.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from reconstruction.board import Chessboard  # noqa: E402
from reconstruction.calibration import Calibration, calibrate_procam, load_view, project_corners  # noqa: E402
from rig.head import HeadGeometry  # noqa: E402
from report import emit  # noqa: E402  (bench/ is on sys.path when run as a script)

DATA = Path("/work/shared/data/procam-chessboard")
PEER = "procam-calibration (calibration_result.xml)"


def _in_reference_units(c: Calibration) -> float:
    cam_sq = c.stereo_view_rms[:, 0] ** 2 @ c.points_per_view
    proj_sq = c.stereo_view_rms[:, 1] ** 2 @ c.points_per_view
    return math.sqrt((cam_sq + 4.0 * proj_sq) / (2.0 * c.points_per_view.sum()))


def real_data() -> None:
    ref = Calibration.load(DATA / "calibration_result.xml", projector_size=(1024, 768))
    board = Chessboard.parse("chessboard:9x7:75")
    t0 = time.perf_counter()
    views = [load_view(DATA / f"capture_{i}", "opencv-graycode", (1024, 768)) for i in range(5)]
    t1 = time.perf_counter()
    joint = calibrate_procam(views, board, (1024, 768))
    t2 = time.perf_counter()
    fixed = calibrate_procam(views, board, (1024, 768), refine_intrinsics=False)
    emit("load_and_decode_5_captures", round(t1 - t0, 2), "s")
    emit("calibrate_procam", round(t2 - t1, 2), "s")
    emit("stereo_rms_reference_units", round(_in_reference_units(joint), 4), "px", PEER, 0.8566,
         "joint refinement; projector residuals x2 as in the peer's file")
    emit("stereo_rms_fixed_intrinsics_reference_units", round(_in_reference_units(fixed), 4), "px", PEER,
         0.8566, "intrinsics fixed as the peer does; projector residuals x2")
    # The peer's model refit on our corners: its intrinsics fixed, R, T and poses free.
    obj, cam_pts, proj_pts = [], [], []
    for v in views:
        corners = board.find_corners(v.image)
        proj, ok = project_corners(corners, v.correspondence)
        obj.append(board.object_points()[ok])
        cam_pts.append(corners[ok])
        proj_pts.append(proj[ok])
    Kp = ref.projector_K.copy()
    Kp[:2] /= 2.0
    peer_rms = cv2.stereoCalibrate(obj, cam_pts, proj_pts, ref.camera_K, ref.camera_dist, Kp,
                                   ref.projector_dist, (1280, 1024), flags=cv2.CALIB_FIX_INTRINSIC)[0]
    emit("stereo_rms", round(joint.stereo_rms, 4), "px", "peer model refit on our corners", round(peer_rms, 4),
         "1024x768 projector pixels; peer intrinsics fixed (projector halved), R, T refit")
    emit("stereo_rms_fixed_intrinsics", round(fixed.stereo_rms, 4), "px", "peer model refit on our corners",
         round(peer_rms, 4))
    # What the local homographies buy: the decoded projector pixel under each corner, taken as is.
    nearest = []
    for v, corners in zip(views, cam_pts):
        xi, yi = np.rint(corners[:, 0]).astype(int), np.rint(corners[:, 1]).astype(int)
        nearest.append(np.stack([v.correspondence.u[yi, xi], v.correspondence.v[yi, xi]], 1))
    keep = [np.all(np.isfinite(n), axis=1) for n in nearest]
    naive_rms = cv2.calibrateCamera([o[k] for o, k in zip(obj, keep)],
                                    [n[k].astype(np.float32) for n, k in zip(nearest, keep)],
                                    (1024, 768), None, None, flags=cv2.CALIB_FIX_K3)[0]
    emit("projector_rms", round(joint.projector_rms, 4), "px", "nearest decoded pixel per corner",
         round(naive_rms, 4), f"naive: {sum(int(k.sum()) for k in keep)} corners on a decoded pixel, "
         f"ours {int(joint.points_per_view.sum())}")
    emit("camera_rms", round(joint.camera_rms, 4), "px")
    for name, i, j in (("fx", 0, 0), ("fy", 1, 1), ("cx", 0, 2), ("cy", 1, 2)):
        emit(f"camera_{name}", round(float(joint.camera_K[i, j]), 2), "px", PEER,
             round(float(ref.camera_K[i, j]), 2),
             f"our 1-sigma {joint.camera_std[['fx', 'fy', 'cx', 'cy'].index(name)]:.1f} px")
    emit("projector_fx", round(float(joint.projector_K[0, 0]), 2), "px", PEER + " / 2",
         round(float(ref.projector_K[0, 0]) / 2, 2))
    emit("baseline", round(joint.baseline_mm, 2), "mm", PEER, round(ref.baseline_mm, 2),
         "the peer's translation belongs to its differently scaled projector model")


def simulator() -> None:
    from sim_chessboard import POSES, pose, simulated_frames, view_from_frames

    base = HeadGeometry.default()
    head = HeadGeometry(dataclasses.replace(base.camera, dist=(-0.08, 0.05, 0.0005, -0.0003, 0.0)),
                        dataclasses.replace(base.projector, dist=(0.03, -0.04, 0.0, 0.0, 0.0)),
                        base.proj_from_cam, base.radius_mm, base.centre_height_mm)
    board = Chessboard(9, 7, 25.0)
    rng = np.random.default_rng(11)
    t0 = time.perf_counter()
    views = [view_from_frames(simulated_frames(head, board, pose(rv, c, board), rng), head, f"pose {k}")
             for k, (rv, c) in enumerate(POSES)]
    t1 = time.perf_counter()
    calib = calibrate_procam(views, board, head.projector.size)
    emit("sim_render_8_views_1920x1080", round(t1 - t0, 2), "s")
    cam, proj, _ = calib.to_head_models()
    for dev, est, true in (("camera", cam, head.camera), ("projector", proj, head.projector)):
        focal = max(abs(est.fx / true.fx - 1), abs(est.fy / true.fy - 1))
        emit(f"sim_{dev}_focal_error", round(100 * focal, 4), "%",
             note="against the rendered truth")
        emit(f"sim_{dev}_principal_point_error", round(math.hypot(est.cx - true.cx, est.cy - true.cy), 3), "px",
             note="against the rendered truth")
    true_T = head.proj_from_cam[:3, 3]
    emit("sim_baseline_error", round(100 * abs(calib.baseline_mm / np.linalg.norm(true_T) - 1), 4), "%",
         note="against the rendered truth")
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(calib.R @ head.proj_from_cam[:3, :3].T)[0]))
    emit("sim_rotation_error", round(float(angle), 4), "deg", note="against the rendered truth")
    emit("sim_stereo_rms", round(calib.stereo_rms, 4), "px")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-sim", action="store_true", help="skip the simulator figures")
    args = ap.parse_args()
    real_data()
    if not args.no_sim:
        simulator()


if __name__ == "__main__":
    main()
