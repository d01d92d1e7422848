"""A PNG preview of a point cloud from a few directions, without a display.

Each panel is an orthographic splat of the points, one pixel per point, nearest point per
pixel (a z-buffer kept with `numpy.minimum.at`), shaded by the normal against a light from the
viewer's side (Lambert) and tinted by the colours, so holes and misaligned layers show.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from reconstruction.errors import ReconstructionError

#: Viewing directions (world frame, towards the object) with the image-up axis of each panel.
DIRECTIONS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "front": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "side": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "back": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "top": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
}


def render_panel(points: np.ndarray, normals: np.ndarray, colours: np.ndarray | None,
                 direction, up, size_px: int, extent: tuple[np.ndarray, float]) -> np.ndarray:
    """One (size_px, size_px, 3) uint8 BGR panel; `extent` is (centre (3,), half width mm)."""
    d = np.asarray(direction, np.float64)
    d /= np.linalg.norm(d)
    u = np.asarray(up, np.float64)
    right = np.cross(d, u)
    right /= np.linalg.norm(right)
    u = np.cross(right, d)
    centre, half = extent
    rel = points - centre
    scale = (size_px - 1) / (2 * half)
    x = np.rint((rel @ right) * scale + (size_px - 1) / 2).astype(np.int64)
    y = np.rint((size_px - 1) / 2 - (rel @ u) * scale).astype(np.int64)
    depth = rel @ d
    inside = (x >= 0) & (x < size_px) & (y >= 0) & (y < size_px)
    pix = y[inside] * size_px + x[inside]
    depth = depth[inside]
    zbuf = np.full(size_px * size_px, np.inf)
    np.minimum.at(zbuf, pix, depth)
    front = depth <= zbuf[pix]
    shade = np.clip(-(normals[inside] @ d), 0.0, 1.0) * 0.8 + 0.2
    tint = colours[inside] if colours is not None else np.full((len(pix), 3), 0.8)
    rgb = np.clip(tint * shade[:, None], 0, 1)
    img = np.full((size_px * size_px, 3), 255, np.uint8)
    img[pix[front]] = np.rint(rgb[front][:, ::-1] * 255).astype(np.uint8)
    return img.reshape(size_px, size_px, 3)


def save_preview(path: str | Path, points: np.ndarray, normals: np.ndarray,
                 colours: np.ndarray | None = None, *, size_px: int = 400,
                 views: tuple[str, ...] = ("front", "side", "back", "top")) -> Path:
    """Write the panels of `views` (keys of `DIRECTIONS`) side by side as a PNG.

    Parameters
    ----------
    points, normals : (N, 3) float, world frame (z up), mm
    colours : (N, 3) float in [0, 1], optional
    """
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ReconstructionError(f"preview: need a non-empty (N, 3) cloud, got shape {points.shape}")
    unknown = [v for v in views if v not in DIRECTIONS]
    if unknown:
        raise ReconstructionError(f"preview: unknown views {unknown}; known: {sorted(DIRECTIONS)}")
    lo, hi = points.min(axis=0), points.max(axis=0)
    extent = ((lo + hi) / 2, 0.55 * float((hi - lo).max()) + 1e-6)
    panels = [render_panel(points, np.asarray(normals, np.float64), colours, *DIRECTIONS[v], size_px, extent)
              for v in views]
    path = Path(path)
    if not cv2.imwrite(str(path), np.concatenate(panels, axis=1)):
        raise ReconstructionError(f"{path}: could not write the preview")
    return path
