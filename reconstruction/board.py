"""Calibration boards: their description strings, their corners in the board frame, and finding
those corners in a camera image.

Two kinds, both with ``object_points()`` and ``detect(image) -> (corners, ids) | None``:

- `Chessboard` (``"chessboard:9x7:75"``): the whole board must be seen; board frame origin at
  the first inner corner OpenCV reports.
- `CharucoBoard` (``"charuco:10x8:30:22:DICT_5X5_100"``): ArUco markers in the white squares
  identify each corner, so part of the board may be hidden or outside the image; board frame
  origin at the board's outer corner (OpenCV's ``CharucoBoard`` convention).

x along a row of corners, y down the columns, z = 0 on the board surface; millimetres.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from reconstruction.errors import ReconstructionError


class BoardError(ReconstructionError, ValueError):
    """A board description is malformed, or an image cannot be searched for the board."""


_NUM = r"(\d+(?:\.\d+)?)"
_CHESSBOARD = re.compile(rf"^chessboard:(\d+)x(\d+):{_NUM}$")
_CHARUCO = re.compile(rf"^charuco:(\d+)x(\d+):{_NUM}:{_NUM}(?::(dict_\w+))?$")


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

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """`find_corners` with the corner indices: ((N, 2) float32, (N,) int64) or None."""
        corners = self.find_corners(image)
        return None if corners is None else (corners, np.arange(self.n_corners))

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
        img = _grey8(image)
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


@dataclass(frozen=True)
class CharucoBoard:
    """A ChArUco board: a chessboard with ArUco markers in its white squares.

    Attributes
    ----------
    squares_x, squares_y : int
        Squares per row and per column (OpenCV's ``CharucoBoard`` size; inner corners are
        one fewer each way).
    square_mm, marker_mm : float
        Side of a square and of a marker, millimetres.
    dictionary : str
        OpenCV predefined ArUco dictionary name, e.g. ``"DICT_5X5_100"``.
    """

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise BoardError(f"charuco board needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not 0 < self.marker_mm < self.square_mm:
            raise BoardError(f"charuco marker side {self.marker_mm} mm must be > 0 and smaller than the "
                             f"square side {self.square_mm} mm")
        name = self.dictionary.upper()
        if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
            raise BoardError(f"charuco dictionary {self.dictionary!r} is not an OpenCV ArUco dictionary "
                             "(e.g. DICT_5X5_100)")
        object.__setattr__(self, "dictionary", name)

    @staticmethod
    def parse(text: str) -> "CharucoBoard":
        """Parse ``"charuco:SXxSY:SQUARE_MM:MARKER_MM[:DICT]"``, e.g.
        ``"charuco:10x8:30:22:DICT_5X5_100"``; SX and SY count squares."""
        m = _CHARUCO.match(text.strip().lower())
        if m is None:
            raise BoardError(f"board {text!r}: expected 'charuco:SXxSY:SQUARE_MM:MARKER_MM[:DICT]' "
                             "(squares, sides in mm, ArUco dictionary), e.g. 'charuco:10x8:30:22:DICT_5X5_100'")
        return CharucoBoard(int(m.group(1)), int(m.group(2)), float(m.group(3)), float(m.group(4)),
                            (m.group(5) or "DICT_5X5_100").upper())

    def __str__(self) -> str:
        return (f"charuco:{self.squares_x}x{self.squares_y}:{self.square_mm:g}:{self.marker_mm:g}:"
                f"{self.dictionary}")

    def _opencv(self) -> "cv2.aruco.CharucoBoard":
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm, self.marker_mm, d)

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) float32 inner-corner positions, mm, indexed by ChArUco corner id."""
        return np.asarray(self._opencv().getChessboardCorners(), np.float32).reshape(-1, 3)

    def image(self, size_px: tuple[int, int], margin_px: int = 0) -> np.ndarray:
        """The printable board as a uint8 image of (width, height) `size_px`."""
        return self._opencv().generateImage(tuple(size_px), marginSize=margin_px)

    def detect(self, image: np.ndarray, min_corners: int = 6) -> tuple[np.ndarray, np.ndarray] | None:
        """Inner corners identified by the markers around them (`cv2.aruco.CharucoDetector`).

        Returns
        -------
        ((N, 2) float32 pixel coordinates, (N,) int64 corner ids) or None if fewer than
        `min_corners` were found.
        """
        corners, ids, _, _ = cv2.aruco.CharucoDetector(self._opencv()).detectBoard(_grey8(image))
        if ids is None or len(ids) < min_corners:
            return None
        return corners.reshape(-1, 2).astype(np.float32), ids.ravel().astype(np.int64)


Board = Chessboard | CharucoBoard


def _grey8(image: np.ndarray) -> np.ndarray:
    """A board image as 8-bit grey, for the OpenCV detectors."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise BoardError(f"board image must be (H, W) or (H, W, 3), got shape {img.shape}")
    if img.dtype != np.uint8:
        if img.dtype not in (np.uint16, np.float32, np.float64):
            raise BoardError(f"board image dtype {img.dtype} not supported")
        img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def parse_board(text: str) -> Board:
    """Board from its description string: ``chessboard:...`` (`Chessboard.parse`) or
    ``charuco:...`` (`CharucoBoard.parse`)."""
    if text.strip().lower().startswith("charuco:"):
        return CharucoBoard.parse(text)
    return Chessboard.parse(text)
