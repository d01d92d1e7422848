"""Branch-node placement (skeleton.junctions) on sampled shapes with known answers."""
from __future__ import annotations

import numpy as np
import pytest

from skeleton.junctions import centre_junctions

from skeleton_shapes import capsule_union


def _y_over_a_ball(trunk_top: list[float]):
    """A Y: a trunk down the z axis and two arms up at 45°, meeting at the origin, with a
    ball of radius 25 mm (the deepest part of the shape) on the trunk 15 mm below the
    meeting point. The skeleton's branch node 0 is at the origin, the trunk's first nodes at
    z in `trunk_top`, then every 25 mm from z = −40.
    Returns points, labels (nearest node), nodes, edges, radii."""
    shape = [((0, 0, 0), (0, 0, -200), 12.0), ((0, 0, 0), (110, 0, 110), 10.0),
             ((0, 0, 0), (-110, 0, 110), 10.0), ((0, 0, -14.9), (0, 0, -15.1), 25.0)]
    pts = capsule_union(shape, 20000, seed=6)
    trunk = [[0, 0, z] for z in [*trunk_top, -40.0, -65.0, -90.0, -115.0, -140.0, -165.0, -190.0]]
    arms = [[s * d, 0, d] for s in (1, -1) for d in (20.0, 40.0, 60.0, 80.0, 100.0)]
    nodes = np.array([[0.0, 0.0, 0.0], *trunk, *arms])
    k = len(trunk)
    edges = [[0, 1]] + [[i, i + 1] for i in range(1, k)] + \
        [[a, a + 1] for s in (k + 1, k + 6) for a in range(s, s + 4)] + [[0, k + 1], [0, k + 6]]
    labels = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=2), axis=1)
    return pts, labels, nodes, np.array(edges), np.full(len(nodes), 12.0)


@pytest.mark.parametrize("trunk_top", [[-14.0], [-5.0, -14.0]])
def test_branch_node_moved_along_its_branch_takes_over_the_nodes_it_reaches(trunk_top):
    # the deepest sample near enough to the ball's centre is the node at z = -14 itself
    # (before: the branch node landed on it, an edge of length 0), or a sample 0.9 mm above
    # it past the node at z = -5 (before: an edge folded back up to z = -5, then down past
    # the branch node to a node 0.9 mm from it)
    pts, labels, nodes, edges, radii = _y_over_a_ball(trunk_top)
    new_labels, out, out_edges, out_radii = centre_junctions(pts, labels, nodes, edges, radii)
    deg = np.bincount(out_edges.ravel(), minlength=len(out))
    (b,) = np.nonzero(deg > 2)[0]
    assert np.linalg.norm(out[b] - [0, 0, -15]) < 2.0, out[b]
    lengths = np.linalg.norm(out[out_edges[:, 0]] - out[out_edges[:, 1]], axis=1)
    assert lengths.min() > 0.25 * radii[0], lengths.min()
    # the nodes it reached are merged into it, with their points; still one Y, a tree
    merged = np.arange(1 + len(trunk_top))
    assert len(out) == len(nodes) - len(trunk_top) and len(out_radii) == len(out)
    assert (new_labels[np.isin(labels, merged)] == b).all()
    assert len(out_edges) == len(out) - 1 and deg[b] == 3
    # the others keep their places and their points
    rest = np.arange(len(merged), len(nodes))
    assert np.array_equal(out[np.arange(len(out)) != b], nodes[rest])
    assert np.array_equal(np.unique(new_labels[np.isin(labels, rest)]), np.arange(1, len(out)))
