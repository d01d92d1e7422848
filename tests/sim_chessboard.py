"""Chessboard calibration views rendered by the simulator, with their ground truth.

A chessboard is a flat mesh of squares, each with its own four vertices so that its albedo
is constant up to its edges (shared vertices would blend neighbouring squares). It is placed
in front of the camera at a given pose; the renderer casts the view, projects OpenCV's
Gray-code patterns and white/black, and the stack is decoded as a real capture would be.
Shared by tests/test_calibration_sim.py and bench/bench_calibration.py.
"""
from __future__ import annotations

import cv2
import numpy as np

from reconstruction.board import Chessboard
from reconstruction.calibration import ProcamView
from reconstruction.decode import decode_opencv_graycode
from reconstruction.patterns import generate_opencv_graycode
from rig.head import HeadGeometry
from sim.render import RenderSettings, cast_view, render
from sim.scene import Scene

#: Albedo of the printed black squares and of the paper.
BLACK, WHITE = 0.08, 0.85
#: The head looks down at this elevation; boards are posed relative to the camera.
ELEVATION_DEG = 30.0


def board_mesh(board: Chessboard) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The board in its own frame (mm, z = 0): the checks plus one white square of paper
    around them. Returns vertices (V, 3), faces (F, 3) int32, per-vertex albedo (V,)."""
    i, j = np.meshgrid(np.arange(-2, board.cols + 1), np.arange(-2, board.rows + 1))
    i, j = i.ravel(), j.ravel()
    quad = np.array([[0, 0], [1, 0], [1, 1], [0, 1]])
    xy = (np.stack([i, j], 1)[:, None, :] + quad[None]) * board.square_mm
    verts = np.concatenate([xy.reshape(-1, 2), np.zeros((xy.shape[0] * 4, 1))], axis=1)
    black = ((i + j) % 2 == 0) & (i >= -1) & (i < board.cols) & (j >= -1) & (j < board.rows)
    albedo = np.repeat(np.where(black, BLACK, WHITE), 4)
    b = np.arange(len(i)) * 4
    faces = np.concatenate([np.stack([b, b + 1, b + 2], 1), np.stack([b, b + 2, b + 3], 1)])
    return verts, faces.astype(np.int32), albedo


def pose(rvec: tuple[float, float, float], centre_mm: tuple[float, float, float],
         board: Chessboard) -> np.ndarray:
    """4×4 camera-from-board transform of a board rotated by `rvec` (Rodrigues, rad) whose
    centre sits at `centre_mm` in the camera frame."""
    R = cv2.Rodrigues(np.asarray(rvec, float))[0]
    half = np.array([board.cols - 1, board.rows - 1, 0.0]) * board.square_mm / 2
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(centre_mm, float) - R @ half
    return T


def simulated_frames(head: HeadGeometry, board: Chessboard, cam_from_board: np.ndarray,
                     rng: np.random.Generator, settings: RenderSettings = RenderSettings(),
                     supersample: int = 2) -> np.ndarray:
    """The camera frames of one board pose under OpenCV's Gray-code patterns, white, black
    (`reconstruction.patterns.opencv_graycode_layout`), (M, H, W) uint8.

    The renderer samples one ray per pixel, which turns square edges into stair steps that
    bias corner detection. The white frame is therefore rendered by a camera with
    `supersample`² times the pixels and area-averaged down: what a real sensor's pixels do,
    and exactly the camera `head.camera` (`PinholeModel.scaled` keeps the pixel-centre
    convention). The pattern frames are decoded per pixel, so one ray per pixel serves them.
    """
    verts, faces, albedo = board_mesh(board)
    world_from_board = head.world_from_camera(0.0, ELEVATION_DEG) @ cam_from_board
    verts_w = verts @ world_from_board[:3, :3].T + world_from_board[:3, 3]
    scene = Scene(verts_w, faces, albedo, table_radius_mm=None)
    patterns, _ = generate_opencv_graycode(*head.projector.size)
    view = cast_view(scene, head, 0.0, ELEVATION_DEG)
    frames = np.stack([render(view, p, settings, rng) for p in patterns])
    if supersample > 1:
        fine = HeadGeometry(head.camera.scaled(supersample), head.projector, head.proj_from_cam,
                            head.radius_mm, head.centre_height_mm)
        white = render(cast_view(scene, fine, 0.0, ELEVATION_DEG), patterns[-2], settings, rng)
        w, h = head.camera.size
        frames[-2] = cv2.resize(white, (w, h), interpolation=cv2.INTER_AREA)
    return frames


def view_from_frames(frames: np.ndarray, head: HeadGeometry, name: str = "") -> ProcamView:
    """Decode simulated frames as a capture would be."""
    corr = decode_opencv_graycode(frames, *head.projector.size)
    return ProcamView(frames[-2], corr, name)


#: Board poses (Rodrigues rotation, centre in the camera frame in mm) that keep a 9×7 board
#: of 25 mm squares inside both views of the default head, tilted up to ~30° about varied axes.
POSES = [((0.35, -0.30, 0.05), (-20, -10, 480)), ((-0.40, 0.25, -0.10), (10, 5, 520)),
         ((0.10, 0.45, 0.15), (30, -5, 470)), ((-0.15, -0.50, 0.0), (-10, 10, 540)),
         ((0.50, 0.10, -0.20), (20, 10, 500)), ((-0.30, -0.10, 0.30), (-30, 0, 560)),
         ((0.20, -0.20, -0.35), (40, 10, 450)), ((0.0, 0.35, 0.0), (0, -10, 510))]
