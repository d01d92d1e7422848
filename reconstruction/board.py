"""Calibration boards: their description strings, their corners in the board frame, and finding
those corners in a camera image.

Board frame: origin at the first inner corner OpenCV reports, x along a row of inner corners,
y down the columns, z = 0 on the board surface; millimetres.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from reconstruction.errors import ReconstructionError


class BoardError(ReconstructionError, ValueError):
    """A board description is malformed, or an image cannot be searched for the board."""


_CHESSBOARD = re.compile(r"^chessboard:(\d+)x(\d+):(\d+(?:\.\d+)?)$")


@dataclass(frozen=True)
class Chessboard:
    """A chessboard seen through its inner corners.

    Attributes
    ----------
    cols, rows : int
        Inner corners per row and per column (a board of 10 × 8 squares has 9 × 7).
    square_mm : float
        Side of one square, millimetres.
    """

    cols: int
    rows: int
    square_mm: float

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2:
            raise BoardError(f"chessboard needs at least 2x2 inner corners, got {self.cols}x{self.rows}")
        if not self.square_mm > 0:
            raise BoardError(f"chessboard square size must be > 0 mm, got {self.square_mm}")

    @staticmethod
    def parse(text: str) -> "Chessboard":
        """Parse ``"chessboard:COLSxROWS:SQUARE_MM"``, e.g. ``"chessboard:9x7:75"``.

        COLS and ROWS count inner corners; SQUARE_MM is the side of a square in millimetres.
        """
        m = _CHESSBOARD.match(text.strip().lower())
        if m is None:
            raise BoardError(f"board {text!r}: expected 'chessboard:COLSxROWS:SQUARE_MM' "
                             "(inner corners, square side in mm), e.g. 'chessboard:9x7:75'")
        return Chessboard(int(m.group(1)), int(m.group(2)), float(m.group(3)))

    def __str__(self) -> str:
        return f"chessboard:{self.cols}x{self.rows}:{self.square_mm:g}"

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(cols, rows) as OpenCV's ``patternSize``."""
        return self.cols, self.rows

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    def object_points(self) -> np.ndarray:
        """(cols·rows, 3) float32 corner positions in the board frame, mm, in OpenCV's order
        (row by row, `cols` corners per row)."""
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        pts = np.zeros((self.n_corners, 3), np.float32)
        pts[:, :2] = grid * self.square_mm
        return pts

    def find_corners(self, image: np.ndarray) -> np.ndarray | None:
        """Sub-pixel inner corners of the board in a camera image.

        The quad-based detector (`cv2.findChessboardCorners`) finds the board fast; the
        corners are then located by the sector-based detector (`cv2.findChessboardCornersSB`
        with ``CALIB_CB_ACCURACY``, Duda & Frese 2018) on a crop around it. On rendered boards
        with exact ground truth the latter is 2–4× more accurate than `cv2.cornerSubPix`
        (0.02–0.04 px against 0.06–0.10 px RMS) and running it on the crop only keeps it fast.
        Image normalisation is left off: it costs the sector detector most of its accuracy.

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 or uint16 ndarray
            The board under uniform light (the white frame of a structured-light capture).

        Returns
        -------
        (cols·rows, 2) float32 ndarray or None
            Pixel coordinates (OpenCV convention: pixel i's centre at i) in `object_points`
            order (up to the board's 180° symmetry), or None if the whole board was not found.
        """
        img = np.asarray(image)
        if img.ndim == 3 and img.shape[2] in (3, 4):
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if img.ndim != 2:
            raise BoardError(f"board image must be (H, W) or (H, W, 3), got shape {img.shape}")
        if img.dtype != np.uint8:
            if img.dtype not in (np.uint16, np.float32, np.float64):
                raise BoardError(f"board image dtype {img.dtype} not supported")
            img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        sb_flags = cv2.CALIB_CB_ACCURACY
        found, rough = cv2.findChessboardCorners(
            img, self.pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            found, corners = cv2.findChessboardCornersSB(img, self.pattern_size,
                                                         flags=sb_flags | cv2.CALIB_CB_EXHAUSTIVE)
            return corners.reshape(-1, 2).astype(np.float32) if found else None
        rough = rough.reshape(-1, 2)
        grid = rough.reshape(self.rows, self.cols, 2)
        spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                      np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
        # The crop keeps the outer squares whole: a square and a half beyond the outer corners.
        margin = int(np.ceil(1.5 * np.linalg.norm(np.diff(grid, axis=1), axis=2).max()))
        x0, y0 = np.maximum(np.floor(rough.min(axis=0)).astype(int) - margin, 0)
        x1, y1 = np.ceil(rough.max(axis=0)).astype(int) + margin + 1
        crop = img[y0:y1, x0:x1]
        for flags in (sb_flags, sb_flags | cv2.CALIB_CB_EXHAUSTIVE):
            found, corners = cv2.findChessboardCornersSB(crop, self.pattern_size, flags=flags)
            if found:
                return (corners.reshape(-1, 2) + np.array([x0, y0], np.float32)).astype(np.float32)
        # The sector detector can refuse boards the quad detector takes (strong blur, glare):
        # fall back on cornerSubPix, its window a quarter of the corner spacing.
        half = int(np.clip(round(spacing / 8.0), 2, 10))
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
        corners = cv2.cornerSubPix(img, rough.reshape(-1, 1, 2).copy(), (half, half), (-1, -1), crit)
        return corners.reshape(-1, 2).astype(np.float32)


def parse_board(text: str) -> Chessboard:
    """Board from its description string; see `Chessboard.parse`."""
    return Chessboard.parse(text)
