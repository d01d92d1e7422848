"""End placement (skeleton.ends.refine_ends) on sampled capsules with hand-made skeletons."""
from __future__ import annotations

import numpy as np

from skeleton.ends import _geodesic_tip, refine_ends
from skeleton.neighbourhood import local_delaunay_one_rings

from skeleton_shapes import capsule_union, end_gap, figure_skeleton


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


def _two_way_graph(length_b: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on two paths from a source at the origin: a straight one 40 mm along +x in
    0.5 mm steps, and one of 100 steps that zigzags in the y–z plane for `length_b` mm
    along the path while getting only 25 mm away in space. Returns the points and D's edges."""
    a = np.column_stack([np.arange(1, 81) * 0.5, np.zeros(80), np.zeros(80)])
    step, rise = length_b / 100, 0.25                    # along the path, and along y
    side = np.sqrt(step * step - rise * rise)            # zigzag across y, along z
    k = np.arange(1, 101)
    b = np.column_stack([np.zeros(100), rise * k, side * (k % 2)])
    points = np.vstack([np.zeros((1, 3)), a, b])
    ia, ib = 1 + np.arange(80), 81 + np.arange(100)
    edges = np.vstack([np.column_stack([np.r_[0, ia[:-1]], ia]), np.column_stack([np.r_[0, ib[:-1]], ib])])
    return points, edges


def test_of_two_tips_equally_far_along_the_surface_the_one_farther_in_space_is_taken():
    # A head's dome and its snout lie at the same surface distance from the neck (0.2 %
    # apart on the noisy dog, seed 6); the snout sticks out farther. A tip clearly farther
    # along the surface (5 %: a bent foot's toe beyond its heel) is still taken.
    for length_b, tip in ((40.2, (40.0, 0.0, 0.0)), (42.0, None)):
        points, edges = _two_way_graph(length_b)
        everything = np.arange(len(points))
        got = _geodesic_tip(points, edges, everything, np.array([0]), everything[1:], np.zeros(3))
        if tip is None:
            assert got == len(points) - 1                  # the zigzag's far end
        else:
            assert np.allclose(points[got], tip)


def test_an_end_left_on_a_spur_of_the_surface_is_placed_from_the_first_node_holding_the_tip():
    # crouch with 0.3 % noise, seed 67: the head's branch ended in two nodes on the face (1
    # and 28 points, radii 2.3 and 3.2 mm) beyond the node holding the top of the head (412
    # points); the end was placed from those two nodes' points and radii, 4.5 % of the height
    # from the head's end. Here a tube of radius 10 whose round tip is centred at (0, 0, 100)
    # ends in a spur of two nodes on its side (2 and 1 of its points, radii 3 and 2.5): the end
    # goes to the cap's centre, placed from the node that holds the tip's points
    pts = capsule_union([((0, 0, 0), (0, 0, 100), 10.0)], 4000, seed=2)
    labels = np.clip(np.round((pts[:, 2] - 10) / 20), 0, 4).astype(np.int64)
    side = np.argsort(np.linalg.norm(pts - (10.0, 0.0, 97.0), axis=1))[:3]
    labels[side[:2]], labels[side[2]] = 5, 6
    nodes = np.vstack([np.column_stack([np.zeros(5), np.zeros(5), [10.0, 30.0, 50.0, 70.0, 90.0]]),
                       pts[side[:2]].mean(0), pts[side[2]]])
    edges, radii, surface, normals = _path(pts, nodes, labels, 10.0)
    radii[5:] = (3.0, 2.5)
    out = refine_ends(pts, labels, nodes, edges, radii, surface, normals)
    assert np.linalg.norm(out[6] - (0, 0, 100)) < 1.5
    assert np.array_equal(out[1:6], nodes[1:6])


def test_a_dogs_head_end_is_measured_from_the_cut_across_its_neck():
    # the dog with 0.3 % noise, seed 67: the node 2 r back held the neck's lower side and
    # reached 13 mm forward along the throat, so from its points the dome of the head lay
    # farther along the surface than the snout, and the end went to the dome (7.74 % of the
    # height off); from the cut across the neck it is the snout (0.51 %)
    from sim.figures import make_figure, sample_cloud
    from skeleton.extract import run_extraction
    fig = make_figure("quadruped", "rest")
    pts, _ = sample_cloud(fig, 20000, noise_mm=0.003 * fig.height_mm, seed=67)
    sk = run_extraction(pts).skeleton
    assert end_gap(sk, fig, "head_end") < 2.0


def test_a_two_node_piece_has_both_ends_at_the_centres_of_its_caps():
    # the node 2 r back from each end is the other end, a leaf with no neighbour beyond it
    # (a draft of the cut across the limb, `_cross_section`, failed on such a piece)
    pts = capsule_union([((0, 0, 0), (0, 0, 40), 10.0)], 3000, seed=4)
    labels = (pts[:, 2] > 20).astype(np.int64)
    nodes = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 30.0]])
    edges, radii, surface, normals = _path(pts, nodes, labels, 10.0)
    out = refine_ends(pts, labels, nodes, edges, radii, surface, normals)
    assert np.linalg.norm(out[0] - (0, 0, 0)) < 1.5
    assert np.linalg.norm(out[1] - (0, 0, 40)) < 1.5


def test_a_foot_whose_instep_a_hole_took_ends_at_its_toes():
    # crouch with 10 % missing, seed 89: the right foot's end node holds the foot, which is
    # flatter than its radius, so points within r/2 of the axis lie along its whole sole;
    # with the instep gone, 4 of those 35 lay at the toes and the 90th percentile of their
    # reach stopped short of the hole: the end stayed at the ankle, 8.17 % of the height off.
    # The tip is read from the cap round the farthest point: 2.45 % (the nearest point of
    # the cloud is 2.12 % from the true end)
    sk, fig = figure_skeleton("humanoid", "crouch", seed=89, missing=0.1)
    assert end_gap(sk, fig, "r_foot_end") < 3.0


def test_a_head_end_whose_neighbour_is_the_chest_junction_is_read_from_the_head():
    # hand on hip with 10 % missing, seed 52: a hole took the top of the head, whose leaf is
    # one node hanging from the chest junction (760 and 3830 points). Read with the
    # junction's points, the cap took in the shoulder beside the head and the end went 25 mm
    # down to the side, 10.55 % of the height off; from the head's own points 2.96 % (no
    # point of the cloud is within 4.0 % of the true end)
    sk, fig = figure_skeleton("humanoid", "hand_on_hip", seed=52, missing=0.1)
    assert end_gap(sk, fig, "head_end") < 4.0
