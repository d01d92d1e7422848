"""The body surface: a smooth union of round cones and ellipsoids, meshed by marching cubes.

Each body part is a signed-distance-like field (negative inside, mm):

* a round cone (tapered capsule, the convex hull of two spheres) around a bone, with the exact
  distance of Quilez, "Round cone - exact" (iquilezles.org/articles/distfunctions);
* an ellipsoid around a joint, with Quilez's bound ``k0 (k0 - 1) / k1`` (same article), which
  is exact on the surface and close to the distance near it.

The parts are joined with the polynomial smooth minimum of Quilez ("Smooth minimum",
iquilezles.org/articles/smin) with blend width ``k`` mm, so the joints get fillets instead of
creases; the zero level set is extracted with Lewiner marching cubes
(``skimage.measure.marching_cubes``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage import measure

from sim.figures.errors import FigureError

# A grid larger than this would need more than ~2 GB for the field and its temporaries.
MAX_VOXELS = 250_000_000
# Specks of marching-cubes debris up to this fraction of the vertices are dropped; a larger
# separate piece means the parts do not overlap, an error.
MAX_DROPPED = 0.001
# Field samples closer than this many voxels to the level set are pushed to it (see below).
NEAR_LEVEL = 0.02


@dataclass(frozen=True)
class RoundCone:
    """Tapered capsule between points ``a`` and ``b`` (mm) with radii ``ra`` and ``rb``.

    ``joint`` is the index of the joint whose frame carries the part (for skin weights).
    """

    a: np.ndarray
    b: np.ndarray
    ra: float
    rb: float
    joint: int

    def __post_init__(self) -> None:
        length = float(np.linalg.norm(self.b - self.a))
        if min(self.ra, self.rb) <= 0 or abs(self.ra - self.rb) >= length:
            raise FigureError(
                f"round cone on joint {self.joint}: radii {self.ra:.2f}, {self.rb:.2f} mm do not "
                f"fit a {length:.2f} mm bone (need positive radii differing by less than its length)"
            )

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of points ``p`` (N, 3), mm, negative inside."""
        ba = self.b - self.a
        l2 = float(ba @ ba)
        rr = self.ra - self.rb
        a2 = l2 - rr * rr
        pa = p - self.a
        y = pa @ ba
        z = y - l2
        x2 = np.sum((pa * l2 - y[:, None] * ba) ** 2, axis=1)
        y2 = y * y * l2
        z2 = z * z * l2
        k = np.sign(rr) * rr * rr * x2
        near_b = np.sign(z) * a2 * z2 > k
        near_a = np.sign(y) * a2 * y2 < k
        side = (np.sqrt(x2 * a2 / l2) + y * rr) / l2 - self.ra
        return np.where(
            near_b,
            np.sqrt(x2 + z2) / l2 - self.rb,
            np.where(near_a, np.sqrt(x2 + y2) / l2 - self.ra, side),
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box (lo (3,), hi (3,)) that holds the part, mm."""
        lo = np.minimum(self.a - self.ra, self.b - self.rb)
        hi = np.maximum(self.a + self.ra, self.b + self.rb)
        return lo, hi


@dataclass(frozen=True)
class Ellipsoid:
    """Ellipsoid with centre (3,), orientation (3, 3) (columns = its axes) and semi-axes (3,), mm."""

    centre: np.ndarray
    rotation: np.ndarray
    semi_axes: np.ndarray
    joint: int

    def __post_init__(self) -> None:
        if np.any(self.semi_axes <= 0):
            raise FigureError(f"ellipsoid on joint {self.joint}: semi-axes must be positive")

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed-distance bound (N,) of points ``p`` (N, 3), mm, negative inside."""
        q = (p - self.centre) @ self.rotation
        k0 = np.linalg.norm(q / self.semi_axes, axis=1)
        k1 = np.linalg.norm(q / self.semi_axes**2, axis=1)
        # At the centre both vanish; the centre is inside by the smallest semi-axis.
        safe = np.where(k1 > 0, k1, 1.0)
        return np.where(k1 > 0, k0 * (k0 - 1.0) / safe, -float(self.semi_axes.min()))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box (lo (3,), hi (3,)) that holds the part, mm."""
        half = np.sqrt(np.sum((self.rotation * self.semi_axes) ** 2, axis=1))
        return self.centre - half, self.centre + half


Part = RoundCone | Ellipsoid


def parts_bounds(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo (3,), hi (3,)), mm, of the union of ``parts`` (blend excluded)."""
    boxes = [p.bounds() for p in parts]
    return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)


