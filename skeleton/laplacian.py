"""Cotangent Laplacian of a point cloud assembled from its local one-ring triangulations.

Row i is built from the one-ring of p_i alone (Cao et al. 2010, eq. 3): for an edge
(p_i, p_j) of that ring, L_ij = cot α_ij + cot β_ij, the cotangents of the angles opposite
the edge in the two ring triangles sharing it (one only on a ring's boundary), and
L_ii = -Σ_j L_ij. The rings of neighbouring points need not agree, so L is not symmetric.
The angles are measured at the current 3D positions while the connectivity stays that of
the input, as Au et al. (2008) do during contraction.

References
----------
Au, O. K.-C., Tai, C.-L., Chu, H.-K., Cohen-Or, D., Lee, T.-Y. "Skeleton extraction by
mesh contraction", SIGGRAPH 2008, section 4.1.
Cao et al., "Point cloud skeletons via Laplacian-based contraction", SMI 2010.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

#: Upper bound of a single cotangent (angles below ≈ 5.7°). Contracted rings degenerate
#: into slivers along the curves whose cotangents diverge; unbounded (or bounded at 10⁴)
#: they make the curves themselves stiff and limbs shrink lengthwise into the body.
COT_BOUND = 10.0
#: Lower bound of a single cotangent. Negative cotangents (obtuse angles) break the
#: maximum principle and let points overshoot during contraction; a Delaunay edge has
#: cot α + cot β ≥ 0 anyway, so flooring each term changes little.
COT_FLOOR = 1.0e-6


def _cot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """cot of the angle between row vectors u and v, (T, 3) → (T,), bounded."""
    dot = (u * v).sum(1)
    cross = np.linalg.norm(np.cross(u, v), axis=1)
    scale = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
    cot = dot / np.maximum(cross, 1e-12 * np.maximum(scale, 1e-300))
    # Not exactly 0: an exact zero would drop out of the sparse pattern and force a new
    # symbolic factorisation in every contraction step.
    return np.clip(cot, COT_FLOOR, COT_BOUND)


def cotangent_laplacian(positions: np.ndarray, triangles: np.ndarray) -> sp.csr_matrix:
    """Point-cloud cotangent Laplacian.

    Parameters
    ----------
    positions : (n, 3) float64, mm
        Current positions.
    triangles : (T, 3) int64
        One-ring triangles (centre, a, b), see `neighbourhood.OneRings`.

    Returns
    -------
    L : (n, n) scipy.sparse.csr_matrix, float64, dimensionless
        Rows sum to zero; off-diagonal L_ij = cot α + cot β.
    """
    n = len(positions)
    c, a, b = triangles.T
    pc, pa, pb = positions[c], positions[a], positions[b]
    cot_at_b = _cot(pc - pb, pa - pb)   # opposite edge (c, a)
    cot_at_a = _cot(pc - pa, pb - pa)   # opposite edge (c, b)
    rows = np.concatenate([c, c])
    cols = np.concatenate([a, b])
    w = np.concatenate([cot_at_b, cot_at_a])
    off = sp.csr_matrix((w, (rows, cols)), shape=(n, n))   # duplicates are summed
    diag = np.asarray(off.sum(axis=1)).ravel()
    return (off - sp.diags(diag)).tocsr()


def one_ring_areas(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area of each point's one-ring at the current positions.

    Returns
    -------
    areas : (n,) float64, mm²
    """
    c, a, b = triangles.T
    tri = 0.5 * np.linalg.norm(np.cross(positions[a] - positions[c], positions[b] - positions[c]), axis=1)
    return np.bincount(c, weights=tri, minlength=len(positions))
