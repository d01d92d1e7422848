"""Where limbs end: end nodes moved from the middle of their points to the end of the limb.

Part of step 3 of `skeleton.simplification` (its docstring tells the whole pipeline).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from skeleton.simplification import adjacency_sets


def refine_ends(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
                radii: np.ndarray, surface_edges: np.ndarray | None = None) -> np.ndarray:
    """Put each end node one local radius below the tip of its branch.

    An end node centred on its own points sits at their mean position along the branch,
    short of the end by about half its extent. The end of a limb (the centre of its end cap,
    where a rig puts the end joint) lies one cap radius ρ below the tip of the surface: the
    tip is found among the points of the end node and its neighbour that lie within r/2 of
    the branch axis (r the larger radius of the two, as a small node at the very tip holds
    few points; the 90th percentile of their distance along the axis, robust to noise), ρ
    is fitted to the points of the cap (lateral² = 2ρδ − δ² at
    depth δ < r below the tip, least squares, clamped to [r/4, r]), and the node is moved
    along the axis to tip − ρ. The axis points from the end node to the tip: the point of
    the end node and its neighbour farthest along the surface graph D (`surface_edges`)
    from the neighbour's points, or without D the point farthest in space from the node
    ≈ 2 r back along the branch. Along the surface a foot bent at the ankle is followed to
    the toe even when the shin slopes back towards the heel (a crouch), where the heel is
    the farther in space. Moves of more than 4 r are not made: a foot whose instep a hole
    took collapses, ankle to toes, into one end node near the ankle, 3 r short of its tip
    (the T-posed humanoid with 10 % missing: a 23 mm move at r = 8.5 mm, 2.7 r; the end was
    9 % of the height off with a limit of 2 r). Elsewhere on the bench's figures ends move
    up to 1.5 r.

    Parameters
    ----------
    points : (n, 3) mm ; labels : (n,) node of each point ; nodes : (N, 3) mm ;
    edges : (E, 2) ; radii : (N,) mm
    surface_edges : (F, 2) int64, optional, edges of D over `points`

    Returns
    -------
    nodes : (N, 3) mm, end nodes moved
    """
    adj = adjacency_sets(len(nodes), edges)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(nodes) + 1))
    out = nodes.copy()
    for e in [v for v in range(len(nodes)) if len(adj[v]) == 1]:
        prev, cur, dist = e, next(iter(adj[e])), 0.0
        first = cur
        # a small node at the very tip holds few points and has a small radius; its
        # neighbour sees the same cross-section
        r = float(max(radii[e], radii[first]))
        while True:
            dist += float(np.linalg.norm(nodes[cur] - nodes[prev]))
            if dist >= 2 * r or len(adj[cur]) != 2:
                break
            nxt = [x for x in adj[cur] if x != prev][0]
            prev, cur = cur, nxt
        ids = np.concatenate([order[bounds[v]:bounds[v + 1]] for v in (e, first)])
        if not r > 0 or len(ids) == 0:
            continue
        # the tip is the point farthest from the branch behind the end (a foot bent at
        # the ankle points along the foot, not along the shin)
        if surface_edges is not None:
            far = points[_geodesic_tip(points, surface_edges, ids, order[bounds[first]:bounds[first + 1]])]
        else:
            far = points[ids[np.argmax(np.linalg.norm(points[ids] - nodes[cur], axis=1))]]
        axis = far - nodes[e]
        if np.linalg.norm(axis) == 0:
            continue
        axis /= np.linalg.norm(axis)
        rel = points[ids] - nodes[e]
        along = rel @ axis
        lateral = np.linalg.norm(rel - along[:, None] * axis, axis=1)
        near = along[(lateral < 0.5 * r) & (along > 0)]
        if len(near) < 3:
            continue
        apex = float(np.percentile(near, 90))
        # radius of curvature of the tip: lateral² = 2 ρ δ − δ² at depth δ below the apex
        depth = apex - along
        cap = (depth > 0) & (depth < r)
        if cap.sum() >= 6:
            dd, ll = depth[cap], lateral[cap]
            rho = float((dd * (ll * ll + dd * dd)).sum() / (2 * (dd * dd).sum()))
            rho = min(max(rho, 0.25 * r), r)
        else:
            rho = r
        shift = apex - rho
        if abs(shift) <= 4 * r:
            out[e] = nodes[e] + shift * axis
    return out


def _geodesic_tip(points: np.ndarray, surface_edges: np.ndarray, region: np.ndarray,
                  sources: np.ndarray) -> int:
    """Point of `region` farthest along D (within the region) from any of `sources`."""
    local = np.full(len(points), -1, np.int64)
    local[region] = np.arange(len(region))
    e = local[surface_edges]
    e = e[(e >= 0).all(1)]
    w = np.linalg.norm(points[region[e[:, 0]]] - points[region[e[:, 1]]], axis=1)
    g = sp.csr_matrix((np.maximum(w, 1e-9), (e[:, 0], e[:, 1])), shape=(len(region),) * 2)
    d = dijkstra(g, directed=False, indices=local[sources], min_only=True)
    d[~np.isfinite(d)] = -1.0
    return int(region[int(np.argmax(d))])
