"""Projector-camera calibration with a planar board and structured light.

The projector is calibrated as an inverse camera. Each view shows a planar board (chessboard
or ChArUco, `reconstruction.board`) under white light and under a structured-light stack;
the decoded stack tells, for every camera pixel, which projector pixel lights it. Around
each board corner a local homography is fitted from camera pixels to their decoded projector
coordinates and maps the corner into the projector with sub-pixel accuracy (the board is
planar, so camera → projector is a homography up to lens distortion, which is negligible over
a small window). With the corners known in both devices, OpenCV calibrates each device's
intrinsics and then the pair's extrinsics.

Frames and units: camera and projector frames are OpenCV's (x right, y down, z forward);
``X_p = R X_c + T`` in millimetres; pixel i's centre at coordinate i.

References
----------
D. Moreno, G. Taubin, "Simple, Accurate, and Robust Projector-Camera Calibration", 3DIMPVT
2012, 464–471 (local homographies, Sec. 3).
Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000
(what `cv2.calibrateCamera` implements).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from reconstruction.board import Board, parse_board
from reconstruction.decode import Correspondence, decode_capture
from reconstruction.errors import ReconstructionError
from reconstruction.patterns import OpenCVGrayCodeSet, opencv_graycode_layout
from reconstruction.response import ProjectorResponse
from reconstruction.stack import CaptureStack, load_stack
from rig.head import HeadGeometry, PinholeModel

LAYOUTS = ("opencv-graycode", "scanrig")


class CalibrationError(ReconstructionError, ValueError):
    """Calibration input is unusable (board not found, too few views, bad file)."""


@dataclass
class ProcamView:
    """One board pose as both devices see it.

    Attributes
    ----------
    image : (H, W) uint8 or uint16
        The board under full white projector light (corners are found here).
    correspondence : Correspondence
        Decoded projector (u, v) per camera pixel of the same pose.
    name : str
        Where it came from, for error messages and per-view reports.
    """

    image: np.ndarray
    correspondence: Correspondence
    name: str = ""


@dataclass
class Calibration:
    """Intrinsics of camera and projector, their relative pose, and how well they fit.

    Attributes
    ----------
    camera_K, projector_K : (3, 3) float64
        Intrinsic matrices, pixels.
    camera_dist, projector_dist : (5,) float64
        OpenCV distortion (k1, k2, p1, p2, k3).
    camera_size, projector_size : (int, int)
        (width, height) in pixels.
    R : (3, 3) float64
    T : (3,) float64
        Projector from camera: ``X_p = R X_c + T``, millimetres.
    camera_rms, projector_rms : float
        RMS reprojection error (pixels, per point: sqrt(mean ||e||²)) of each device's own
        calibration (`cv2.calibrateCamera`, poses free per device).
    stereo_rms : float
        RMS reprojection error over both devices' points of the final joint model (one board
        pose per view, shared through R, T); what `cv2.stereoCalibrate` returns.
    camera_view_rms, projector_view_rms : (n_views,) float64
        Per-view RMS of the single-device calibrations.
    stereo_view_rms : (n_views, 2) float64
        Per-view RMS of the joint model, columns camera, projector.
    camera_std, projector_std : (4,) float64
        Standard deviations of (fx, fy, cx, cy), pixels, from the single-device calibrations
        (OpenCV's estimate from the Jacobian at the optimum); NaN if unknown.
    view_names : list of str
    points_per_view : (n_views,) int
        Corners used per view in the stereo step.
    board : str
        Board description (``"chessboard:9x7:75"``).
    response : ProjectorResponse, optional
        Projector intensity response, if measured.
    """

    camera_K: np.ndarray
    camera_dist: np.ndarray
    camera_size: tuple[int, int]
    projector_K: np.ndarray
    projector_dist: np.ndarray
    projector_size: tuple[int, int]
    R: np.ndarray
    T: np.ndarray
    camera_rms: float = float("nan")
    projector_rms: float = float("nan")
    stereo_rms: float = float("nan")
    camera_view_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    projector_view_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stereo_view_rms: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    camera_std: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    projector_std: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    view_names: list[str] = field(default_factory=list)
    points_per_view: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    board: str = ""
    response: ProjectorResponse | None = None

    def __post_init__(self) -> None:
        for name, shape in (("camera_K", (3, 3)), ("projector_K", (3, 3)), ("R", (3, 3))):
            a = np.asarray(getattr(self, name), np.float64)
            if a.shape != shape:
                raise CalibrationError(f"Calibration.{name} must be {shape}, got {a.shape}")
            setattr(self, name, a)
        self.T = np.asarray(self.T, np.float64).reshape(-1)
        if self.T.shape != (3,):
            raise CalibrationError(f"Calibration.T must have 3 values, got {self.T.size}")
        for name in ("camera_dist", "projector_dist"):
            d = np.asarray(getattr(self, name), np.float64).reshape(-1)
            if d.size not in (4, 5, 8, 12, 14):
                raise CalibrationError(f"Calibration.{name} must have 4, 5, 8, 12 or 14 OpenCV "
                                       f"coefficients, got {d.size}")
            setattr(self, name, d)
        self.camera_size = (int(self.camera_size[0]), int(self.camera_size[1]))
        self.projector_size = (int(self.projector_size[0]), int(self.projector_size[1]))
        self.camera_view_rms = np.asarray(self.camera_view_rms, np.float64).reshape(-1)
        self.projector_view_rms = np.asarray(self.projector_view_rms, np.float64).reshape(-1)
        self.stereo_view_rms = np.asarray(self.stereo_view_rms, np.float64).reshape(-1, 2)
        self.points_per_view = np.asarray(self.points_per_view, np.int64).reshape(-1)
        self.camera_std = np.asarray(self.camera_std, np.float64).reshape(4)
        self.projector_std = np.asarray(self.projector_std, np.float64).reshape(4)

    # -- models ------------------------------------------------------------------------------

    def to_head_models(self) -> tuple[PinholeModel, PinholeModel, np.ndarray]:
        """The calibration as the rest of scanrig uses it.

        Returns
        -------
        camera, projector : rig.head.PinholeModel
        proj_from_cam : (4, 4) float64
            Homogeneous transform taking camera-frame points (mm) to the projector frame.
        """
        def model(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> PinholeModel:
            if abs(K[0, 1]) > 1e-9 * K[0, 0]:
                raise CalibrationError("intrinsics have skew, which PinholeModel cannot hold")
            d = np.zeros(5)
            n = min(5, dist.size)
            d[:n] = dist[:n]
            if dist.size > 5 and np.any(dist[5:] != 0):
                raise CalibrationError(f"distortion has {dist.size} coefficients; PinholeModel "
                                       "holds only (k1, k2, p1, p2, k3)")
            return PinholeModel(size[0], size[1], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                float(K[1, 2]), tuple(float(x) for x in d))

        proj_from_cam = np.eye(4)
        proj_from_cam[:3, :3], proj_from_cam[:3, 3] = self.R, self.T
        return (model(self.camera_K, self.camera_dist, self.camera_size),
                model(self.projector_K, self.projector_dist, self.projector_size), proj_from_cam)

    def to_head_geometry(self, radius_mm: float = 500.0, centre_height_mm: float = 150.0) -> HeadGeometry:
        """A `rig.head.HeadGeometry` with the calibrated models and mounting; the arm's
        `radius_mm` and `centre_height_mm` are not something calibration measures."""
        camera, projector, proj_from_cam = self.to_head_models()
        return HeadGeometry(camera, projector, proj_from_cam, radius_mm, centre_height_mm)

    @property
    def baseline_mm(self) -> float:
        """Distance between the two centres of projection, mm."""
        return float(np.linalg.norm(self.T))

    def summary(self) -> dict:
        """JSON-ready figures: RMS errors (px), intrinsics, baseline."""
        def intr(K: np.ndarray, std: np.ndarray) -> dict:
            return {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
                    "cy": float(K[1, 2]), "std_fx_fy_cx_cy": [float(x) for x in std]}
        return {
            "views": len(self.view_names),
            "view_names": list(self.view_names),
            "points_per_view": self.points_per_view.tolist(),
            "camera_rms": float(self.camera_rms),
            "projector_rms": float(self.projector_rms),
            "stereo_rms": float(self.stereo_rms),
            "camera_view_rms": self.camera_view_rms.tolist(),
            "projector_view_rms": self.projector_view_rms.tolist(),
            "stereo_view_rms": self.stereo_view_rms.tolist(),
            "camera": {**intr(self.camera_K, self.camera_std), "size": list(self.camera_size),
                       "dist": self.camera_dist.tolist()},
            "projector": {**intr(self.projector_K, self.projector_std), "size": list(self.projector_size),
                          "dist": self.projector_dist.tolist()},
            "T_mm": self.T.tolist(),
            "baseline_mm": self.baseline_mm,
            "board": self.board,
            "gamma": None if self.response is None else self.response.gamma,
        }

    # -- files -------------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write OpenCV FileStorage (YAML for .yml/.yaml, XML for .xml).

        Uses the key names of procam-calibration's ``calibration_result.xml`` (``cam_int``,
        ``cam_dist``, ``proj_int``, ``proj_dist``, ``roration`` [sic], ``translation``,
        ``img_shape`` = camera (rows, cols), ``rms`` = stereo RMS) so its readers load ours;
        also ``rotation`` spelled right, the projector's shape and the fit figures.
        """
        path = Path(path)
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise CalibrationError(f"{path}: cannot open for writing")
        try:
            w, h = self.camera_size
            pw, ph = self.projector_size
            fs.write("img_shape", np.array([[h], [w]], np.float64))
            fs.write("proj_shape", np.array([[ph], [pw]], np.float64))
            fs.write("rms", float(self.stereo_rms))
            fs.write("cam_int", self.camera_K)
            fs.write("cam_dist", self.camera_dist.reshape(1, -1))
            fs.write("proj_int", self.projector_K)
            fs.write("proj_dist", self.projector_dist.reshape(1, -1))
            fs.write("roration", self.R)
            fs.write("rotation", self.R)
            fs.write("translation", self.T.reshape(3, 1))
            fs.write("cam_rms", float(self.camera_rms))
            fs.write("proj_rms", float(self.projector_rms))
            fs.write("stereo_rms", float(self.stereo_rms))
            fs.write("cam_int_std", self.camera_std.reshape(-1, 1))
            fs.write("proj_int_std", self.projector_std.reshape(-1, 1))
            if self.view_names:
                fs.write("cam_view_rms", self.camera_view_rms.reshape(-1, 1))
                fs.write("proj_view_rms", self.projector_view_rms.reshape(-1, 1))
                fs.write("stereo_view_rms", self.stereo_view_rms)
                fs.write("points_per_view", self.points_per_view.reshape(-1, 1).astype(np.int32))
                fs.startWriteStruct("view_names", cv2.FileNode_SEQ)
                for name in self.view_names:
                    fs.write("", name)
                fs.endWriteStruct()
            if self.board:
                fs.write("board", self.board)
            if self.response is not None:
                fs.write("response_levels", self.response.levels.reshape(-1, 1))
                fs.write("response_output", self.response.output.reshape(-1, 1))
                fs.write("response_gamma", float(self.response.gamma))
                fs.write("response_model", self.response.model)
        finally:
            fs.release()

    @classmethod
    def load(cls, path: str | Path, projector_size: tuple[int, int] | None = None) -> "Calibration":
        """Read a file written by `save`, or procam-calibration's ``calibration_result.xml``.

        Parameters
        ----------
        projector_size : (int, int), optional
            (width, height); needed only when the file does not store ``proj_shape``.
        """
        path = Path(path)
        if not path.is_file():
            raise CalibrationError(f"{path}: no such calibration file")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except cv2.error as e:
            raise CalibrationError(f"{path}: not an OpenCV FileStorage file: {e}") from None
        if not fs.isOpened():
            raise CalibrationError(f"{path}: not an OpenCV FileStorage file")
        try:
            def mat(name: str, *alt: str, required: bool = True) -> np.ndarray | None:
                for key in (name, *alt):
                    node = fs.getNode(key)
                    if not node.empty():
                        m = node.mat()
                        if m is None:
                            raise CalibrationError(f"{path}: {key} is not a matrix")
                        return np.asarray(m, np.float64)
                if required:
                    raise CalibrationError(f"{path}: missing {name}")
                return None

            def real(name: str) -> float:
                node = fs.getNode(name)
                return float("nan") if node.empty() else float(node.real())

            shape = mat("img_shape").ravel()
            proj_shape = mat("proj_shape", required=False)
            if proj_shape is not None:
                psize = (int(proj_shape.ravel()[1]), int(proj_shape.ravel()[0]))
            elif projector_size is not None:
                psize = (int(projector_size[0]), int(projector_size[1]))
            else:
                raise CalibrationError(f"{path}: no proj_shape stored; pass projector_size")
            stereo = real("stereo_rms")
            if np.isnan(stereo):
                stereo = real("rms")
            kw: dict = {}
            names_node = fs.getNode("view_names")
            if not names_node.empty():
                kw["view_names"] = [names_node.at(i).string() for i in range(names_node.size())]
                kw["camera_view_rms"] = mat("cam_view_rms")
                kw["projector_view_rms"] = mat("proj_view_rms")
                kw["stereo_view_rms"] = mat("stereo_view_rms")
                kw["points_per_view"] = mat("points_per_view").astype(np.int64)
            for key, name in (("cam_int_std", "camera_std"), ("proj_int_std", "projector_std")):
                std = mat(key, required=False)
                if std is not None:
                    kw[name] = std
            board = fs.getNode("board")
            if not board.empty():
                kw["board"] = board.string()
            levels = mat("response_levels", required=False)
            if levels is not None:
                kw["response"] = ProjectorResponse(levels.ravel(), mat("response_output").ravel(),
                                                   real("response_gamma"),
                                                   fs.getNode("response_model").string() or "lut")
            return cls(camera_K=mat("cam_int"), camera_dist=mat("cam_dist"),
                       camera_size=(int(shape[1]), int(shape[0])),
                       projector_K=mat("proj_int"), projector_dist=mat("proj_dist"),
                       projector_size=psize, R=mat("rotation", "roration"), T=mat("translation"),
                       camera_rms=real("cam_rms"), projector_rms=real("proj_rms"),
                       stereo_rms=stereo, **kw)
        finally:
            fs.release()


# -- the method -------------------------------------------------------------------------------

def project_corners(corners: np.ndarray, corr: Correspondence, half_window: int = 15,
                    min_fraction: float = 0.25, ransac_px: float | None = 1.5
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Map camera corners into the projector through local homographies (Moreno & Taubin 2012).

    Parameters
    ----------
    corners : (N, 2) float
        Camera pixel coordinates of the corners.
    corr : Correspondence
        Decoded projector coordinates per camera pixel.
    half_window : int
        The window is (2·half_window + 1)² camera pixels centred on the corner's nearest pixel.
    min_fraction : float
        A corner whose window has fewer decoded pixels than this fraction is rejected.
    ransac_px : float or None
        RANSAC inlier threshold in projector pixels (a few wrongly decoded pixels at stripe
        edges would otherwise pull the fit); None for plain least squares on all pixels.

    Returns
    -------
    proj : (N, 2) float32
        Projector pixel coordinates of the corners, NaN where rejected.
    ok : (N,) bool
    """
    corners = np.asarray(corners, np.float64).reshape(-1, 2)
    h, w = corr.shape
    d = np.arange(-half_window, half_window + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    cx = np.rint(corners[:, 0]).astype(int)[:, None] + dx.ravel()[None, :]
    cy = np.rint(corners[:, 1]).astype(int)[:, None] + dy.ravel()[None, :]
    inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    cxc, cyc = np.clip(cx, 0, w - 1), np.clip(cy, 0, h - 1)
    valid = inside & corr.mask[cyc, cxc]
    u, v = corr.u[cyc, cxc], corr.v[cyc, cxc]
    need = max(8, int(np.ceil(min_fraction * d.size ** 2)))
    proj = np.full((len(corners), 2), np.nan, np.float32)
    ok = np.zeros(len(corners), bool)
    # One small least-squares problem per corner: a loop over the corners, not the pixels.
    for i in np.flatnonzero(valid.sum(axis=1) >= need):
        m = valid[i]
        # Coordinates relative to the corner keep the fit well conditioned.
        src = np.stack([cx[i, m] - corners[i, 0], cy[i, m] - corners[i, 1]], 1).astype(np.float32)
        dst = np.stack([u[i, m], v[i, m]], 1).astype(np.float32)
        if ransac_px is None:
            H, _ = cv2.findHomography(src, dst, 0)
        else:
            H, inl = cv2.findHomography(src, dst, cv2.RANSAC, ransac_px, maxIters=500, confidence=0.999)
            if H is not None and int(inl.sum()) < need:
                continue
        if H is None or abs(H[2, 2]) < 1e-12:
            continue
        proj[i] = H[:2, 2] / H[2, 2]
        ok[i] = True
    return proj, ok


def calibrate_procam(views: Sequence[ProcamView], board: Board | str,
                     projector_size: tuple[int, int], *, half_window: int = 15,
                     min_fraction: float = 0.25, ransac_px: float | None = 1.5,
                     refine_intrinsics: bool = True, calib_flags: int = cv2.CALIB_FIX_K3) -> Calibration:
    """Calibrate camera, projector and their relative pose (Moreno & Taubin 2012).

    1. Board corners in each view's white image (`Chessboard.detect`, `CharucoBoard.detect`).
    2. Each corner mapped into the projector by a local homography (`project_corners`).
    3. `cv2.calibrateCamera` for the camera (all corners) and for the projector (the corners
       that mapped), separately.
    4. `cv2.stereoCalibrate` on the corners both devices have, starting from those
       intrinsics; with `refine_intrinsics` it refines intrinsics and pose jointly (the
       maximum-likelihood estimate, one board pose per view for both devices), otherwise it
       keeps them fixed and fits R, T only.

    Parameters
    ----------
    views : sequence of ProcamView
        At least 3 board poses.
    board : Chessboard, CharucoBoard or str
        The board, or its description (``"chessboard:9x7:75"``, see `parse_board`).
    projector_size : (int, int)
        Projector (width, height).
    half_window, min_fraction, ransac_px
        See `project_corners`.
    refine_intrinsics : bool
        Refine intrinsics in the stereo step (True) or keep them fixed (False).
    calib_flags : int
        `cv2.CALIB_*` flags for both devices. The default fixes k3 at 0: on narrow-angle
        optics k3 is not observable from a few board poses (procam-chessboard: the same RMS
        to 1e-4 px with k3 free, which then wanders to ±50), so freeing it only adds noise.

    Returns
    -------
    Calibration
    """
    if isinstance(board, str):
        board = parse_board(board)
    if len(views) < 3:
        raise CalibrationError(f"need at least 3 board poses, got {len(views)}")
    pw, ph = int(projector_size[0]), int(projector_size[1])
    obj = board.object_points()
    cam_size = None
    cam_pts, cam_obj, st_obj, st_cam, st_proj, names = [], [], [], [], [], []
    for k, view in enumerate(views):
        name = view.name or f"view {k}"
        img = np.asarray(view.image)
        if img.shape[:2] != view.correspondence.shape:
            raise CalibrationError(f"{name}: image {img.shape[:2]} and correspondence "
                                   f"{view.correspondence.shape} differ in size")
        if tuple(view.correspondence.proj_size) != (pw, ph):
            raise CalibrationError(f"{name}: correspondence is for a {view.correspondence.proj_size} "
                                   f"projector, calibrating a {(pw, ph)} one")
        size = (img.shape[1], img.shape[0])
        if cam_size is None:
            cam_size = size
        elif size != cam_size:
            raise CalibrationError(f"{name}: camera image is {size}, earlier views {cam_size}")
        found = board.detect(img)
        if found is None:
            raise CalibrationError(f"{name}: {board} not found in the white image")
        corners, ids = found
        view_obj = obj[ids]
        proj, ok = project_corners(corners, view.correspondence, half_window, min_fraction, ransac_px)
        if ok.sum() < 6:
            raise CalibrationError(f"{name}: only {int(ok.sum())} of {len(corners)} corners lie on "
                                   "decoded pixels; is the board lit by the projector?")
        cam_obj.append(view_obj)
        cam_pts.append(corners)
        st_obj.append(view_obj[ok])
        st_cam.append(corners[ok])
        st_proj.append(proj[ok])
        names.append(name)

    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    cam_rms, Kc, dc, _, _, cam_std, _, cam_view = cv2.calibrateCameraExtended(
        cam_obj, cam_pts, cam_size, None, None, flags=calib_flags, criteria=crit)
    proj_rms, Kp, dp, _, _, proj_std, _, proj_view = cv2.calibrateCameraExtended(
        st_obj, st_proj, (pw, ph), None, None, flags=calib_flags, criteria=crit)
    flags = calib_flags | (cv2.CALIB_USE_INTRINSIC_GUESS if refine_intrinsics else cv2.CALIB_FIX_INTRINSIC)
    st = cv2.stereoCalibrateExtended(st_obj, st_cam, st_proj, Kc.copy(), dc.copy(), Kp.copy(),
                                     dp.copy(), cam_size, None, None, flags=flags, criteria=crit)
    stereo_rms, Kc2, dc2, Kp2, dp2, R, T = st[:7]
    stereo_view = st[-1]
    return Calibration(camera_K=Kc2, camera_dist=dc2, camera_size=cam_size, projector_K=Kp2,
                       projector_dist=dp2, projector_size=(pw, ph), R=R, T=T,
                       camera_rms=float(cam_rms), projector_rms=float(proj_rms),
                       stereo_rms=float(stereo_rms), camera_view_rms=cam_view.ravel(),
                       projector_view_rms=proj_view.ravel(), stereo_view_rms=stereo_view,
                       camera_std=cam_std.ravel()[:4], projector_std=proj_std.ravel()[:4],
                       view_names=names, points_per_view=np.array([len(o) for o in st_obj]),
                       board=str(board))


# -- from capture directories -------------------------------------------------------------------

def _read_frames(files: Sequence[Path]) -> np.ndarray:
    """(M, H, W) stack of grey frames; PNG decoding releases the GIL, so threads help."""
    def read(p: Path) -> np.ndarray:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise CalibrationError(f"{p}: missing or unreadable image")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return img
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        frames = list(pool.map(read, files))
    for p, f in zip(files, frames):
        if f.shape != frames[0].shape or f.dtype != frames[0].dtype:
            raise CalibrationError(f"{p}: {f.shape} {f.dtype} differs from {files[0].name}'s "
                                   f"{frames[0].shape} {frames[0].dtype}")
    return np.stack(frames)


def load_view(directory: str | Path, layout: str, projector_size: tuple[int, int]) -> ProcamView:
    """Read and decode one capture directory.

    A directory with ``stack.json`` (`reconstruction.stack.save_stack`) is read as such and
    must match `layout` and `projector_size`; it is decoded by `decode_capture` (sub-pixel
    for the scanrig set, whole pixels for OpenCV's Gray code; thresholds scaled to the bit
    depth). Otherwise, for ``"opencv-graycode"``, every PNG
    in it, sorted by name, is taken as the frames of `opencv_graycode_layout` (pattern/inverse
    pairs, column bits then row bits, white, black), as procam-calibration writes them
    (``graycode_00.png`` …).
    """
    directory = Path(directory)
    if layout not in LAYOUTS:
        raise CalibrationError(f"layout {layout!r}: expected one of {', '.join(LAYOUTS)}")
    if not directory.is_dir():
        raise CalibrationError(f"{directory}: not a directory")
    pw, ph = int(projector_size[0]), int(projector_size[1])
    if (directory / "stack.json").is_file():
        stack = load_stack(directory)
        pat = stack.patterns
        if stack.layout_name != layout:
            raise CalibrationError(f"{directory}: stack is {stack.layout_name}, asked for {layout}")
        if (pat.width, pat.height) != (pw, ph):
            raise CalibrationError(f"{directory}: stack is for a {pat.width}x{pat.height} projector, "
                                   f"asked for {pw}x{ph}")
    else:
        if layout != "opencv-graycode":
            raise CalibrationError(f"{directory}: no stack.json; only opencv-graycode captures can be "
                                   "read as a bare sequence of PNG files")
        pat = OpenCVGrayCodeSet(width=pw, height=ph)
        files = sorted(directory.glob("*.png"))
        expected = opencv_graycode_layout(pw, ph).n_frames
        if len(files) != expected:
            raise CalibrationError(f"{directory}: {len(files)} PNG files, the OpenCV Gray-code layout "
                                   f"for a {pw}x{ph} projector has {expected}")
        stack = CaptureStack(_read_frames(files), pat)
    # A copy, so the view does not keep the whole stack alive.
    white = stack.frames[pat.layout().white].copy()
    return ProcamView(white, decode_capture(stack), directory.name)


def calibrate_from_dirs(dirs: Sequence[str | Path], layout: str = "opencv-graycode",
                        projector_size: tuple[int, int] = (1024, 768),
                        board: Board | str = "chessboard:9x7:75", **kwargs) -> Calibration:
    """`calibrate_procam` on capture directories (one board pose each, see `load_view`).

    Extra keyword arguments go to `calibrate_procam`.
    """
    if len(dirs) < 3:
        raise CalibrationError(f"need at least 3 capture directories, got {len(dirs)}")
    views = [load_view(d, layout, projector_size) for d in dirs]
    return calibrate_procam(views, board, projector_size, **kwargs)
