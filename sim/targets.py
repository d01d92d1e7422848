"""Simple test targets for the simulator, shared by tests and benchmarks."""
from __future__ import annotations

from pathlib import Path

import numpy as np

#: Albedos from dark to saturating, for HDR scenes.
HDR_ALBEDOS = (0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.85, 1.0)


def stripe_plane(path: str | Path, albedos=HDR_ALBEDOS, size_mm: float = 160.0, yaw_deg: float = 20.0) -> None:
    """A square plane through the sphere centre (z = 150 mm), vertical, turned `yaw_deg`
    about z from facing +x, in vertical stripes of the given albedos (vertices duplicated at
    stripe edges so the steps are sharp); written as PLY with grey vertex colours."""
    import open3d as o3d

    k = len(albedos)
    verts, faces, grey = [], [], []
    ys0 = np.linspace(-size_mm / 2, size_mm / 2, k + 1)
    zs = np.linspace(150 - size_mm / 2, 150 + size_mm / 2, 17)
    for i, a in enumerate(albedos):
        ys = np.linspace(ys0[i], ys0[i + 1], 5)
        Y, Z = np.meshgrid(ys, zs)
        base = len(verts)
        verts += [(0.0, y, z) for y, z in zip(Y.ravel(), Z.ravel())]
        grey += [a] * Y.size
        nc = len(ys)
        r, c = np.mgrid[: len(zs) - 1, : nc - 1]
        i0 = (base + r * nc + c).ravel()
        faces += list(zip(i0, i0 + 1, i0 + nc)) + list(zip(i0 + 1, i0 + nc + 1, i0 + nc))
    t = np.radians(yaw_deg)
    R = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(verts) @ R.T),
                                     o3d.utility.Vector3iVector(np.array(faces, np.int32)))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(np.array(grey)[:, None], 3, axis=1))
    if not o3d.io.write_triangle_mesh(str(path), mesh):
        raise OSError(f"cannot write {path}")
