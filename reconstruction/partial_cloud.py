"""One view's triangulated cloud on disk: a binary PLY that keeps everything the merge needs.

Besides x, y, z, normals and colours (which any PLY reader shows), each vertex carries the
decoder's ``quality``, the triangulation's ``reproj_px`` and the camera pixel ``px``, ``py``
it came from, written with open3d's tensor point cloud (custom vertex attributes). The cloud
stays in the frame it was triangulated in (normally the camera's); the view's pose says where
that frame is, so a better pose later needs no rewrite of the points.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from reconstruction.errors import ReconstructionError
from reconstruction.triangulate import TriangulatedCloud


def save_partial(path: str | Path, cloud: TriangulatedCloud) -> Path:
    """Write `cloud` (any frame; a camera-frame cloud is what `load_partial` assumes) as PLY.

    Colours are stored as 8-bit RGB, so they come back quantised to 1/255.
    """
    import open3d as o3d

    path = Path(path)
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(cloud.points, np.float64)))
    pc.point.normals = o3d.core.Tensor(np.ascontiguousarray(cloud.normals, np.float64))
    pc.point.colors = o3d.core.Tensor(np.clip(np.rint(cloud.colours * 255), 0, 255).astype(np.uint8))
    pc.point.quality = o3d.core.Tensor(cloud.quality.astype(np.float32).reshape(-1, 1))
    pc.point.reproj_px = o3d.core.Tensor(cloud.reproj_px.astype(np.float32).reshape(-1, 1))
    pc.point.px = o3d.core.Tensor(cloud.pixels[:, :1].astype(np.int32))
    pc.point.py = o3d.core.Tensor(cloud.pixels[:, 1:2].astype(np.int32))
    if not o3d.t.io.write_point_cloud(str(path), pc, write_ascii=False):
        raise ReconstructionError(f"{path}: could not write the partial cloud")
    return path


def load_partial(path: str | Path, frame: str = "camera") -> TriangulatedCloud:
    """Read a cloud written by `save_partial`; `frame` names the frame it was saved in (its
    sensor is taken at that frame's origin)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise ReconstructionError(f"{path}: no partial cloud there")
    pc = o3d.t.io.read_point_cloud(str(path))
    attrs = pc.point
    missing = [k for k in ("positions", "normals", "colors", "quality", "reproj_px", "px", "py")
               if k not in attrs]
    if missing:
        raise ReconstructionError(f"{path}: not a scanrig partial cloud (lacks {', '.join(missing)})")
    n = len(attrs.positions)
    return TriangulatedCloud(
        attrs.positions.numpy().astype(np.float64), attrs.normals.numpy().astype(np.float64),
        attrs.colors.numpy().astype(np.float32) / 255.0, attrs.quality.numpy().reshape(n).astype(np.float32),
        attrs.reproj_px.numpy().reshape(n).astype(np.float32),
        np.concatenate([attrs.px.numpy(), attrs.py.numpy()], axis=1).astype(np.int32), frame)
