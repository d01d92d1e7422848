"""Camera-projector triangulation: camera pixel rays against decoded projector (u, v).

Model. A camera pixel is where the image was sampled, so its ray is exact; the decoded
projector coordinates (u, v) carry the error. For each pixel the 3D point is therefore sought
on the camera ray. As the depth along the ray varies, the point's projection into the
projector sweeps the epipolar line of that ray. The point that best explains both decoded
projector coordinates (least squares in projector pixels, i.e. the maximum-likelihood point
under isotropic Gaussian error in (u, v)) is the one whose projection is the foot of the
perpendicular from (u, v) to that line; its distance to the line is the reprojection error.
Both steps are closed form and batched over pixels:

1. undistort camera pixels and projector (u, v) (``cv2.undistortPoints``, iterated to
   convergence) to normalised coordinates;
2. epipolar line of each ray in projector pixels, ``l = K_p^-T (t x R d)`` for a camera ray
   direction d and ``proj_from_cam = [R | t]``;
3. project (u, v) onto l, then intersect the ray with the two projector planes through that
   foot point (two linear equations in the depth, solved in least squares: the 4x3 DLT system
   restricted to the ray).

Normals are estimated with open3d (PCA of the k nearest neighbours) and turned to face the
camera.

References
----------
R. Hartley, A. Zisserman, Multiple View Geometry, 2nd ed., sections 9.1 (epipolar geometry)
and 12.2-12.5 (linear and optimal triangulation).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from reconstruction.decode import Correspondence
from reconstruction.errors import TriangulationError
from rig.head import PinholeModel

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)


@dataclass
class TriangulatedCloud:
    """Points of one view with what is known about each.

    Attributes
    ----------
    points : (N, 3) float64
        mm, in the frame named by `frame` (``"camera"`` straight from `triangulate`).
    normals : (N, 3) float64
        Unit normals facing the sensor; zeros if not estimated.
    colours : (N, 3) float32
        Grey or RGB from the white frame, in [0, 1].
    quality : (N,) float32
        The decoder's quality of the pixel (see `Correspondence.quality`).
    reproj_px : (N,) float32
        Distance of the decoded (u, v) from the epipolar line of the camera ray, projector px.
    pixels : (N, 2) int32
        Camera pixel (x, y) each point came from.
    frame : str
        Name of the frame of `points` and `normals`.
    sensor_mm : (3,) float64
        The camera centre in that frame (the origin for camera-frame clouds); normals face it.
    """

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    quality: np.ndarray
    reproj_px: np.ndarray
    pixels: np.ndarray
    frame: str = "camera"
    sensor_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __len__(self) -> int:
        return len(self.points)

    def transformed(self, T: np.ndarray, frame: str) -> "TriangulatedCloud":
        """The same cloud with points and normals moved by the 4x4 rigid transform `T`
        (taking this cloud's frame to `frame`)."""
        T = np.asarray(T, np.float64)
        if T.shape != (4, 4):
            raise TriangulationError(f"transform must be 4x4, got shape {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
        return TriangulatedCloud(_rows_times(self.points, R) + t, _rows_times(self.normals, R),
                                 self.colours, self.quality, self.reproj_px, self.pixels, frame,
                                 R @ self.sensor_mm + t)

    def to_open3d(self):
        """open3d.geometry.PointCloud with points, normals and colours."""
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        pcd.normals = o3d.utility.Vector3dVector(self.normals)
        pcd.colors = o3d.utility.Vector3dVector(self.colours.astype(np.float64))
        return pcd

    def save_ply(self, path: str | Path) -> None:
        """Binary PLY (points, normals, colours) via open3d."""
        import open3d as o3d

        if not o3d.io.write_point_cloud(str(path), self.to_open3d(), write_ascii=False):
            raise TriangulationError(f"{path}: could not write PLY")


def to_world(cloud: TriangulatedCloud, world_from_camera: np.ndarray) -> TriangulatedCloud:
    """Move a camera-frame cloud into the world (marker-field) frame.

    Parameters
    ----------
    world_from_camera : (4, 4) float
        Camera-to-world rigid transform (mm), e.g. ``HeadGeometry.world_from_camera`` or a
        marker-field pose.
    """
    if cloud.frame != "camera":
        raise TriangulationError(f"to_world needs a camera-frame cloud, this one is in {cloud.frame!r}")
    return cloud.transformed(world_from_camera, "world")


def _rows_times(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(N, 3) rows each multiplied by the 3x3 matrix `M`: ``X @ M.T``.

    cv2.transform rather than `@`: numpy's matmul over many 3-vectors goes through BLAS and
    is tens of times slower on a loaded two-core machine."""
    return cv2.transform(np.ascontiguousarray(X, np.float64).reshape(-1, 1, 3),
                         np.asarray(M, np.float64)).reshape(-1, 3)


def _normalised(pixels: np.ndarray, model: PinholeModel) -> np.ndarray:
    """(N, 2) pixel coordinates -> (N, 2) undistorted normalised image coordinates."""
    if not any(model.dist):
        return np.stack([(pixels[:, 0] - model.cx) / model.fx,
                         (pixels[:, 1] - model.cy) / model.fy], axis=1)
    # More iterations than OpenCV's default 5 keep strong distortion exact.
    out = cv2.undistortPoints(pixels.reshape(-1, 1, 2).astype(np.float64), model.K,
                              np.asarray(model.dist, np.float64), None, None, None,
                              _UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)


def triangulate_points(cam_px: np.ndarray, proj_px: np.ndarray, camera: PinholeModel,
                       projector: PinholeModel, proj_from_cam: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form optimal triangulation of camera pixels against projector pixels.

    Parameters
    ----------
    cam_px : (N, 2) float
        Camera pixel coordinates (x, y), distorted (as observed).
    proj_px : (N, 2) float
        Projector pixel coordinates (u, v), distorted (as decoded).
    camera, projector : PinholeModel
    proj_from_cam : (4, 4) float
        Rigid transform taking camera-frame points (mm) to the projector frame.

    Returns
    -------
    points : (N, 3) float64
        Camera frame, mm; NaN where the ray is degenerate (through the projector centre) or
        the point lies behind either device.
    reproj_px : (N,) float64
        Distance of `proj_px` (undistorted) from the ray's epipolar line, projector pixels.
    """
    cam_px = np.asarray(cam_px, np.float64)
    proj_px = np.asarray(proj_px, np.float64)
    if cam_px.ndim != 2 or cam_px.shape[1] != 2 or proj_px.shape != cam_px.shape:
        raise TriangulationError(f"cam_px {cam_px.shape} and proj_px {proj_px.shape} must both be (N, 2)")
    T = np.asarray(proj_from_cam, np.float64)
    if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise TriangulationError("proj_from_cam must be a 4x4 rigid transform (orthonormal rotation)")
    R, t = T[:3, :3], T[:3, 3]
    n = len(cam_px)
    d = np.ones((n, 3))
    d[:, :2] = _normalised(cam_px, camera)
    q = np.ones((n, 3))
    q[:, :2] = _normalised(proj_px, projector)

    Rd = _rows_times(d, R)                        # ray direction in the projector frame
    line = np.cross(t, Rd)                        # epipolar line, normalised coordinates
    # In projector pixels (fx != fy changes which foot point is nearest): l_pix = K^-T l.
    Kp = projector.K
    Kp_inv = np.linalg.inv(Kp)
    line_px = _rows_times(line, Kp_inv.T)         # K^-T l
    q_px = _rows_times(q, Kp)
    norm2 = line_px[:, 0] ** 2 + line_px[:, 1] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        signed = np.einsum("ij,ij->i", line_px, q_px) / np.sqrt(norm2)
        foot_px = q_px.copy()
        foot_px[:, :2] -= (signed / np.sqrt(norm2))[:, None] * line_px[:, :2]
        m = _rows_times(foot_px, Kp_inv)          # foot point, normalised coordinates
        # Projector planes through m: (R_i - m_i R_3) . X = m_i t_3 - t_i with X = lam d.
        a = Rd[:, :2] - m[:, :2] * Rd[:, 2:3]
        b = m[:, :2] * t[2] - t[:2]
        lam = np.einsum("ij,ij->i", a, b) / np.einsum("ij,ij->i", a, a)
        points = lam[:, None] * d
        depth_p = lam * Rd[:, 2] + t[2]
    bad = ~np.isfinite(lam) | (lam <= 0) | (depth_p <= 0) | (norm2 < 1e-30)
    points[bad] = np.nan
    reproj = np.abs(signed)
    reproj[bad] = np.nan
    return points, reproj


def estimate_normals(points: np.ndarray, sensor_mm: np.ndarray, knn: int = 24) -> np.ndarray:
    """Unit normals by PCA over the `knn` nearest neighbours (open3d), facing `sensor_mm`.

    Parameters
    ----------
    points : (N, 3) float64, mm
    sensor_mm : (3,) float
        Where the sensor is, in the points' frame (the origin for camera-frame points).

    Returns
    -------
    (N, 3) float64
    """
    import open3d as o3d

    if len(points) < 3:
        return np.zeros_like(points)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(min(knn, len(points))))
    normals = np.asarray(pcd.normals)
    # Orientation by the sign alone: open3d's orient_normals_towards_camera_location does the
    # same thing one point at a time.
    facing = np.einsum("ij,ij->i", normals, np.asarray(sensor_mm, np.float64) - points) < 0
    normals[facing] *= -1.0
    return normals


def triangulate(corr: Correspondence, camera: PinholeModel, projector: PinholeModel,
                proj_from_cam: np.ndarray, *, white: np.ndarray | None = None,
                max_reproj_px: float = 1.0, min_quality: float = 0.0,
                normals_knn: int | None = 24) -> TriangulatedCloud:
    """Triangulate every decoded pixel of a view into a camera-frame cloud.

    Parameters
    ----------
    corr : Correspondence
        Decoded (u, v) per camera pixel; must match the camera's resolution and the
        projector's size.
    camera, projector : PinholeModel
        Intrinsics and distortion (a `Calibration` carries these).
    proj_from_cam : (4, 4) float
        Camera-to-projector rigid transform (mm).
    white : (H, W) or (H, W, 3) uint8/uint16/float, optional
        The white frame, for colours (scaled by its dtype's range; floats taken as [0, 1]).
        Grey 0.5 if omitted.
    max_reproj_px : float
        Reject points whose (u, v) lies farther than this from the ray's epipolar line.
    min_quality : float
        Reject pixels with `corr.quality` below this.
    normals_knn : int or None
        Neighbours for normal estimation; None skips it (normals are zeros).

    Returns
    -------
    TriangulatedCloud
        Points in the camera frame, mm.
    """
    h, w = corr.shape
    if (camera.width, camera.height) != (w, h):
        raise TriangulationError(f"correspondence is {w}x{h}, camera model is "
                                 f"{camera.width}x{camera.height}")
    if corr.proj_size != projector.size:
        raise TriangulationError(f"correspondence refers to a {corr.proj_size[0]}x{corr.proj_size[1]} "
                                 f"projector, projector model is {projector.width}x{projector.height}")
    keep = corr.mask & (corr.quality >= min_quality)
    ys, xs = np.nonzero(keep)
    cam_px = np.stack([xs, ys], axis=1).astype(np.float64)
    proj_px = np.stack([corr.u[ys, xs], corr.v[ys, xs]], axis=1).astype(np.float64)
    points, reproj = triangulate_points(cam_px, proj_px, camera, projector, proj_from_cam)
    good = np.isfinite(reproj) & (reproj <= max_reproj_px)
    ys, xs, points, reproj = ys[good], xs[good], points[good], reproj[good]

    if white is None:
        colours = np.full((len(points), 3), 0.5, np.float32)
    else:
        white = np.asarray(white)
        if white.shape[:2] != (h, w):
            raise TriangulationError(f"white frame of shape {white.shape} does not match the "
                                     f"{h}x{w} correspondence")
        scale = np.iinfo(white.dtype).max if np.issubdtype(white.dtype, np.integer) else 1.0
        c = white[ys, xs].astype(np.float32) / np.float32(scale)
        colours = np.repeat(c[:, None], 3, axis=1) if c.ndim == 1 else c[:, :3]
    normals = (estimate_normals(points, np.zeros(3), normals_knn) if normals_knn
               else np.zeros_like(points))
    return TriangulatedCloud(points, normals, np.clip(colours, 0, 1).astype(np.float32),
                             corr.quality[ys, xs].astype(np.float32), reproj.astype(np.float32),
                             np.stack([xs, ys], axis=1).astype(np.int32))
