"""Camera pose from the coded circle marker field on the turntable (`rig.markers`).

One camera frame under uniform light (the stack's white frame) gives the camera's pose in the
world (= marker-field) frame, so every partial scan lands in the field's coordinates (the
paper, section 3: "multiple circles of the field are localized and pose estimation is computed
from image to world space correspondence and the known calibration parameters").

Pipeline
--------
1. *Dark blobs*: the frame divided by its local white level (a grey dilation wider than any
   dot, so uneven projector light and shading cancel) and cut at one half; outer contours
   without holes (`cv2.findContours`) whose `cv2.fitEllipse` matches their area and outline are
   dot candidates.
2. *Sub-pixel ellipses*: along 64 rays of each candidate's ellipse, the crossing of the level
   half-way between the dot's ink and the surrounding paper, by linear interpolation of
   bilinear samples; a direct least-squares conic fit to those edge points (Fitzgibbon et al.'s
   design matrix, solved for all candidates at once by SVD) gives the centre.
3. *Code ring*: the ring is sampled in the dot ellipse's affine frame (which maps the printed
   circle to its image up to a rotation) at 8 angles per sector over three radii; the phase
   of the sector grid is the one whose sector means are the most decisive; the word is looked
   up under every rotation (`MarkerField.code_lookup`), exact matches only. A word whose
   weakest sector is too close to the ink/paper mid level is not read at all.
4. *Geometric consistency and pose*: the field is a plane, so a RANSAC homography
   (`cv2.findHomography`) between field and undistorted image centres sorts out identities no
   single pose explains; `cv2.solvePnP` (IPPE, the planar solver) on its inliers, then
   `cv2.solvePnPRefineLM`; markers the refined pose does not explain lose their identity.
5. *Projected-centre bias*: a circle's image centre is not the image of its centre under
   perspective. With the current pose, the centre of each dot's image conic (exact for the
   pinhole, then through the lens distortion) minus the image of the dot's centre is removed
   from the measurement, and the pose is refined again (two rounds).
6. *Edges*: the pose is refined on ~10 000 sub-pixel edge points: the dots' rims, the code
   rings' inner and outer rims where a sector is black, and the sides between black and white
   sectors (found across each edge along its normal, projected with the current pose), each
   paired with the point of its printed edge that it should image, alternating pairing and
   `cv2.solvePnPRefineLM` like ICP. The edges' images are exact (conics and lines), so no
   centre bias enters; all of a marker's edges instead of its dot's rim average down the
   error a pixel grid puts on any one edge (`_refine_on_edges`).
7. *Uncertainty*: the covariance of (rvec, tvec) from the reprojection Jacobian J of
   `cv2.projectPoints` along the rims' normals, cluster-robust over markers (the sandwich
   (JᵀJ)⁻¹ Σ_m J_mᵀ r_m r_mᵀ J_m (JᵀJ)⁻¹: one marker's edge points share pixels, so their
   errors correlate), carried to the camera's orientation (small rotations about the world
   axes) and centre in the world frame.

References
----------
Schneider, C.-T., Sinnreich, K. (1992), Optical 3-D measurement systems for quality control
in industry (ring-coded targets). Ahn, S. J., Warnecke, H.-J., Kotowski, R. (1999),
Systematic geometric image measurement errors of circular object targets: mathematical
formulation and correction. Fitzgibbon, A., Pilu, M., Fisher, R. B. (1999), Direct
least-square fitting of ellipses.
"""
from __future__ import annotations

import math
import warnings
import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from reconstruction.errors import ReconstructionError
from rig.head import PinholeModel
from rig.markers import MarkerField, standard_field


class MarkerError(ReconstructionError, ValueError):
    """The marker field could not give a pose (too few markers, bad input)."""


@dataclass(frozen=True)
class MarkerDetections:
    """Identified dots of one frame, before any pose.

    Attributes
    ----------
    ids : (N,) int32
        Marker identities (indices into the field).
    centres_px : (N, 2) float64
        Sub-pixel centres of the dot ellipses, image (x, y), OpenCV pixel convention.
    axes_px : (N, 2) float64
        Semi-axes (major, minor) of the dot ellipses, pixels.
    levels : (N, 2) float64
        Ink and paper grey levels about each dot (frame units).
    candidates : int
        Dark blobs that looked like dots (identified or not).
    """

    ids: np.ndarray
    centres_px: np.ndarray
    axes_px: np.ndarray
    levels: np.ndarray
    candidates: int


