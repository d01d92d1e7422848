"""k-nearest neighbourhoods and their local one-ring Delaunay triangulations.

Section 4.1 of the paper (after Cao et al. 2010): for each point p_i its k nearest
neighbours L_i (kd-tree), the tangent plane of L_i by PCA, L_i projected into it, and the
2D Delaunay triangulation D_i of the projection, of which only the one-ring of p_i (the
triangles incident to p_i) is kept. The global triangulation D is the union of the edges of
all the D_i; it need not be a 2-manifold.

The one-rings are computed for all points at once, without a per-point call to
`scipy.spatial.Delaunay`: with p_i at the origin of its tangent plane, a triangle
(p_i, a, b) of neighbours is Delaunay iff no other neighbour lies strictly inside its
circumcircle (the empty-circle property). For k ≤ 12 that is at most 66 candidate pairs
× 12 points per centre, evaluated in bulk. The Delaunay neighbours of p_i (those in some
empty-circle triangle) are then sorted by angle and consecutive ones joined into the fan,
which also resolves co-circular ties (a regular grid) into a consistent triangulation.

References
----------
Cao, J., Tagliasacchi, A., Olson, M., Zhang, H., Su, Z. "Point cloud skeletons via
Laplacian-based contraction", SMI 2010, section 3.
Boissonnat, J.-D., Cazals, F. "Smooth surface reconstruction via natural neighbour
interpolation of distance functions", 2002.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from skeleton.errors import InputError

#: Points processed per batch; bounds the (batch, pairs, k) in-circle array to ~25 MB.
_BATCH = 4096


def default_k(n: int) -> int:
    """The paper's neighbourhood size: k = 0.02 n, clamped to [8, 12]."""
    return int(min(12, max(8, round(0.02 * n))))


@dataclass(frozen=True)
class OneRings:
    """Local one-ring Delaunay triangulations of a point cloud, and the global graph D.

    Attributes
    ----------
    neighbours : (n, k) int64
        Indices of the k nearest neighbours of each point (itself excluded), nearest first.
    normals : (n, 3) float64
        Unit PCA normal of each neighbourhood (sign arbitrary).
    triangles : (T, 3) int64
        One-ring triangles (centre, a, b): row t belongs to the ring of point
        ``triangles[t, 0]``; a, b are consecutive Delaunay neighbours counter-clockwise in the
        centre's tangent plane.
    edges : (E, 2) int64
        Undirected edges of the global triangulation D (i < j, unique): every edge of every
        one-ring triangle, spokes and rim.
    """

    neighbours: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    edges: np.ndarray

    @property
    def n(self) -> int:
        return int(self.neighbours.shape[0])


