"""End placement (skeleton.ends.refine_ends) on sampled capsules with hand-made skeletons."""
from __future__ import annotations

import numpy as np

from skeleton.ends import refine_ends
from skeleton.neighbourhood import local_delaunay_one_rings

from skeleton_shapes import capsule_union


def _path(points: np.ndarray, nodes: np.ndarray, labels: np.ndarray, r: float):
    edges = np.array([[i, i + 1] for i in range(len(nodes) - 1)])
    rings = local_delaunay_one_rings(points, 10)
    return edges, np.full(len(nodes), r), rings.edges, rings.normals


def test_an_end_node_off_the_limbs_axis_ends_at_the_centre_of_the_cap():
    # A tube of radius 10 whose round tip is centred at (0, 0, 100); the end node holds the
    # points above z = 80 but sits 6 mm off the axis (as a small node on one side of a head
    # does). Moving it along the tip direction only keeps it 6 mm off; the normal lines of
    # the cap meet at the cap's centre.
    pts = capsule_union([((0, 0, 0), (0, 0, 100), 10.0)], 4000, seed=2)
    zs = np.array([10.0, 30.0, 50.0, 70.0, 90.0])
    labels = np.clip(np.round((pts[:, 2] - 10) / 20), 0, 4).astype(np.int64)
    nodes = np.column_stack([np.zeros(5), np.zeros(5), zs])
    nodes[4] = (6.0, 0.0, 90.0)
    edges, radii, surface, normals = _path(pts, nodes, labels, 10.0)
    out = refine_ends(pts, labels, nodes, edges, radii, surface, normals)
    assert np.linalg.norm(out[4] - (0, 0, 100)) < 1.0
    assert np.linalg.norm(out[0] - (0, 0, 0)) < 1.0         # the other end, on axis already
    assert np.array_equal(out[1:4], nodes[1:4])


def test_a_bent_foot_is_followed_to_its_toe_when_two_nodes_lie_side_by_side_over_it():
    # A shin (0,0,80)–(0,0,10) and a foot (0,0,10)–(0,−25,10), radius 6. The collapse left
    # the end node and its neighbour side by side over the whole foot (its x > 0 and x < 0
    # halves). Farthest along the surface from the neighbour's points is anywhere on the
    # end's own half; farthest from the shin 2 r back is the toe.
    pts = capsule_union([((0, 0, 80), (0, 0, 10), 6.0), ((0, 0, 10), (0, -25, 10), 6.0)], 4000, seed=3)
    foot = pts[:, 2] < 17
    labels = np.where(foot, np.where(pts[:, 0] > 0, 0, 1),
                      2 + np.clip(np.round((pts[:, 2] - 25) / 15), 0, 3)).astype(np.int64)
    nodes = np.array([pts[labels == v].mean(0) for v in range(6)])
    edges, radii, surface, normals = _path(pts, nodes, labels, 6.0)
    out = refine_ends(pts, labels, nodes, edges, radii, surface, normals)
    assert np.linalg.norm(out[0] - (0, -25, 10)) < 1.5


def test_an_end_node_already_at_the_tip_takes_the_limbs_axis_from_further_back():
    # A tube of radius 10 whose round tip is centred at (0, 0, 100); a small end node holds
    # the points of the cap above z = 104 on one side (x > 3), its neighbour the rest of the
    # top. The tip is then ~ 6 mm from the end node, across the limb: an axis from the end
    # node to the tip leans ~ 45 degrees, its cap takes the tube's side and the end lands
    # 2-3 mm below the cap's centre; taken from the node 2 r back, the axis is the tube's.
    pts = capsule_union([((0, 0, 0), (0, 0, 100), 10.0)], 4000, seed=1)
    labels = np.clip(np.round((pts[:, 2] - 10) / 20), 0, 4).astype(np.int64)
    small = (pts[:, 2] > 104) & (pts[:, 0] > 3)
    labels[small] = 5
    nodes = np.vstack([np.column_stack([np.zeros(5), np.zeros(5), [10.0, 30.0, 50.0, 70.0, 90.0]]),
                       pts[small].mean(0)])
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    radii = np.array([10.0, 10.0, 10.0, 10.0, 10.0, 4.0])
    rings = local_delaunay_one_rings(pts, 10)
    out = refine_ends(pts, labels, nodes, edges, radii, rings.edges, rings.normals)
    assert np.linalg.norm(out[5] - (0, 0, 100)) < 1.0