@dataclass(frozen=True)
class MarkerPose:
    """The camera's pose in the marker-field (world) frame.

    Attributes
    ----------
    world_from_camera : (4, 4) float64
        Camera-to-world rigid transform, mm.
    rms_px : float
        Root-mean-square reprojection residual of the accepted markers, pixels.
    n_markers : int
        Markers that carry the pose.
    ids : (n_markers,) int32
        Their identities.
    centres_px : (n_markers, 2) float64
        Their measured, bias-corrected image centres.
    rejected_ids : (K,) int32
        Markers that were read but that the pose does not explain.
    rotation_std_deg : (3,) float64
        Standard deviations of small rotations of the camera about the world x, y, z axes, °.
    translation_std_mm : (3,) float64
        Standard deviations of the camera centre's world x, y, z, mm.
    covariance : (6, 6) float64
        Covariance of (rotation about world x, y, z in rad, camera centre in mm).
    n_edges : int
        Edge points the final refinement used (0 without it).
    """

    world_from_camera: np.ndarray = dataclasses.field(repr=False)
    rms_px: float
    n_markers: int
    ids: np.ndarray = dataclasses.field(repr=False)
    centres_px: np.ndarray = dataclasses.field(repr=False)
    rejected_ids: np.ndarray = dataclasses.field(repr=False)
    rotation_std_deg: np.ndarray
    translation_std_mm: np.ndarray
    covariance: np.ndarray = dataclasses.field(repr=False)
    n_edges: int = 0

    def to_json(self) -> dict:
        """JSON data of the pose (``"format": "scanrig.marker-pose/v1"``, mm and degrees)."""
        return {"format": "scanrig.marker-pose/v1", "units": "mm",
                "world_from_camera": self.world_from_camera.tolist(), "rms_px": self.rms_px,
                "n_markers": self.n_markers, "ids": self.ids.tolist(), "rejected_ids": self.rejected_ids.tolist(),
                "rotation_std_deg": self.rotation_std_deg.tolist(),
                "translation_std_mm": self.translation_std_mm.tolist(), "covariance": self.covariance.tolist(), "n_edges": self.n_edges}


# Rays and samples of the sub-pixel edge search, in units of the rough dot ellipse.
_EDGE_RAYS = 64
_EDGE_RHO = np.linspace(0.45, 1.4, 39)
# Samples per code sector and radii across the ring (fractions of its width).
_SECTOR_SAMPLES = 8
_RING_FRACTIONS = (0.3, 0.5, 0.7)
# A code is read only if every sector mean lies this far (in ink-to-paper units) from the mid level.
_MIN_BIT_MARGIN = 0.2


