"""Preview image of a skeleton over its point cloud, from three directions, drawn with OpenCV.

Orthographic views, left to right: front (x right, z up), side (y right, z up) and top
(x right, y up). Cloud points are grey, skeleton edges red, nodes dark red, ends green and
branch nodes blue. No display is needed.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from skeleton.errors import InputError
from skeleton.model import Skeleton

_VIEWS = (("front", 0, 2), ("side", 1, 2), ("top", 0, 1))


def render_preview(points: np.ndarray, skeleton: Skeleton, path: str | Path,
                   panel_px: int = 600, max_points: int = 60000,
                   highlight: np.ndarray | None = None) -> Path:
    """Draw `skeleton` over `points` from three directions into a PNG.

    Parameters
    ----------
    points : (n, 3) float, mm, world frame.
    skeleton : Skeleton
    path : output file; its suffix decides the encoding (``.png`` expected).
    panel_px : side of each square panel, pixels.
    max_points : at most this many cloud points are drawn (an even subsample).
    highlight : (k, 3) float, mm, optional; drawn as large red discs (detected joints).

    Returns
    -------
    Path of the written image.
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"preview: points must be a non-empty (n, 3) array, got shape {pts.shape}")
    if len(pts) > max_points:
        pts = pts[:: int(np.ceil(len(pts) / max_points))]
    every = np.vstack([pts, skeleton.nodes]) if len(skeleton.nodes) else pts
    lo, hi = every.min(0), every.max(0)
    margin = 20
    panels = []
    degree = skeleton.degrees()
    for name, ax, ay in _VIEWS:
        img = np.full((panel_px, panel_px, 3), 255, np.uint8)
        span = max(hi[ax] - lo[ax], hi[ay] - lo[ay], 1e-9)
        scale = (panel_px - 2 * margin) / span
        centre = np.array([(lo[ax] + hi[ax]) / 2, (lo[ay] + hi[ay]) / 2])

        def to_px(p: np.ndarray) -> np.ndarray:
            q = (p[:, [ax, ay]] - centre) * scale
            return np.column_stack([panel_px / 2 + q[:, 0], panel_px / 2 - q[:, 1]]).round().astype(np.int32)

        px = to_px(pts)
        ok = (px >= 0).all(1) & (px < panel_px).all(1)
        img[px[ok, 1], px[ok, 0]] = (190, 190, 190)
        if len(skeleton.nodes):
            npx = to_px(skeleton.nodes)
            for i, j in skeleton.edges:
                cv2.line(img, tuple(map(int, npx[i])), tuple(map(int, npx[j])), (0, 0, 220), 2, cv2.LINE_AA)
            for p, d in zip(npx, degree):
                colour = (0, 170, 0) if d == 1 else (220, 80, 0) if d > 2 else (0, 0, 120)
                cv2.circle(img, tuple(map(int, p)), 4 if d != 2 else 2, colour, -1, cv2.LINE_AA)
        if highlight is not None and len(highlight):
            for p in to_px(np.asarray(highlight, np.float64)):
                cv2.circle(img, tuple(map(int, p)), 8, (0, 0, 255), -1, cv2.LINE_AA)
        cv2.putText(img, name, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
    out = Path(path)
    if not cv2.imwrite(str(out), np.hstack(panels)):
        raise InputError(f"preview: could not write image to {out}")
    return out


def render_joints_preview(joints, path: str | Path, panel_px: int = 600) -> Path:
    """The union skeleton of a `skeleton.joints.Joints` in its reference pose, with the
    joints as red discs, from three directions."""
    union = joints.union
    keep = union.shared()
    index = np.cumsum(keep) - 1
    nodes = union.positions[union.reference][keep]
    edges = np.array([(index[a], index[b]) for a, b in union.edges if keep[a] and keep[b]], np.int64)
    skel = Skeleton(nodes=nodes, edges=edges.reshape(-1, 2), root=int(index[union.root]))
    return render_preview(nodes, skel, path, panel_px, highlight=joints.xyz())
