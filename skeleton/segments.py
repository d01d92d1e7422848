"""Segment mapping between two matched topological branches (section 5.4, Algorithm 6).

Both branches are walked from their matched parent end, and each node is given its distance
along the branch normalised to [0, 1]. The nodes of the mapping skeleton define thresholds
along the normalised branch; the other branch's segments are mapped onto the segment whose
thresholds cover them (Figure 5 of the paper). A segment thus maps onto one segment, and a
segment of the sparser branch receives a path of the denser one's segments.

Where the target of a transfer is sparser than the source (a stick skeleton under a
motion-capture one), the target is subdivided first (`subdivide`, the paper's Figure 8), so
that every source node has a target node to map onto and a source joint bends the target at
the same place.
"""
from __future__ import annotations

import numpy as np


def arc_positions(xyz: np.ndarray) -> np.ndarray:
    """Normalised distance along a polyline of each of its vertices: 0 at the first, 1 at the
    last (evenly spaced when the polyline has no length)."""
    seg = np.linalg.norm(np.diff(np.asarray(xyz, float), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return s / s[-1] if s[-1] > 0 else np.linspace(0.0, 1.0, len(s))


def map_segments(source_arcs: np.ndarray, dest_arcs: np.ndarray) -> np.ndarray:
    """Algorithm 6 (MapSegments): the source segment each destination segment maps onto.

    Parameters
    ----------
    source_arcs, dest_arcs : (n,) and (m,) float ndarray
        Sorted normalised arc positions of the two branches' nodes, each from 0 to 1.

    Returns
    -------
    (m − 1,) int ndarray
        For destination segment k (between dest nodes k and k + 1), the index l of the source
        segment (between source nodes l and l + 1) whose thresholds cover its midpoint.
    """
    source_arcs = np.asarray(source_arcs, float)
    mid = 0.5 * (np.asarray(dest_arcs, float)[:-1] + np.asarray(dest_arcs, float)[1:])
    return np.clip(np.searchsorted(source_arcs, mid, side="right") - 1, 0, len(source_arcs) - 2)


def subdivide(dest_arcs: np.ndarray, source_arcs: np.ndarray, min_gap: float = 0.02) -> np.ndarray:
    """Destination arc positions with a node added at every interior source node that has no
    destination node within `min_gap` (normalised) of it (the paper's Figure 8)."""
    dest = np.asarray(dest_arcs, float)
    add = [t for t in np.asarray(source_arcs, float)[1:-1] if np.min(np.abs(dest - t)) > min_gap]
    return np.sort(np.concatenate([dest, add])) if add else dest