def _grey(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise MarkerError(f"marker detection needs a grey (H, W) or colour (H, W, 3) frame, got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16) and not np.issubdtype(img.dtype, np.floating):
        raise MarkerError(f"marker detection: frame dtype {img.dtype} is neither uint8, uint16 nor float")
    img = img.astype(np.float32)
    if not np.all(np.isfinite(img)):
        raise MarkerError("marker detection: the frame holds NaN or infinity")
    return img


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of `img` at float pixel coordinates of any shape (NaN outside)."""
    shape, n = x.shape, x.size
    cols = 4096                                   # remap wants maps under 32767 on a side
    rows = max(1, -(-n // cols))
    mx = np.full(rows * cols, -1e4, np.float32)
    my = np.full(rows * cols, -1e4, np.float32)
    mx[:n], my[:n] = x.ravel(), y.ravel()
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    return out.ravel()[:n].reshape(shape)


def _dot_candidates(img: np.ndarray, kernel_px: int, min_axis_px: float, max_axis_px: float) -> np.ndarray:
    """Rough dot ellipses: (N, 5) float64 rows (cx, cy, semi-major, semi-minor, angle rad)."""
    white = cv2.dilate(img, cv2.getStructuringElement(cv2.MORPH_RECT, (kernel_px, kernel_px)))
    lit = white > max(4.0, 0.05 * float(np.percentile(white, 99.5)))
    dark = ((img < 0.5 * white) & lit).astype(np.uint8)
    contours, hierarchy = cv2.findContours(dark, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return np.zeros((0, 5))
    h = hierarchy[0]
    min_pts = max(8, int(2 * math.pi * min_axis_px * 0.6))
    rows = []
    for cnt, (_, _, child, parent) in zip(contours, h):   # one per dark blob, not per pixel
        if child != -1 or parent != -1 or len(cnt) < min_pts:
            continue
        (cx, cy), (w, hh), ang = cv2.fitEllipse(cnt)
        a, b = 0.5 * max(w, hh), 0.5 * min(w, hh)
        if not (min_axis_px <= b and a <= max_axis_px and b >= 0.12 * a):
            continue
        # The contour runs through the blob's boundary pixels: its area matches the fitted
        # ellipse's for a filled ellipse, not for arcs, merged blobs or shadows.
        area = cv2.contourArea(cnt)
        if not 0.85 <= area / (math.pi * a * b) <= 1.15:
            continue
        theta = math.radians(ang) + (0.0 if w >= hh else 0.5 * math.pi)
        p = cnt[:, 0, :].astype(np.float64) - (cx, cy)
        c, s = math.cos(theta), math.sin(theta)
        u = (c * p[:, 0] + s * p[:, 1]) / a
        v = (-s * p[:, 0] + c * p[:, 1]) / b
        if np.max(np.abs(np.hypot(u, v) - 1.0)) * b > 1.5:
            continue
        rows.append((cx, cy, a, b, theta))
    return np.array(rows, np.float64).reshape(-1, 5)


def _affine(ell: np.ndarray) -> np.ndarray:
    """(N, 2, 2) maps from the unit circle to each ellipse's outline (about its centre)."""
    c, s = np.cos(ell[:, 4]), np.sin(ell[:, 4])
    A = np.empty((len(ell), 2, 2))
    A[:, 0, 0], A[:, 0, 1] = c * ell[:, 2], -s * ell[:, 3]
    A[:, 1, 0], A[:, 1, 1] = s * ell[:, 2], c * ell[:, 3]
    return A


def _in_frame(ell: np.ndarray, rho: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image coordinates of the points (rho cos t, rho sin t) of each ellipse's unit frame.

    rho, t broadcast to a common shape S; returns x, y of shape (N, *S)."""
    A = _affine(ell)
    u = rho * np.cos(t)
    v = rho * np.sin(t)
    ex = (ell[:, 0].reshape(-1, *([1] * u.ndim)) + A[:, 0, 0].reshape(-1, *([1] * u.ndim)) * u
          + A[:, 0, 1].reshape(-1, *([1] * u.ndim)) * v)
    ey = (ell[:, 1].reshape(-1, *([1] * u.ndim)) + A[:, 1, 0].reshape(-1, *([1] * u.ndim)) * u
          + A[:, 1, 1].reshape(-1, *([1] * u.ndim)) * v)
    return ex, ey


def _fit_conics(x: np.ndarray, y: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ellipses through edge points, all candidates at once.

    x, y, ok : (N, K) edge points and which of them exist. Returns (N, 5) ellipses
    (cx, cy, semi-major, semi-minor, angle rad) and a validity flag (N,) (a real ellipse
    through at least 12 points)."""
    mx = np.sum(np.where(ok, x, 0.0), axis=1, keepdims=True) / np.maximum(ok.sum(axis=1, keepdims=True), 1)
    my = np.sum(np.where(ok, y, 0.0), axis=1, keepdims=True) / np.maximum(ok.sum(axis=1, keepdims=True), 1)
    # Centred and scaled coordinates keep the design matrix well conditioned.
    s = np.sqrt(np.sum(np.where(ok, (x - mx) ** 2 + (y - my) ** 2, 0.0), axis=1, keepdims=True)
                / np.maximum(ok.sum(axis=1, keepdims=True), 1)) + 1e-9
    u, v = np.where(ok, (x - mx) / s, 0.0), np.where(ok, (y - my) / s, 0.0)
    D = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=-1) * ok[..., None]
    # The conic is the right singular vector of the smallest singular value (points a
    # candidate lacks are rows of zeros).
    _, _, vt = np.linalg.svd(D, full_matrices=False)
    q = vt[:, -1, :]
    q = q * np.where(q[:, 0] + q[:, 2] < 0, -1.0, 1.0)[:, None]            # A + C > 0: major axis first
    A, B, C, Dx, Ey, F = np.moveaxis(q, -1, 0)
    det = 4.0 * A * C - B * B
    good = (det > 0) & (ok.sum(axis=1) >= 12)
    det = np.where(good, det, 1.0)
    cu = (B * Ey - 2.0 * C * Dx) / det
    cv = (B * Dx - 2.0 * A * Ey) / det
    f0 = A * cu * cu + B * cu * cv + C * cv * cv + Dx * cu + Ey * cv + F      # conic at the centre
    M = np.stack([np.stack([A, 0.5 * B], -1), np.stack([0.5 * B, C], -1)], -2)
    lam, vec = np.linalg.eigh(M)                                             # ascending
    with np.errstate(invalid="ignore", divide="ignore"):
        axes = np.sqrt(-f0[:, None] / lam)                                   # (N, 2): major first
    good &= np.all(np.isfinite(axes), axis=1)
    theta = np.arctan2(vec[:, 1, 0], vec[:, 0, 0])                           # direction of the major axis
    ell = np.column_stack([mx[:, 0] + s[:, 0] * cu, my[:, 0] + s[:, 0] * cv,
                           s[:, 0] * axes[:, 0], s[:, 0] * axes[:, 1], theta])
    return np.where(good[:, None], ell, np.nan), good


def _refine_ellipses(img: np.ndarray, ell: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel dot ellipses from edge points on rays of the rough ellipses.

    Returns ellipses (N, 5) as `_dot_candidates`, ink and paper levels (N, 2), validity (N,)."""
    t = np.linspace(0.0, 2.0 * np.pi, _EDGE_RAYS, endpoint=False)
    ex, ey = _in_frame(ell, _EDGE_RHO[None, :], t[:, None])          # (N, rays, samples)
    prof = _sample(img, ex, ey)
    inner = _EDGE_RHO < 0.6
    outer = _EDGE_RHO > 1.25
    with warnings.catch_warnings():      # a candidate at the frame's edge has all-NaN rows
        warnings.simplefilter("ignore", RuntimeWarning)
        ink = np.nanmedian(prof[:, :, inner].reshape(len(ell), -1), axis=1)
        paper = np.nanmedian(prof[:, :, outer].reshape(len(ell), -1), axis=1)
    mid = (0.5 * (ink + paper))[:, None, None]
    above = prof >= mid
    # First sample outward that reaches the paper level side, and the one before it.
    first = np.argmax(above, axis=2)
    has = np.take_along_axis(above, first[..., None], axis=2)[..., 0] & (first > 0)
    i1 = np.clip(first, 1, len(_EDGE_RHO) - 1)
    p0 = np.take_along_axis(prof, (i1 - 1)[..., None], axis=2)[..., 0]
    p1 = np.take_along_axis(prof, i1[..., None], axis=2)[..., 0]
    frac = np.clip((mid[..., 0] - p0) / np.where(p1 - p0 > 0, p1 - p0, 1.0), 0.0, 1.0)
    x0 = np.take_along_axis(ex, (i1 - 1)[..., None], axis=2)[..., 0]
    x1 = np.take_along_axis(ex, i1[..., None], axis=2)[..., 0]
    y0 = np.take_along_axis(ey, (i1 - 1)[..., None], axis=2)[..., 0]
    y1 = np.take_along_axis(ey, i1[..., None], axis=2)[..., 0]
    ok = has & np.isfinite(p0) & np.isfinite(p1)
    fine, good = _fit_conics(x0 + frac * (x1 - x0), y0 + frac * (y1 - y0), ok)
    contrast_ok = np.isfinite(ink) & np.isfinite(paper) & (paper > 2.0 * ink)
    with np.errstate(invalid="ignore"):
        close = (np.hypot(*(fine[:, :2] - ell[:, :2]).T) < 0.5 * ell[:, 3]) \
            & (np.abs(fine[:, 3] / ell[:, 3] - 1.0) < 0.5)
    good &= contrast_ok & close & (ok.mean(axis=1) > 0.9)
    return np.where(good[:, None], fine, ell), np.column_stack([ink, paper]), good


def _read_codes(img: np.ndarray, ell: np.ndarray, levels: np.ndarray, field: MarkerField) -> np.ndarray:
    """Marker identity read from each candidate's code ring; -1 where unreadable or unknown."""
    n_bits = field.bits
    r0 = field.ring_inner_mm / field.dot_radius_mm
    r1 = field.ring_outer_mm / field.dot_radius_mm
    rho = r0 + (r1 - r0) * np.asarray(_RING_FRACTIONS)
    m = n_bits * _SECTOR_SAMPLES
    # World counter-clockwise is image clockwise (y down) for a camera above the table, and
    # the unit frame's angle turns with the image's: sample at decreasing angles.
    t = -2.0 * np.pi * (np.arange(m) + 0.5) / m
    # A guard circle just outside the ring must be paper all round, or something (the
    # table's edge, the object, its shadow) reaches into the marker.
    gap = 0.5 * (field.min_spacing_mm - 2.0 * field.ring_outer_mm)
    guards = np.array([(field.ring_outer_mm + 0.4 * gap) / field.dot_radius_mm])
    radii = np.concatenate([rho, guards])
    ex, ey = _in_frame(ell, radii[:, None], t[None, :])             # (N, radii, m)
    vals = _sample(img, ex, ey)
    ink, paper = levels[:, 0:1, None], levels[:, 1:2, None]
    rel = (vals - ink) / (paper - ink)                              # 0 ink, 1 paper
    ok = np.all(np.isfinite(rel), axis=(1, 2)) & np.all(rel[:, len(rho):, :] > 0.5, axis=(1, 2))
    ring = np.where(ok[:, None], np.nan_to_num(rel[:, :len(rho), :], nan=0.5).mean(axis=1), 0.5)
    # Sector means for each phase of the sector grid (the ring's rotation is unknown).
    ext = np.concatenate([ring, ring[:, :_SECTOR_SAMPLES]], axis=1)
    c = np.concatenate([np.zeros((len(ring), 1)), np.cumsum(ext, axis=1)], axis=1)
    # Sample windows inset by one sample on each side keep sector borders out of the means.
    inner = _SECTOR_SAMPLES - 2
    starts = np.arange(_SECTOR_SAMPLES)[:, None] + 1 + _SECTOR_SAMPLES * np.arange(n_bits)[None, :]
    means = (c[:, starts + inner] - c[:, starts]) / inner             # (N, phases, bits)
    margin = np.abs(means - 0.5).min(axis=2)                          # (N, phases)
    best = np.argmax(margin, axis=1)
    sector = np.take_along_axis(means, best[:, None, None], axis=1)[:, 0, :]
    readable = ok & (margin[np.arange(len(ring)), best] >= _MIN_BIT_MARGIN)
    words = ((sector < 0.5).astype(np.int64) << np.arange(n_bits)).sum(axis=1)
    ids = field.code_lookup[words]
    return np.where(readable, ids, -1).astype(np.int32)


def detect_markers(image: np.ndarray, camera: PinholeModel, field: MarkerField, *,
                   min_distance_mm: float = 200.0, max_distance_mm: float = 2000.0) -> MarkerDetections:
    """Find and identify the field's dots in one frame (no pose yet, no identity check).

    Parameters
    ----------
    image : (H, W) uint8, uint16 or float, or (H, W, 3)
        A frame of the table under uniform light (the stack's white frame), at `camera`'s
        resolution.
    camera : PinholeModel
        Used for the frame size and to bound the dots' image size.
    field : MarkerField
    min_distance_mm, max_distance_mm : float
        Range of camera-to-dot distances to look for (bounds the blobs' size).

    Returns
    -------
    MarkerDetections
        Each identity at most once (a marker read twice keeps neither reading).
    """
    img = _grey(image)
    if img.shape != (camera.height, camera.width):
        raise MarkerError(f"marker detection: frame of shape {img.shape} does not match the camera's "
                          f"{camera.width}x{camera.height}")
    f = max(camera.fx, camera.fy)
    r = field.dot_radius_mm
    max_axis = f * r / min_distance_mm
    min_axis = max(2.0, min(camera.fx, camera.fy) * r / max_distance_mm)
    kernel = 2 * int(math.ceil(1.2 * max_axis)) + 1
    rough = _dot_candidates(img, kernel, min_axis, max_axis)
    if not len(rough):
        return MarkerDetections(np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), 0)
    ell, levels, good = _refine_ellipses(img, rough)
    ids = np.where(good, _read_codes(img, ell, levels, field), -1)
    read = ids >= 0
    uniq, counts = np.unique(ids[read], return_counts=True)
    keep = read & np.isin(ids, uniq[counts == 1])
    return MarkerDetections(ids[keep], ell[keep, :2], ell[keep, 2:4], levels[keep], len(rough))


def _projected_bias(world: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, camera: PinholeModel,
                    radius_mm: float) -> np.ndarray:
    """(N, 2) image of each dot outline's centre minus the image of the dot's centre, pixels.

    The dot of centre c and radius r on the plane z = 0 is the conic Q = [[I, -c], [-cᵀ,
    |c|² - r²]]; through the plane-to-normalised-image homography H = [r1 r2 t] it becomes
    H⁻ᵀ Q H⁻¹, whose centre is exact for a pinhole camera. Lens distortion then moves that
    centre like any other point (to first order in the dot's size, far below a pixel's
    hundredth here)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    H = np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, np.float64).ravel()])
    Hi = np.linalg.inv(H)
    c = world[:, :2]
    n = len(c)
    Q = np.zeros((n, 3, 3))
    Q[:, 0, 0] = Q[:, 1, 1] = 1.0
    Q[:, :2, 2] = Q[:, 2, :2] = -c
    Q[:, 2, 2] = (c * c).sum(axis=1) - radius_mm ** 2
    C = Hi.T[None] @ Q @ Hi[None]
    centre_n = np.linalg.solve(C[:, :2, :2], -C[:, :2, 2:3])[..., 0]          # normalised image
    rays = np.column_stack([centre_n, np.ones(n)])
    dist = np.asarray(camera.dist, np.float64)
    centre_px, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), camera.K, dist)
    dot_px, _ = cv2.projectPoints(world, rvec, tvec, camera.K, dist)
    return centre_px.reshape(-1, 2) - dot_px.reshape(-1, 2)


def _residuals(world: np.ndarray, obs: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
               camera: PinholeModel) -> np.ndarray:
    proj, _ = cv2.projectPoints(world, rvec, tvec, camera.K, np.asarray(camera.dist, np.float64))
    return np.hypot(*(proj.reshape(-1, 2) - obs).T)


def _world_parameters(rvec: np.ndarray, tvec: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(rotation of the camera about world axes relative to `ref` (3, rad), camera centre (3, mm))."""
    R, _ = cv2.Rodrigues(rvec)
    Rw = R.T                                                     # world_from_camera rotation
    M = Rw @ ref.T                                               # exp([d]x) for a small d
    d = 0.5 * np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return np.concatenate([d, (-R.T @ tvec.reshape(3)).ravel()])


def _covariance(world: np.ndarray, obs: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                camera: PinholeModel, normals: np.ndarray | None = None,
                marker: np.ndarray | None = None) -> np.ndarray:
    """(6, 6) covariance of (rotation about world x, y, z (rad), camera centre (mm)).

    Without `normals`: σ² (JᵀJ)⁻¹ from the reprojection Jacobian J and residual variance σ².
    With `normals` (M, 2), only the residuals' components along them count (an edge point
    says where its rim is, not where along it), and the errors of one marker's edge points,
    which share pixels and print, are taken as correlated: the cluster-robust (sandwich)
    covariance (JᵀJ)⁻¹ (Σ_markers J_mᵀ r_m r_mᵀ J_m) (JᵀJ)⁻¹ · G/(G-1), G markers, with
    `marker` (M,) naming each point's marker."""
    proj, jac = cv2.projectPoints(world, rvec, tvec, camera.K, np.asarray(camera.dist, np.float64))
    r = (proj.reshape(-1, 2) - obs).ravel()
    J = jac[:, :6]
    if normals is not None:
        r = np.einsum("ij,ij->i", r.reshape(-1, 2), normals)
        J = np.einsum("ijk,ij->ik", J.reshape(-1, 2, 6), normals)
        bread = np.linalg.inv(J.T @ J)
        groups, g = np.unique(marker, return_inverse=True)
        score = np.zeros((len(groups), 6))
        np.add.at(score, g, J * r[:, None])
        meat = score.T @ score * (len(groups) / max(1, len(groups) - 1))
        cov_rt = bread @ meat @ bread
    else:
        sigma2 = float(r @ r) / max(1, len(r) - 6)
        cov_rt = sigma2 * np.linalg.inv(J.T @ J)
    # Carry it to world parameters by a central-difference Jacobian of that map.
    R, _ = cv2.Rodrigues(rvec)
    ref = R.T
    x0 = np.concatenate([rvec.ravel(), tvec.ravel()])
    G = np.empty((6, 6))
    for i in range(6):                                       # six parameters
        h = 1e-6 if i < 3 else 1e-4
        xp, xm = x0.copy(), x0.copy()
        xp[i] += h
        xm[i] -= h
        G[:, i] = (_world_parameters(xp[:3], xp[3:], ref) - _world_parameters(xm[:3], xm[3:], ref)) / (2 * h)
    return G @ cov_rt @ G.T


def _edge_probes(field: MarkerField, ids: np.ndarray) -> tuple[np.ndarray, ...]:
    """Where each identified marker has a sharp ink/paper edge, in its own frame (mm).

    Probes: 48 on the dot's rim; 5 per sector on the ring's inner and outer rims, kept where
    that sector is black (inset from its sides); 4 along each side between a black and a white
    sector (inset from the rims). Returns, for P probes per marker, each probe's point on its
    edge (N, P, 2) and unit normal (N, P, 2) pointing from ink to paper, its kind (P,): the
    edge's radius in mm for a rim, 0 for a sector side, and which probes exist (N, P)."""
    n, n_bits = len(ids), field.bits
    step = 2.0 * np.pi / n_bits
    dot_t = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    k = np.repeat(np.arange(n_bits), 5)
    ring_t = (k + np.tile(np.linspace(0.2, 0.8, 5), n_bits)) * step
    side_k = np.repeat(np.arange(n_bits), 4)
    side_r = np.tile(np.linspace(field.ring_inner_mm + 0.6, field.ring_outer_mm - 0.6, 4), n_bits)
    t = np.concatenate([dot_t, ring_t, ring_t, side_k * step])
    radius = np.concatenate([np.full(48, field.dot_radius_mm), np.full(len(ring_t), field.ring_inner_mm),
                             np.full(len(ring_t), field.ring_outer_mm), side_r])
    u = np.stack([np.cos(t), np.sin(t)], axis=-1)                       # (P, 2) radial
    v = np.stack([-u[:, 1], u[:, 0]], axis=-1)                           # counter-clockwise
    bits = ((field.codes[ids][:, None] >> np.arange(n_bits)[None, :]) & 1).astype(bool)   # (N, bits)
    black_ring = bits[:, k]
    before, after = bits[:, (side_k - 1) % n_bits], bits[:, side_k]     # sectors below / above the side
    valid = np.concatenate([np.ones((n, 48), bool), black_ring, black_ring, before != after], axis=1)
    # Normals from ink to paper: outward on the dot's and the ring's outer rim, inward on the
    # ring's inner rim, counter-clockwise across a side whose lower sector is black.
    sign_rim = np.concatenate([np.ones(48), -np.ones(len(ring_t)), np.ones(len(ring_t))])
    normal_rim = np.broadcast_to(sign_rim[:, None] * u[:len(sign_rim)], (n, len(sign_rim), 2))
    normal_side = np.where(before[..., None], 1.0, -1.0) * v[None, len(sign_rim):]
    normal = np.concatenate([normal_rim, normal_side], axis=1)
    point = np.broadcast_to(radius[:, None] * u, (n, len(t), 2))
    kind = np.concatenate([radius[:len(sign_rim)], np.zeros(len(side_k))])
    return point, normal, kind, valid


def _edge_points(img: np.ndarray, field: MarkerField, ids: np.ndarray, levels: np.ndarray,
                 rvec: np.ndarray, tvec: np.ndarray, camera: PinholeModel) -> tuple[np.ndarray, ...]:
    """Sub-pixel edge points of the identified markers' dots, ring rims and sector sides.

    Along each probe's normal (world, ±0.9 mm about its edge, projected with the current
    pose), the crossing of the ink/paper mid level. Returns image points (M, 2), the marker
    centre each belongs to (M, 3) world, its edge's kind (M,) (rim radius mm, or 0 for a
    side), the side's radial direction (M, 2) (unused for rims), and the index of its marker
    in `ids` (M,)."""
    point, normal, kind, valid = _edge_probes(field, ids)
    centres = field.points_world()[ids]
    d = np.linspace(-0.9, 0.9, 19)
    # From ink (d < 0) to paper (d > 0).
    xy = centres[:, None, None, :2] + point[:, :, None, :] + d[None, None, :, None] * normal[:, :, None, :]
    pts = np.concatenate([xy, np.zeros((*xy.shape[:3], 1))], axis=-1).reshape(-1, 3)
    px, _ = cv2.projectPoints(pts, rvec, tvec, camera.K, np.asarray(camera.dist, np.float64))
    px = px.reshape(*xy.shape[:3], 2)
    ink, paper = levels[:, 0, None, None], levels[:, 1, None, None]
    rel = (_sample(img, px[..., 0], px[..., 1]) - ink) / (paper - ink)
    # A clean edge: ink at the inner end, paper at the outer, one crossing.
    clean = valid & (rel[..., :3].max(axis=2) < 0.3) & (rel[..., -3:].min(axis=2) > 0.7)
    above = np.nan_to_num(rel, nan=0.0) >= 0.5
    clean &= (np.diff(above.astype(np.int8), axis=2) != 0).sum(axis=2) == 1
    i1 = np.clip(np.argmax(above, axis=2), 1, len(d) - 1)
    p0 = np.take_along_axis(rel, (i1 - 1)[..., None], axis=2)[..., 0]
    p1 = np.take_along_axis(rel, i1[..., None], axis=2)[..., 0]
    frac = np.clip((0.5 - p0) / np.where(p1 - p0 > 0, p1 - p0, 1.0), 0.0, 1.0)
    q0 = np.take_along_axis(px, (i1 - 1)[..., None, None], axis=2)[:, :, 0, :]
    q1 = np.take_along_axis(px, i1[..., None, None], axis=2)[:, :, 0, :]
    edge = q0 + frac[..., None] * (q1 - q0)
    clean &= np.all(np.isfinite(edge), axis=2)
    which = np.broadcast_to(np.arange(len(ids))[:, None], clean.shape)[clean]
    radial = point / np.linalg.norm(point, axis=2, keepdims=True)
    return (edge[clean], centres[which], np.broadcast_to(kind, clean.shape)[clean], radial[clean], which)


def _model_points(edge_px: np.ndarray, centres: np.ndarray, kind: np.ndarray, radial: np.ndarray,
                  rvec: np.ndarray, tvec: np.ndarray, camera: PinholeModel) -> np.ndarray:
    """(M, 3) world points of each edge point's printed edge nearest to the plane point seen
    at the edge pixel: radially on its circle for a rim, on the radial line for a side."""
    R, _ = cv2.Rodrigues(rvec)
    H = np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, np.float64).ravel()])
    n = cv2.undistortPoints(edge_px.reshape(-1, 1, 2), camera.K, np.asarray(camera.dist, np.float64)).reshape(-1, 2)
    q = np.column_stack([n, np.ones(len(n))]) @ np.linalg.inv(H).T
    rel = q[:, :2] / q[:, 2:3] - centres[:, :2]
    rim = kind > 0
    on = np.where(rim[:, None], kind[:, None] * rel / np.linalg.norm(rel, axis=1, keepdims=True),
                  np.einsum("ij,ij->i", rel, radial)[:, None] * radial)
    return np.column_stack([centres[:, :2] + on, np.zeros(len(on))])