def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum of two fields with blend width ``k`` mm (Quilez)."""
    h = np.clip(k - np.abs(a - b), 0.0, None) / k
    return np.minimum(a, b) - h * h * k * 0.25


def union_field(p: np.ndarray, parts: list[Part], blend_mm: float) -> np.ndarray:
    """Smooth-union field (N,) at points ``p`` (N, 3), mm, negative inside the body."""
    field = parts[0].sdf(p)
    for part in parts[1:]:
        field = smooth_min(field, part.sdf(p), blend_mm)
    return field


def mesh_parts(
    parts: list[Part], blend_mm: float, resolution_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Watertight triangle mesh of the smooth union of ``parts``.

    Each part is evaluated only in its own box grown by ``2 * blend_mm``: further out its
    distance exceeds the blend width, so it can change the field only where the field is
    already positive by more than ``blend_mm``, which leaves the zero level set untouched.

    Parameters
    ----------
    parts : list of RoundCone | Ellipsoid
        Body parts in mm, world frame.
    blend_mm : float
        Smooth-minimum blend width, mm.
    resolution_mm : float
        Marching-cubes voxel edge, mm.

    Returns
    -------
    vertices : ndarray, shape (V, 3), float64
        mm, world frame.
    faces : ndarray, shape (F, 3), int32
        Counter-clockwise seen from outside (normals point out). Only the largest connected
        component is kept.
    """
    if not np.isfinite(resolution_mm) or resolution_mm <= 0:
        raise FigureError(f"resolution_mm must be a positive number of mm, got {resolution_mm!r}")
    margin = 2.0 * blend_mm + 2.0 * resolution_mm
    lo, hi = parts_bounds(parts)
    lo = lo - margin
    shape = np.ceil((hi + margin - lo) / resolution_mm).astype(int) + 1
    if int(np.prod(shape)) > MAX_VOXELS:
        raise FigureError(
            f"resolution_mm={resolution_mm} needs a {shape.tolist()} grid "
            f"(> {MAX_VOXELS} voxels); use a coarser resolution"
        )
    field = np.full(tuple(shape), np.float32(margin), dtype=np.float32)
    for part in parts:
        plo, phi = part.bounds()
        i0 = np.clip(np.floor((plo - 2 * blend_mm - lo) / resolution_mm).astype(int), 0, shape)
        i1 = np.clip(np.ceil((phi + 2 * blend_mm - lo) / resolution_mm).astype(int) + 1, 0, shape)
        axes = [lo[d] + resolution_mm * np.arange(i0[d], i1[d]) for d in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        block = (slice(i0[0], i1[0]), slice(i0[1], i1[1]), slice(i0[2], i1[2]))
        current = field[block].reshape(-1).astype(np.float64)
        field[block] = smooth_min(current, part.sdf(grid), blend_mm).reshape(i1 - i0)
    # A sample on or next to the level set puts several marching-cubes vertices within
    # round-off of that grid point, where slivers of neighbouring cells then cross each
    # other; keeping samples NEAR_LEVEL voxels away from the level keeps vertices apart.
    near = np.abs(field) < NEAR_LEVEL * resolution_mm
    field[near] = np.where(field[near] < 0, -NEAR_LEVEL, NEAR_LEVEL) * np.float32(resolution_mm)
    verts, faces, _, _ = measure.marching_cubes(
        field, level=0.0, spacing=(resolution_mm,) * 3, allow_degenerate=False, method="lewiner"
    )
    verts = verts.astype(np.float64) + lo
    faces = faces.astype(np.int64)
    verts, faces = _largest_component(verts, faces)
    if _signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1]
    return verts, np.ascontiguousarray(faces, dtype=np.int32)


def _largest_component(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(verts)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    if count == 1:
        return verts, faces
    sizes = np.bincount(label, minlength=count)
    keep_label = int(np.argmax(sizes))
    if n - sizes[keep_label] > MAX_DROPPED * n:
        raise FigureError(
            f"the body falls apart into {count} pieces (largest {sizes[keep_label]} of {n} "
            "vertices): its parts do not overlap"
        )
    keep = label == keep_label
    remap = np.cumsum(keep) - 1
    kept_faces = faces[keep[faces[:, 0]]]
    return verts[keep], remap[kept_faces]


def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6.0)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals (V, 3) of a mesh with outward faces."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    face_n = np.cross(b - a, c - a)  # length = twice the area, so this weights by area
    normals = np.zeros_like(verts)
    for corner in range(3):
        for d in range(3):
            normals[:, d] += np.bincount(faces[:, corner], weights=face_n[:, d], minlength=len(verts))
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)