def knn(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """k nearest neighbours of every point, itself excluded.

    Parameters
    ----------
    points : (n, 3) float64, mm. Must hold no duplicates (see `extract.deduplicate`).
    k : int, 1 ≤ k < n.

    Returns
    -------
    dist : (n, k) float64, mm, ascending.
    idx : (n, k) int64.
    """
    n = len(points)
    if not 1 <= k < n:
        raise InputError(f"neighbourhood: k={k} must be in [1, {n - 1}] for {n} points")
    dist, idx = cKDTree(points).query(points, k + 1, workers=-1)
    # Without duplicates the point itself is the unique nearest; drop it by identity, not by
    # position, so a tie at distance 0 cannot drop a real neighbour.
    own = idx == np.arange(n)[:, None]
    own[own.sum(1) == 0, -1] = True
    keep = ~own
    return (dist[keep].reshape(n, k), idx[keep].reshape(n, k).astype(np.int64))


def tangent_frames(points: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """PCA tangent frame of every neighbourhood (the point and its k neighbours).

    Returns
    -------
    frames : (n, 3, 3) float64
        Rows: first tangent axis, second tangent axis, normal (smallest-variance axis).
    """
    local = np.concatenate([points[:, None, :], points[neighbours]], axis=1)
    centred = local - local.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues; columns are eigenvectors
    return np.stack([vecs[:, :, 2], vecs[:, :, 1], vecs[:, :, 0]], axis=1)


def _one_ring_batch(uv: np.ndarray, rel_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangles of the origin among projected neighbours, for a batch of centres.

    Parameters
    ----------
    uv : (m, k, 2) float64
        Neighbours in the centre's tangent plane, centre at the origin.

    Returns
    -------
    centre, slot_a, slot_b : (T,) int64
        Batch row and neighbour slots (columns of `uv`) of each fan triangle.
    """
    m, k, _ = uv.shape
    ia, ib = np.triu_indices(k, 1)
    a, b = uv[:, ia], uv[:, ib]                                   # (m, P, 2)
    aa, bb = (a * a).sum(-1), (b * b).sum(-1)
    det = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]           # twice the signed area
    ok = np.abs(det) > 1e-9 * np.sqrt(aa * bb)
    safe = np.where(ok, det, 1.0)
    # Circumcentre of (0, a, b).
    cx = (b[..., 1] * aa - a[..., 1] * bb) / (2 * safe)
    cy = (a[..., 0] * bb - b[..., 0] * aa) / (2 * safe)
    r2 = cx * cx + cy * cy
    pp = (uv * uv).sum(-1)                                        # (m, k)
    # |p - c|^2 - r^2 = |p|^2 - 2 p.c ; negative means p is inside the circumcircle.
    power = pp[:, None, :] - 2 * (uv[:, None, :, 0] * cx[..., None] + uv[:, None, :, 1] * cy[..., None])
    slot = np.arange(k)
    own = (slot[None, :] == ia[:, None]) | (slot[None, :] == ib[:, None])  # (P, k)
    inside = (power < -rel_tol * r2[..., None]) & ~own[None]
    empty = ok & ~inside.any(-1)                                   # (m, P)
    is_nb = np.zeros((m, k), bool)
    rows, pairs = np.nonzero(empty)
    is_nb[rows, ia[pairs]] = True
    is_nb[rows, ib[pairs]] = True
    # Angular fan of the Delaunay neighbours.
    # Non-neighbours get an angle above π so they sort last.
    theta = np.where(is_nb, np.arctan2(uv[..., 1], uv[..., 0]), 4.0)
    order = np.argsort(theta, axis=1)
    th_sorted = np.take_along_axis(theta, order, 1)
    count = is_nb.sum(1)
    pos = np.arange(k)[None, :]
    nxt = np.where(pos + 1 < count[:, None], pos + 1, 0)
    th_next = np.take_along_axis(th_sorted, nxt, 1)
    wedge = np.mod(th_next - th_sorted, 2 * np.pi)
    # A wedge of π or more is the outside of a centre on the local hull, not a triangle.
    tri = (pos < count[:, None]) & (count[:, None] >= 2) & (wedge > 1e-12) & (wedge < np.pi - 1e-9)
    r, p = np.nonzero(tri)
    return r, order[r, p], order[r, nxt[r, p]]


def local_delaunay_one_rings(points: np.ndarray, k: int, rel_tol: float = 1e-9) -> OneRings:
    """Local one-ring Delaunay triangulations of every point and the global triangulation D.

    Parameters
    ----------
    points : (n, 3) float64, mm, finite, without duplicates.
    k : int
        Neighbourhood size (see `default_k`).
    rel_tol : float
        In-circle tolerance relative to the squared circumradius; a neighbour must be this
        far inside to invalidate a triangle (co-circular points do not).

    Returns
    -------
    OneRings
    """
    points = np.asarray(points, np.float64)
    n = len(points)
    _, nb = knn(points, k)
    frames = tangent_frames(points, nb)
    tris = []
    for s in range(0, n, _BATCH):
        e = min(n, s + _BATCH)
        rel = points[nb[s:e]] - points[s:e, None, :]                 # (m, k, 3)
        uv = np.einsum("mkj,mij->mki", rel, frames[s:e, :2, :])      # (m, k, 2)
        r, sa, sb = _one_ring_batch(uv, rel_tol)
        c = r + s
        tris.append(np.stack([c, nb[c, sa], nb[c, sb]], axis=1))
    triangles = np.concatenate(tris).astype(np.int64)
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.sort(e, axis=1)
    key = np.sort(e[:, 0] * n + e[:, 1])
    first = np.ones(len(key), bool)                # sort-based unique: 5x faster than np.unique here
    first[1:] = key[1:] != key[:-1]
    key = key[first]
    edges = np.stack([key // n, key % n], axis=1)
    return OneRings(neighbours=nb, normals=frames[:, 2, :].copy(), triangles=triangles, edges=edges)