def _refine_on_edges(img: np.ndarray, field: MarkerField, ids: np.ndarray, levels: np.ndarray,
                     rvec: np.ndarray, tvec: np.ndarray, camera: PinholeModel, rounds: int = 4
                     ) -> tuple[np.ndarray, ...] | None:
    """Pose refined on every sharp edge of the identified markers: the dots' rims, the code
    rings' rims and the sides of their sectors.

    Model-based, after Ahn et al.: each edge point is paired with the point of its printed
    edge it should image (`_model_points`), and the pose is refined on those pairs
    (`cv2.solvePnPRefineLM`), alternately, as ICP does. The edges' images are exact (conics
    and lines), so no centre bias enters. Returns rvec, tvec, and for the covariance the edge points
    (M, 2), their circle points (M, 3), the rims' unit image normals (M, 2) and each point's
    marker (M,); None when too few rims are clean (fewer than 24 points or 4 markers)."""
    edge, centres, kind, radial, which = _edge_points(img, field, ids, levels, rvec, tvec, camera)
    if len(edge) < 24 or len(np.unique(which)) < 4:
        return None
    dist = np.asarray(camera.dist, np.float64)
    keep = np.ones(len(edge), bool)
    for i in range(rounds):
        M = _model_points(edge, centres, kind, radial, rvec, tvec, camera)
        rvec, tvec = cv2.solvePnPRefineLM(M[keep], edge[keep], camera.K, dist, rvec, tvec)
        if i == 0:
            res = _residuals(M, edge, rvec, tvec, camera)
            keep = res < max(0.5, 4.0 * float(np.sqrt(np.mean(res[keep] ** 2))))
    M = _model_points(edge, centres, kind, radial, rvec, tvec, camera)[keep]
    # Image direction of each edge's normal: a rim's radial direction, a side's tangential one.
    rel = M[:, :2] - centres[keep, :2]
    rim = kind[keep] > 0
    w = np.where(rim[:, None], rel / np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-12),
                 np.stack([-radial[keep, 1], radial[keep, 0]], axis=1))
    out = M + 0.05 * np.column_stack([w, np.zeros(len(M))])
    both, _ = cv2.projectPoints(np.vstack([M, out]), rvec, tvec, camera.K, dist)
    both = both.reshape(2, -1, 2)
    normals = both[1] - both[0]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return rvec, tvec, edge[keep], M, normals, which[keep]


