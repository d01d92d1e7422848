"""Skin weights: nearest-bone weights with smooth falloff, and linear blend skinning.

`bone_weights` is the fallback of the skinning-weight transfer wherever the reliability
condition fails (a surface point that the skeleton cannot see), and the default binding of a
scanned mesh to its extracted skeleton. Each vertex is bound to the bones nearest to it, with
weights falling off as a Gaussian of how much farther than the nearest bone each one is, so
that weights blend over a band of about `falloff` × the local radius around each joint.
"""
from __future__ import annotations

import numpy as np


def segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (P, S) from points to segments a→b, and the parameter t ∈ [0, 1] of the
    closest point on each segment."""
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(-1) / L2, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1), t


def bone_weights(vertices: np.ndarray, heads: np.ndarray, tails: np.ndarray, *,
                 falloff: float = 0.5, k: int = 4, chunk: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Up to `k` bones per vertex, weighted by distance to the bone segments.

    Parameters
    ----------
    vertices : (V, 3) float ndarray, mm
    heads, tails : (B, 3) float ndarray
        Bone segments, mm.
    falloff : float
        Width of the blend, relative to the vertex's distance to its nearest bone (its local
        radius): w_b = exp(-½ ((d_b − d_min) / (falloff · d_min))²).

    Returns
    -------
    indices : (V, k) int ndarray
        Bone indices, strongest first.
    weights : (V, k) float ndarray
        Weights, rows summing to 1.
    """
    V = len(vertices)
    k = min(k, len(heads))
    idx = np.empty((V, k), int)
    wts = np.empty((V, k))
    for s in range(0, V, chunk):
        d, _ = segment_distances(vertices[s:s + chunk], heads, tails)
        dmin = d.min(axis=1, keepdims=True)
        width = np.maximum(falloff * dmin, 1e-6)
        w = np.exp(-0.5 * ((d - dmin) / width) ** 2)
        top = np.argsort(-w, axis=1)[:, :k]
        tw = np.take_along_axis(w, top, axis=1)
        idx[s:s + chunk], wts[s:s + chunk] = top, tw / tw.sum(axis=1, keepdims=True)
    return idx, wts


def skin(vertices: np.ndarray, rest_joints: np.ndarray, rotations: np.ndarray,
         positions: np.ndarray, indices: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Linear blend skinning: (V, 3) posed vertices from joints' global rotations (J, 3, 3)
    relative to rest, their rest and posed positions (J, 3), and (V, k) bindings."""
    out = np.zeros_like(vertices)
    for c in range(indices.shape[1]):
        j = indices[:, c]
        moved = np.einsum("vij,vj->vi", rotations[j], vertices - rest_joints[j]) + positions[j]
        out += weights[:, c:c + 1] * moved
    return out
