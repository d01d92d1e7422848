"""What stands in the simulated world: an object mesh with albedo, on a turntable disc.

Frames and units follow the project: world = turntable / marker-field frame, origin at the
turntable centre, z up, table top at z = 0, millimetres. The scene never moves; turning the
turntable moves the head around it (`rig.head.HeadGeometry.world_from_camera`).

Albedo is a Lambertian reflectance in [0, 1] for a monochrome camera: per object vertex
(interpolated over each triangle by the renderer) and, for the table, a constant or a function
of the table position (the printed marker field).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

#: Albedo over the table top: ``texture(x_mm, y_mm) -> albedo``, arrays of one shape, world
#: frame, values in [0, 1]. The marker-field work supplies one; `TableTexture` is the image form.
TableAlbedo = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class TableTexture:
    """A grey image printed on the table, sampled bilinearly.

    Attributes
    ----------
    image : (H, W) ndarray
        Albedo in [0, 1] (float) or 0–255 (uint8). Row 0 is at ``y = y_max`` (image rows run
        towards −y), column 0 at ``x = x_min``: the print seen from above with +x to the right.
    extent_mm : (x_min, x_max, y_min, y_max)
        World-frame rectangle covered by the image; pixel centres sit half a pixel inside it.
    outside : float
        Albedo of the table outside the printed rectangle.
    """

    image: np.ndarray
    extent_mm: tuple[float, float, float, float]
    outside: float = 0.5

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 2 or min(img.shape) < 1:
            raise ValueError(f"TableTexture: image must be 2-D (H, W), got shape {img.shape}")
        img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
        if not (np.all(np.isfinite(img)) and img.min() >= 0.0 and img.max() <= 1.0):
            raise ValueError("TableTexture: albedo values must lie in [0, 1]")
        x0, x1, y0, y1 = (float(v) for v in self.extent_mm)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"TableTexture: extent_mm {self.extent_mm} must be (x_min, x_max, y_min, y_max) "
                             "with x_max > x_min and y_max > y_min")
        if not 0.0 <= self.outside <= 1.0:
            raise ValueError(f"TableTexture: outside albedo {self.outside} is not in [0, 1]")
        object.__setattr__(self, "image", img)
        object.__setattr__(self, "extent_mm", (x0, x1, y0, y1))

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Albedo at world (x, y) in mm; float32 array of the inputs' shape."""
        x0, x1, y0, y1 = self.extent_mm
        h, w = self.image.shape
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        col = ((x - x0) / (x1 - x0) * w - 0.5).astype(np.float32)
        row = ((y1 - y) / (y1 - y0) * h - 0.5).astype(np.float32)
        flat_c, flat_r = col.reshape(1, -1), row.reshape(1, -1)
        out = cv2.remap(self.image, flat_c, flat_r, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=float(self.outside))
        return out.reshape(x.shape)


