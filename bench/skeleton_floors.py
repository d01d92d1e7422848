"""Geometric floors of the skeleton benchmark: where a curve skeleton of the figure's surface
lies even when it is extracted perfectly, so that the benchmark can tell the extraction's
misses from the figure's.

The ground truth of `sim.figures` is an animation rig: joints and bones that are not always
on the medial axis of the surface around them, and ends at tips that a hole can take away.
Each function here measures, on the figure's own mesh or on the cloud, one place a curve
skeleton is expected instead:

- `medial_junctions`: the medial junction at each true branch joint;
- `retreated_tips`: each true end moved back along its bone by as much as the cloud's tip
  of that limb lies behind the whole surface's (a hole that took the tip).

All positions are mm in the figure's (world) frame.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from sim.figures import sample_cloud

#: Points of the dense noiseless sample of the mesh that stands for the whole surface.
DENSE_POINTS = 200000


def dense_surface(fig, n: int = DENSE_POINTS, seed: int = 0) -> cKDTree:
    """A kd-tree over n noiseless points sampled uniformly from the figure's mesh, mm."""
    return cKDTree(sample_cloud(fig, n, seed=seed)[0])


def true_graph(fig) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth's edges (the bones and the pose's loop-closing edges) and the
    degree of each joint in them."""
    gt_edges = np.array(list(fig.bones) + list(fig.extra_edges))
    return gt_edges, np.bincount(gt_edges.ravel(), minlength=len(fig.joints))


def medial_junctions(fig, surface: cKDTree) -> dict[str, np.ndarray]:
    """The medial junction of the figure's mesh at each true branch joint, mm:
    `skeleton.junctions.ball_centre` (the estimator that places our branch nodes) on the
    dense surface, started at the joint with its depth (distance to the 4th nearest point)
    as the window. Joints without a junction ball of their own are left out."""
    from skeleton.junctions import ball_centre
    _, gdeg = true_graph(fig)
    out = {}
    for j in np.nonzero(gdeg > 2)[0]:
        joint = fig.joints[j]
        centre = ball_centre(surface, joint, float(surface.query(joint, 4)[0][-1]))
        if centre is not None:
            out[fig.joint_names[j]] = centre
    return out


def retreated_tips(fig, points: np.ndarray, surface: cKDTree) -> dict[str, np.ndarray]:
    """Each true end moved back along its bone by the tip's retreat in this cloud, mm.

    The tip of a limb is the farthest projection onto its end bone (parent joint to end
    joint) of the points within 1.5 x the larger joint radius of that bone. Its retreat is
    how far the cloud's tip lies behind the dense surface's, at least 0: what a hole took
    from the end of the limb. A skeleton end of this cloud can be expected near the
    retreated tip, not nearer the true end."""
    cloud = cKDTree(points)
    gt_edges, gdeg = true_graph(fig)
    out = {}
    for j in np.nonzero(gdeg == 1)[0]:
        p = int(next(a if b == j else b for a, b in gt_edges if j in (a, b)))
        base, end = fig.joints[p], fig.joints[j]
        length = float(np.linalg.norm(end - base))
        axis = (end - base) / length
        reach = 1.5 * max(fig.joint_radii[p], fig.joint_radii[j])
        centre, radius = 0.5 * (base + end), 0.5 * length + reach

        def tip(tree: cKDTree) -> float | None:
            near = tree.data[tree.query_ball_point(centre, radius)]
            t = np.clip((near - base) @ axis, 0.0, length)
            off = np.linalg.norm(near - base - t[:, None] * axis, axis=1)
            along = (near - base)[off <= reach] @ axis
            return float(along.max()) if len(along) else None

        whole, here = tip(surface), tip(cloud)
        retreat = 0.0 if whole is None else max(0.0, whole - (here if here is not None else 0.0))
        out[fig.joint_names[j]] = end - min(retreat, length) * axis
    return out