def estimate_pose(image: np.ndarray, camera: PinholeModel, field: MarkerField | None = None, *,
                  min_markers: int = 6, ransac_px: float | None = None, bias_rounds: int = 2,
                  edges: bool = True, min_distance_mm: float = 200.0, max_distance_mm: float = 2000.0) -> MarkerPose:
    """The camera's pose in the marker-field frame from one frame of the table.

    Parameters
    ----------
    image : (H, W) uint8, uint16 or float, or (H, W, 3)
        The camera frame under uniform projector light (the stack's white frame).
    camera : PinholeModel
        Intrinsics and distortion of the camera that took it.
    field : MarkerField, optional
        The printed field (default: `rig.markers.standard_field()`).
    min_markers : int
        Fewest consistent markers that make a pose (>= 4).
    ransac_px : float, optional
        Inlier threshold of the identity check (RANSAC and the refined pose); default 2 px
        at 1920 px width, scaled with the image width.
    bias_rounds : int
        Rounds of projected-centre bias correction (0 turns it off).
    edges : bool
        Refine the pose on the edges of dots and code rings (`_refine_on_edges`); otherwise
        the pose rests on the dot centres alone.
    min_distance_mm, max_distance_mm : float
        Camera-to-marker distances to look for.

    Returns
    -------
    MarkerPose

    Raises
    ------
    MarkerError
        Fewer than `min_markers` markers are identified, or fewer agree on a pose.
    """
    fld = field if field is not None else standard_field()
    if min_markers < 4:
        raise MarkerError(f"estimate_pose: min_markers = {min_markers} must be >= 4")
    det = detect_markers(image, camera, fld, min_distance_mm=min_distance_mm, max_distance_mm=max_distance_mm)
    if len(det.ids) < min_markers:
        raise MarkerError(f"marker pose: only {len(det.ids)} markers identified ({det.candidates} dot candidates), "
                          f"need at least {min_markers}; is the field in view and lit?")
    world = fld.points_world()[det.ids]
    obs = det.centres_px.copy()
    dist = np.asarray(camera.dist, np.float64)
    thr = ransac_px if ransac_px is not None else 2.0 * camera.width / 1920.0
    # Identity check: the field is a plane, so the centres of correct identities are related
    # to the image (undistorted) by one homography; RANSAC finds it. (cv2.solvePnPRansac of
    # OpenCV 5.1 returns inlier indices that are not its inliers and loses the pose at a
    # quarter of outliers; its USAC variants likewise. Plain RANSAC homography does not.)
    und = cv2.undistortPoints(obs.reshape(-1, 1, 2), camera.K, dist, P=camera.K).reshape(-1, 2)
    H, mask = cv2.findHomography(world[:, :2], und, cv2.RANSAC, thr, maxIters=2000, confidence=0.99999)
    if H is None or mask is None or int(mask.sum()) < min_markers:
        n = 0 if mask is None else int(mask.sum())
        raise MarkerError(f"marker pose: {len(det.ids)} markers identified but only {n} agree on one pose "
                          f"(need {min_markers})")
    inl = np.flatnonzero(mask.ravel())
    ok, rvec, tvec = cv2.solvePnP(world[inl], obs[inl], camera.K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise MarkerError(f"marker pose: no pose from the {len(inl)} consistent markers")
    use = np.zeros(len(det.ids), bool)
    use[inl] = True
    bias = np.zeros_like(obs)
    for _ in range(bias_rounds + 1):
        rvec, tvec = cv2.solvePnPRefineLM(world[use], obs[use] - bias[use], camera.K, dist, rvec, tvec)
        if bias_rounds:
            bias = _projected_bias(world, rvec, tvec, camera, fld.dot_radius_mm)
        # Markers the refined pose explains, including any RANSAC's threshold left out.
        use = _residuals(world, obs - bias, rvec, tvec, camera) < thr
        if use.sum() < min_markers:
            raise MarkerError(f"marker pose: only {int(use.sum())} markers agree with the refined pose "
                              f"(need {min_markers})")
    rvec, tvec = cv2.solvePnPRefineLM(world[use], obs[use] - bias[use], camera.K, dist, rvec, tvec)
    rims = _refine_on_edges(_grey(image), fld, det.ids[use], det.levels[use], rvec, tvec, camera) \
        if edges else None
    if rims is not None:
        rvec, tvec, e_px, e_world, normals, which = rims
        n_edges = len(e_px)
        cov = _covariance(e_world, e_px, rvec, tvec, camera, normals, which)
        if bias_rounds:
            bias = _projected_bias(world, rvec, tvec, camera, fld.dot_radius_mm)
    else:
        n_edges = 0
        cov = _covariance(world[use], obs[use] - bias[use], rvec, tvec, camera)
    res = _residuals(world[use], obs[use] - bias[use], rvec, tvec, camera)
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ tvec.ravel()
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return MarkerPose(world_from_camera=T, rms_px=float(np.sqrt(np.mean(res ** 2))), n_markers=int(use.sum()),
                      ids=det.ids[use].astype(np.int32), centres_px=obs[use] - bias[use],
                      rejected_ids=det.ids[~use].astype(np.int32), rotation_std_deg=np.degrees(sd[:3]),
                      translation_std_mm=sd[3:], covariance=cov, n_edges=n_edges)


def pose_from_stack(stack, camera: PinholeModel, field: MarkerField | None = None, **options) -> MarkerPose:
    """The marker-field pose of one capture stack's viewpoint.

    Parameters
    ----------
    stack : reconstruction.stack.CaptureStack
        Its white and black frames are used: white minus black, so ambient light and the
        camera's black level cancel.
    camera : PinholeModel
    field : MarkerField, optional
        Default: the standard field.
    **options
        Passed to `estimate_pose`.
    """
    layout = stack.patterns.layout()
    frames = np.asarray(stack.frames)
    if frames.ndim != 3 or len(frames) <= max(layout.white, layout.black):
        raise MarkerError(f"marker pose: a stack of frames with shape {frames.shape} has no white frame "
                          f"{layout.white} and black frame {layout.black}")
    lit = frames[layout.white].astype(np.float32) - frames[layout.black].astype(np.float32)
    return estimate_pose(np.maximum(lit, 0.0), camera, field, **options)