@dataclass
class Scene:
    """An object mesh standing on a turntable disc.

    Attributes
    ----------
    vertices : (V, 3) float64
        Object vertices, world frame, mm. May be empty (a bare table, e.g. for calibration).
    faces : (F, 3) int32
        Triangles as vertex indices.
    albedo : (V,) float64
        Per-vertex albedo in [0, 1].
    table_radius_mm : float or None
        Radius of the table disc at z = 0; None for no table.
    table_albedo : float
        Albedo of the table where `table_texture` does not say otherwise.
    table_texture : callable or None
        ``f(x_mm, y_mm) -> albedo`` over the table top (a `TableTexture` or the marker field).
    """

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    table_radius_mm: float | None = 200.0
    table_albedo: float = 0.5
    table_texture: TableAlbedo | None = None
    _raycaster: object = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, np.float64).reshape(-1, 3) if np.size(self.vertices) == 0 \
            else np.asarray(self.vertices, np.float64)
        f = np.asarray(self.faces).reshape(-1, 3) if np.size(self.faces) == 0 else np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Scene: vertices must be (V, 3), got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("Scene: vertices contain NaN or infinity")
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"Scene: faces must be (F, 3) integers, got shape {f.shape} dtype {f.dtype}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"Scene: faces index vertices outside [0, {len(v)})")
        a = np.broadcast_to(np.asarray(self.albedo, np.float64), (len(v),)).copy() \
            if np.ndim(self.albedo) == 0 else np.asarray(self.albedo, np.float64)
        if a.shape != (len(v),):
            raise ValueError(f"Scene: albedo must be (V,) = ({len(v)},), got shape {a.shape}")
        if a.size and not (np.all(np.isfinite(a)) and a.min() >= 0.0 and a.max() <= 1.0):
            raise ValueError("Scene: albedo values must lie in [0, 1]")
        if self.table_radius_mm is not None and not self.table_radius_mm > 0:
            raise ValueError(f"Scene: table_radius_mm {self.table_radius_mm} must be > 0 or None")
        if not 0.0 <= self.table_albedo <= 1.0:
            raise ValueError(f"Scene: table_albedo {self.table_albedo} is not in [0, 1]")
        self.vertices, self.faces, self.albedo = v, f.astype(np.int32), a

    # -- builders ----------------------------------------------------------------------------

    @staticmethod
    def from_arrays(vertices: np.ndarray, faces: np.ndarray, albedo: np.ndarray | float | None = None,
                    *, constant_albedo: float = 0.8, **table: object) -> "Scene":
        """A scene from mesh arrays (mm, world frame); `albedo` per vertex, a constant, or
        None for `constant_albedo`. Table keywords as in `Scene`."""
        return Scene(vertices, faces, constant_albedo if albedo is None else albedo, **table)

    @staticmethod
    def from_open3d(mesh, *, constant_albedo: float = 0.8, **table: object) -> "Scene":
        """A scene from an `open3d.geometry.TriangleMesh` (mm). Vertex colours, when present,
        become grey albedo (mean of R, G, B); otherwise every vertex gets `constant_albedo`."""
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.triangles, np.int32)
        albedo: np.ndarray | float = constant_albedo
        if mesh.has_vertex_colors():
            albedo = np.clip(np.asarray(mesh.vertex_colors, np.float64).mean(axis=1), 0.0, 1.0)
        return Scene(v, f, albedo, **table)

    @staticmethod
    def from_mesh_file(path: str | Path, *, constant_albedo: float = 0.8, **table: object) -> "Scene":
        """A scene from a PLY / OBJ mesh file in mm (read with open3d)."""
        import open3d as o3d

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"Scene: mesh file {path} does not exist")
        mesh = o3d.io.read_triangle_mesh(str(path))
        if len(mesh.triangles) == 0:
            raise ValueError(f"Scene: {path} holds no triangles (is it a triangle mesh in PLY/OBJ?)")
        return Scene.from_open3d(mesh, constant_albedo=constant_albedo, **table)

    # -- queries used by the renderer ---------------------------------------------------------

    def table_albedo_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Table albedo at world (x, y) mm; float32 array of the inputs' shape."""
        if self.table_texture is None:
            return np.full(np.shape(x), self.table_albedo, np.float32)
        a = np.asarray(self.table_texture(x, y), np.float32)
        if a.shape != np.shape(x):
            raise ValueError(f"Scene: table_texture returned shape {a.shape} for inputs of shape {np.shape(x)}")
        return a

    def table_mesh(self, max_chord_error_mm: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """The table disc as triangles: a Delaunay triangulation of a coarse square grid
        inside a rim polygon whose chords stay within `max_chord_error_mm` of the circle.

        Not a fan from the centre: thousands of slivers meeting at one point give a ray
        caster's bounding-volume hierarchy nothing to separate (a table-filling view cast
        ~5x slower that way). Returns (vertices (N, 3) float64 at z = 0, faces (M, 3) int32);
        empty for no table."""
        if self.table_radius_mm is None:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
        from scipy.spatial import Delaunay

        r = self.table_radius_mm
        # Sagitta of a chord spanning angle a: r (1 - cos(a/2)) <= error.
        n = max(16, int(np.ceil(np.pi / np.arccos(max(0.0, 1.0 - max_chord_error_mm / r)))))
        a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        rim = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        step = r / 40.0
        g = np.arange(-r, r + step, step)
        gx, gy = np.meshgrid(g, g)
        grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
        grid = grid[np.hypot(grid[:, 0], grid[:, 1]) < r - 0.5 * step]
        xy = np.vstack([rim, grid])
        faces = Delaunay(xy).simplices.astype(np.int32)
        return np.column_stack([xy, np.zeros(len(xy))]), faces

    def raycaster(self):
        """The open3d `RaycastingScene` of object (geometry id 0, when present) and table,
        built once per scene. Returns (scene, object_id or None, table_id or None)."""
        if self._raycaster is None:
            import open3d as o3d

            rs = o3d.t.geometry.RaycastingScene()
            obj_id = table_id = None
            if len(self.faces):
                obj_id = rs.add_triangles(self.vertices.astype(np.float32), self.faces.astype(np.uint32))
            tv, tf = self.table_mesh()
            if len(tf):
                table_id = rs.add_triangles(tv.astype(np.float32), tf.astype(np.uint32))
            self._raycaster = (rs, obj_id, table_id)
        return self._raycaster
