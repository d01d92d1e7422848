"""Branch-node placement (skeleton.junctions) on sampled shapes with known answers."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from skeleton.junctions import _resting_first, ball_centre, centre_junctions, refine_junctions, split_junctions

from skeleton_shapes import capsule_union, figure_skeleton

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from bench_skeleton import score  # noqa: E402


def _chain(a, b, k: int) -> list[np.ndarray]:
    return [np.asarray(a, float) + t * np.subtract(b, a) for t in np.linspace(0, 1, k)]


def _centred(pts, nodes: list, edges: list, branches, radii_of: dict[int, float], radius: float):
    """`centre_junctions` on a skeleton: `nodes` and `edges` (lists) with `branches` added,
    each (node it leaves, first point, last point, node count) a straight chain of nodes.
    Nodes get `radius` but those in `radii_of` (index: mm); each point is labelled with its
    nearest node. Returns the output nodes, edges, valences, labels and radii."""
    nodes, edges = list(nodes), list(edges)
    for joint, a, b, k in branches:
        start = len(nodes)
        nodes += _chain(a, b, k)
        edges += [[joint, start]] + [[start + i, start + i + 1] for i in range(k - 1)]
    nodes, edges = np.array(nodes), np.array(edges)
    radii = np.full(len(nodes), radius)
    for i, r in radii_of.items():
        radii[i] = r
    labels = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=2), axis=1)
    out_labels, out, out_edges, out_radii = centre_junctions(pts, labels, nodes, edges, radii)
    return out, out_edges, np.bincount(out_edges.ravel(), minlength=len(out)), out_labels, out_radii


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


def test_junction_beside_a_deeper_one_stays_where_its_branches_meet():
    # a pelvis (a ball of radius 22 mm at the origin, a spine up, a right leg down) and, 26 mm
    # to its left, a hip: the left leg (radius 10) and a hand coming down at 45° (radius 6)
    # meet there. Along the 26 mm from hip to pelvis the depth grows all the way into the
    # pelvis's ball; the deepest point of the hip's own part of the skeleton is at its border
    # with the pelvis's (before: the hip node moved 13 mm there, half way to the pelvis).
    hip = np.array([26.0, 0, 0])
    up = np.array([1.0, 0, 1]) / np.sqrt(2)
    shape = [((0, 0, -0.1), (0, 0, 0.1), 22.0), ((0, 0, 0), (0, 0, 200), 13.0), ((-18, 0, 0), (-18, 0, -200), 10.0),
             ((0, 0, 0), tuple(hip), 10.0), (tuple(hip), (26, 0, -200), 10.0), (tuple(hip), tuple(hip + 150 * up), 6.0)]
    pts = capsule_union(shape, 20000, seed=7)
    nodes = [np.zeros(3), hip, hip / 2]                     # pelvis, hip, a node between them
    edges = [[0, 2], [2, 1]]
    for at, a, b in ((0, (0, 0, 25), (0, 0, 190)), (0, (-18, 0, -25), (-18, 0, -190)),
                     (1, (26, 0, -20), (26, 0, -190)), (1, hip + 20 * up, hip + 140 * up)):
        start = len(nodes)
        nodes += _chain(a, b, 8)
        edges += [[at, start]] + [[start + i, start + i + 1] for i in range(7)]
    nodes, edges = np.array(nodes), np.array(edges)
    radii = np.full(len(nodes), 10.0)
    radii[0] = 20.0
    labels = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=2), axis=1)
    _, out, out_edges, _ = centre_junctions(pts, labels, nodes, edges, radii)
    deg = np.bincount(out_edges.ravel(), minlength=len(out))
    assert (deg > 2).sum() == 2
    assert np.linalg.norm(out[1] - hip) < 2.0, out[1]
    assert np.linalg.norm(out[0]) < 3.0, out[0]              # the pelvis is in its ball


def test_junction_does_not_move_into_a_deeper_ball_beyond_a_waist():
    # a trunk along -y: hips (a ball of radius 20 mm at the origin) with two legs, then a
    # waist (radius 14) and a deeper ball (radius 22) 36 mm on, like a quadruped's spine
    # ahead of its hips. The branch node sits 3 mm low in the hips; the hips' deepest point
    # is less than 0.95 of the other ball's, so before the rule the node jumped 36 mm
    # across the waist into it.
    shape = [((0, 0, -0.1), (0, 0, 0.1), 20.0), ((0, -36, -0.1), (0, -36, 0.1), 22.0), ((0, 0, 0), (0, -150, 0), 14.0),
             ((10, 0, 0), (10, 0, -150), 8.0), ((-10, 0, 0), (-10, 0, -150), 8.0)]
    pts = capsule_union(shape, 20000, seed=8)
    nodes = [np.array([0.0, 0, -3])]
    edges = []
    for a, b in (((0, -8, 0), (0, -140, 0)), ((10, 0, -25), (10, 0, -140)), ((-10, 0, -25), (-10, 0, -140))):
        start = len(nodes)
        nodes += _chain(a, b, 10)
        edges += [[0, start]] + [[start + i, start + i + 1] for i in range(9)]
    nodes, edges = np.array(nodes), np.array(edges)
    radii = np.full(len(nodes), 16.0)
    labels = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=2), axis=1)
    _, out, out_edges, _ = centre_junctions(pts, labels, nodes, edges, radii)
    deg = np.bincount(out_edges.ravel(), minlength=len(out))
    (b,) = np.nonzero(deg > 2)[0]
    assert np.linalg.norm(out[b]) < 5.0, out[b]


def test_junction_in_no_ball_does_not_move_into_a_branchs_tube():
    # a ball of radius 18 mm (a pelvis) with a leg (radius 9) along +x, and the skeleton of
    # a junction that the contraction left off the medial axis, 5 mm under the ball's
    # surface: two thin branches (radius 5) up and down from there, and the leg's branch
    # reaching the leg's axis 20 mm on. Along the leg the depth grows to the leg's 9 mm,
    # deeper than the node but a tube of half the node's radius (17 mm), not the junction's
    # ball (before: the node moved 24 mm onto the leg's axis, and stays there: from the leg,
    # the depth grows out of its window into the ball). It stays off the leg, and its window
    # holds the ball's centre 13 mm away, so `ball_centre` takes it there.
    c = np.array([0.0, -13.0, 0.0])
    shape = [((0, 0, -0.1), (0, 0, 0.1), 18.0), ((0, 0, 0), (150, 0, 0), 9.0),
             (tuple(c), tuple(c + [0, 0, 150]), 5.0), (tuple(c), tuple(c - [0, 0, 150]), 5.0)]
    pts = capsule_union(shape, 20000, seed=9)
    nodes = [c, np.array([10.0, -6.5, 0.0]), *_chain((20, 0, 0), (140, 0, 0), 11)]
    edges = [[0, 1]] + [[i, i + 1] for i in range(1, 12)]
    out, _, deg, _, _ = _centred(pts, nodes, edges, [(0, c + 8 * np.array(d), c + 140 * np.array(d), 12)
                                                     for d in ((0, 0, 1), (0, 0, -1))], {0: 17.0}, 7.0)
    (b,) = np.nonzero(deg > 2)[0]
    assert np.linalg.norm(out[b]) < 3.0, out[b]


def test_junction_on_a_flat_ridge_goes_to_the_centre_of_its_top():
    # a flattened pelvis (a capsule along x from -6 to 6 mm, radius 16) with a spine
    # (radius 10) up from the origin and two legs (radius 8) down from x = ±8. The depth is
    # flat (16 mm) along the capsule's segment and falls off past its ends, so the largest
    # inscribed balls are centred on the segment and, by the shape's symmetry, the centre of
    # that ridge is the origin. The branch node sits on the ridge 5 mm off at (5, 0, 0), as
    # deep as any point near it (before: `centre_junctions` left it there).
    shape = [((-6, 0, 0), (6, 0, 0), 16.0), ((0, 0, 0), (0, 0, 200), 10.0),
             ((8, 0, 0), (8, 0, -200), 8.0), ((-8, 0, 0), (-8, 0, -200), 8.0)]
    pts = capsule_union(shape, 20000, seed=10)
    out, _, deg, _, _ = _centred(pts, [np.array([5.0, 0, 0])], [],
                                 [(0, a, b, 8) for a, b in (((0, 0, 25), (0, 0, 190)), ((8, 0, -25), (8, 0, -190)),
                                                            ((-8, 0, -25), (-8, 0, -190)))], {0: 16.0}, 9.0)
    (b,) = np.nonzero(deg > 2)[0]
    assert np.linalg.norm(out[b]) < 1.5, out[b]


def test_ball_centre_of_a_tube_is_none_and_of_a_ball_its_centre():
    # in a straight tube of even thickness the top of the depth runs along the axis out of
    # any window: no ball; in a ball joined by a thinner tube, its centre
    tree = cKDTree(capsule_union([((0, 0, -100), (0, 0, 100), 10.0)], 20000, seed=11))
    assert ball_centre(tree, np.array([0.0, 2.0, 0.0]), 10.0) is None
    pts = capsule_union([((0, 0, -0.1), (0, 0, 0.1), 20.0), ((0, 0, 0), (0, 0, 150), 8.0)], 20000, seed=12)
    centre = ball_centre(cKDTree(pts), np.array([4.0, -3.0, 5.0]), 16.0)
    assert centre is not None and np.linalg.norm(centre) < 1.0, centre


def test_two_halves_of_a_junction_in_one_ball_become_one_node():
    # a chest: a ball of radius 18 with four tubes (radius 6) up, down, left and right. The
    # collapse left its junction as two valence-3 nodes 8 mm apart, each holding two tubes
    # (humanoid rest, 0.3 % noise, seed 6: the chest as two nodes 0.4 mm apart after both
    # went to the centre of the same ball). They are one junction of valence 4.
    shape = [((0, 0, -0.1), (0, 0, 0.1), 18.0), ((0, 0, 0), (0, 0, 150), 6.0),
             ((0, 0, 0), (0, 0, -150), 6.0), ((0, 0, 0), (150, 0, 0), 6.0), ((0, 0, 0), (-150, 0, 0), 6.0)]
    pts = capsule_union(shape, 20000, seed=13)
    nodes = [np.array([0.0, 0, 4]), np.array([0.0, 0, -4])]
    branches = [(0, (0, 0, 25), (0, 0, 140), 8), (0, (25, 0, 4), (140, 0, 0), 8),
                (1, (0, 0, -25), (0, 0, -140), 8), (1, (-25, 0, -4), (-140, 0, 0), 8)]
    out, _, deg, out_labels, out_radii = _centred(pts, nodes, [[0, 1]], branches, {0: 18.0, 1: 18.0}, 6.0)
    assert sorted(deg[deg > 2].tolist()) == [4], deg
    (b,) = np.nonzero(deg > 2)[0]
    assert np.linalg.norm(out[b]) < 1.5, out[b]
    assert len(out) == 2 + 4 * 8 - 1 and len(out_radii) == len(out) and out_labels.max() == len(out) - 1


def test_branch_node_near_the_surface_goes_into_the_nearest_junction_across_a_cycle():
    # a chest (a ball of radius 18 mm at the origin) with a spine down, a neck up and a
    # right arm, and a left arm that runs out, down and back into the spine: a handle, as a
    # hand on the hip closes one. The collapse left the chest as two nodes: one at the
    # ball's centre with the spine and the right arm, and one 2.4 mm under the ball's
    # surface, where the neck and the left arm ran together before they reached the chest
    # (hand on hip, 0.3 % noise, seed 3: 4.4 mm deep, 0.39 of its radius, 20 mm from the
    # chest node). It is in no junction of the shape; before the rule it stayed, and the
    # chest counted two branch nodes. The path between them lies on the handle's cycle,
    # which the merge keeps, and the junction where the handle meets the spine stays.
    shape = [((0, 0, -0.1), (0, 0, 0.1), 18.0), ((0, 0, 0), (0, 0, -200), 10.0), ((0, 0, 0), (0, 0, 80), 6.0),
             ((0, 0, 8), (-150, 0, 8), 6.0), ((0, 0, 8), (60, 0, 8), 6.0), ((60, 0, 8), (60, 0, -120), 6.0),
             ((60, 0, -120), (0, 0, -120), 6.0)]
    pts = capsule_union(shape, 20000, seed=14)
    # chest, its shallow half, where the handle meets the spine; then the spine between the
    # chest and that junction, and the handle from the shallow half round to it
    nodes = [np.zeros(3), np.array([11.0, 0, 11]), np.array([0.0, 0, -120]),
             *_chain((0, 0, -25), (0, 0, -100), 5),
             *_chain((25, 0, 8), (60, 0, 8), 3), *_chain((60, 0, -10), (60, 0, -110), 5),
             *_chain((40, 0, -120), (20, 0, -120), 2)]
    edges = [[0, 1], [0, 3], [7, 2], [1, 8], [17, 2]] + [[i, i + 1] for i in (*range(3, 7), *range(8, 17))]
    out, out_edges, deg, _, _ = _centred(pts, nodes, edges,
                                         [(1, (4, 0, 30), (0, 0, 75), 4), (0, (-25, 0, 8), (-140, 0, 8), 8),
                                          (2, (0, 0, -140), (0, 0, -190), 3)], {0: 18.0, 1: 12.0, 2: 10.0}, 6.0)
    assert sorted(deg[deg > 2].tolist()) == [3, 4], deg
    chest, low = int(np.argmax(deg)), int(np.argmin(np.where(deg == 3, 0, 1)))
    assert np.linalg.norm(out[chest]) < 2.0, out[chest]
    assert np.linalg.norm(out[low] - [0, 0, -120]) < 3.0, out[low]
    assert len(out_edges) - len(out) + 1 == 1            # still the handle's one cycle


def test_junction_fused_at_a_hip_gives_its_other_branches_to_the_deeper_ball_beside_it():
    # a pelvis (a ball of radius 20 mm at the origin) with a spine up and a right leg down,
    # and 18 mm to its left a hip where the left leg (radius 9) and a hand coming down at
    # 45° (radius 6) meet. The collapse fused all four branches into one node at the hip
    # (hand on hip, 0.3 % noise, seed 6: the node 1.2 % of the height from the hip joint,
    # 1.8 r from the pelvis's): the hand's and the left leg's axes meet at the node itself,
    # and the depth grows from it into the pelvis's ball (before: no split, and
    # `centre_junctions` took the node into the pelvis with the hip's branches). The spine
    # and the right leg get a node of their own at the pelvis's ball; the hip keeps the
    # left leg and the hand.
    hip = np.array([18.0, 0, 0])
    up = np.array([1.0, 0, 1]) / np.sqrt(2)
    shape = [((0, 0, -0.1), (0, 0, 0.1), 20.0), ((0, 0, 0), (0, 0, 200), 12.0), ((-12, 0, 0), (-12, 0, -200), 9.0),
             (tuple(hip), (18, 0, -200), 9.0), (tuple(hip), tuple(hip + 150 * up), 6.0)]
    pts = capsule_union(shape, 20000, seed=15)
    nodes, edges = [hip], []
    for a, b in (((0, 0, 25), (0, 0, 190)), ((-12, 0, -25), (-12, 0, -190)), ((18, 0, -20), (18, 0, -190)),
                 (hip + 20 * up, hip + 140 * up)):
        start = len(nodes)
        nodes += _chain(a, b, 8)
        edges += [[0, start]] + [[start + i, start + i + 1] for i in range(7)]
    nodes, edges = np.array(nodes), np.array(edges)
    labels = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=2), axis=1)
    new_labels, out, out_edges = split_junctions(pts, labels, nodes, edges, np.full(len(nodes), 11.0))
    deg = np.bincount(out_edges.ravel(), minlength=len(out))
    assert len(out) == len(nodes) + 1 and sorted(deg[deg > 2].tolist()) == [3, 3], deg
    pelvis = len(nodes)
    assert np.linalg.norm(out[pelvis]) < 3.0, out[pelvis]
    assert np.array_equal(out[0], hip)
    # the spine's and the right leg's first nodes (1 and 9) hang from the new node, and so
    # does the hip
    assert sorted(out_edges[(out_edges == pelvis).any(1)].ravel().tolist()) == [0, 1, 9] + [pelvis] * 3
    assert (new_labels == pelvis).sum() > 0


def _branches(body: str, pose: str, seed: int, joint: str, noise: float = 0.0,
              missing: float = 0.0) -> tuple[int, float]:
    """Branch nodes of the skeleton of the figure (`sim.figures`, 20k points, noise as a
    fraction of its height, `missing` of its surface in patches, bench seed `seed`) and the
    distance of the nearest one to the joint `joint`, % of the height."""
    from sim.figures import make_figure, sample_cloud
    from skeleton.extract import run_extraction

    fig = make_figure(body, pose)
    pts, _ = sample_cloud(fig, 20000, noise_mm=noise * fig.height_mm, missing_fraction=missing, seed=seed)
    sk = run_extraction(pts).skeleton
    deg = np.bincount(sk.edges.ravel(), minlength=len(sk.nodes))
    target = fig.joints[fig.joint_names.index(joint)]
    return int((deg > 2).sum()), float(np.linalg.norm(sk.nodes[deg > 2] - target, axis=1).min() / fig.height_mm * 100)


def _hand_on_hip(seed: int, noise: float = 0.0, missing: float = 0.0) -> tuple[int, float]:
    """`_branches` of the hand-on-hip humanoid at its left hip."""
    return _branches("humanoid", "hand_on_hip", seed, "l_hip", noise, missing)


def test_chest_is_not_cut_in_two_where_an_arm_axis_meets_the_spine():
    # wave, clean, seed 36: the raised arm's axis, fitted past the shoulder, runs on into
    # the trunk and meets the spine's 0.88 r below the chest node, 0.83 r deep, with no
    # other axis within 0.75 r; the spine leads on to the pelvis, and the split made a
    # second chest node 19 mm below the first (three branch nodes)
    count, chest = _branches("humanoid", "wave", 36, "chest")
    assert count == 2 and chest < 2.0, (count, chest)


def test_hip_beside_the_pelvis_that_went_into_its_ball_goes_back():
    # 0.3 % noise, seed 15 (a dev seed of session 6): the collapse gave the hip where the
    # hand rests a node of its own (the hand's and the left leg's axes cross at it, 1.4 %
    # from the hip joint) and left the pelvis's node 5.1 % off, so the pelvis's ball lay in
    # the hip's part of the skeleton; both nodes climbed into it and were merged as two
    # halves of one junction (two branch nodes, the hip 6.7 % from the nearest)
    count, hip = _hand_on_hip(15, 0.003)
    assert count == 3 and hip < 2.0, (count, hip)


def test_hip_nearer_the_fused_node_than_the_pelvis_ball_beside_it_is_split_off():
    # 0.3 % noise, seed 36: one node of the spine, both legs and the hand, 0.54 r from
    # where the hand's and the left leg's axes meet; the pelvis's ball peaks 0.83 r from it,
    # inside the window of r, which `_ball_beside` took for the node's own ball: the hip
    # stayed fused (two branch nodes, the hip 6.7 % from the nearest)
    count, hip = _hand_on_hip(36, 0.003)
    assert count == 3 and hip < 2.0, (count, hip)


def test_pelvis_whose_branches_are_nearly_parallel_is_not_moved_by_their_axes():
    # 0.3 % noise, seed 7: once the hip was split off, the pelvis kept the spine and the
    # right leg, nearly parallel; the least-squares meeting point of their lines is only
    # half way across between them, and `refine_junctions` moved the node there, 0.21 r
    # deep, so `centre_junctions` merged it as a shallow node into the hip (two branch
    # nodes, the pelvis 4.8 % from the nearest)
    count, hip = _hand_on_hip(7, 0.003)
    assert count == 3 and hip < 2.0, (count, hip)


def test_handle_resting_on_a_limb_is_split_off_though_the_trunk_passes_its_junction():
    # clean, seed 11: the hand's and the left leg's axes meet at the hip 1.3 r from the
    # fused pelvis node; the spine, leaving that node at a slant, passes 0.17 r from the
    # meeting point, which vetoed the split as a junction all at the meeting point (as
    # where a T-pose's arms cross the trunk), though the right leg passes 2.4 r from it
    # (two branch nodes, the hip 6.73 % from the nearest). The chest's halves, 1.8 r apart
    # on the looped arm's cycle with the head's axis 0.77 r from the lower, are merged
    # before the split (`merge_close_branch_nodes`); the arm hangs from the merged node, its
    # nodes and the hand's axis move, and the hip with them, 1.58 -> 2.04 % of the height
    count, hip = _hand_on_hip(11)
    assert count == 3 and hip < 2.5, (count, hip)


def test_handle_is_split_off_where_the_hip_is_thinner_than_the_pelvis_beside_it():
    # clean, seed 14: the node of the hip holds the pelvis's branches too; the hand's and
    # the left leg's axes meet 0.55 r from it, 0.96 r deep, over the 0.95 r that bounds a
    # limb's depth, but 0.70 of the depth of the pelvis's ball the node climbs to
    count, hip = _hand_on_hip(14)
    assert count == 3 and hip < 2.0, (count, hip)


def test_hips_node_left_between_two_balls_goes_to_the_one_its_branches_come_to():
    # the quadruped, clean, seed 8 (a dev seed of session 6): the collapse left the hips
    # node 11 mm low between the hips' ball and the spine's (21.7 and 21.0 mm deep); read
    # along the skeleton's low edges no waist parted them, and the node went into the
    # spine's ball, 27 % of the height from the hips joint
    from sim.figures import make_figure, sample_cloud
    from skeleton.extract import run_extraction

    fig = make_figure("quadruped", "rest")
    pts, _ = sample_cloud(fig, 20000, seed=8)
    sk = run_extraction(pts).skeleton
    deg = np.bincount(sk.edges.ravel(), minlength=len(sk.nodes))
    hips = fig.joints[fig.joint_names.index("hips")]
    gap = float(np.linalg.norm(sk.nodes[deg > 2] - hips, axis=1).min() / fig.height_mm * 100)
    assert gap < 3.0, gap


def _pelvis_missed_by_its_skeleton():
    """A pelvis (a ball of radius 16 mm at the origin) with a spine (radius 11) up, a
    shallower ball on the spine (radius 14.5, 30 mm up: where a hole in the waist's back
    makes the depth 14.8 mm against the pelvis's 15.7, wave with 10 % missing, seed 19) and
    two legs (radius 8) down from x = ±9. The branch node sits in the crotch, 4.4 mm deep,
    and its spine branch goes round the pelvis's centre (10 mm off it at the nearest) before
    it reaches the spine's axis. Returns points, labels (nearest node), nodes, edges, radii
    (18 mm at the branch node 0, 9 mm elsewhere)."""
    shape = [((0, 0, -0.1), (0, 0, 0.1), 16.0), ((0, 0, 0), (0, 0, 200), 11.0), ((0, 0, 29.9), (0, 0, 30.1), 14.5),
             ((9, 0, 0), (9, 0, -200), 8.0), ((-9, 0, 0), (-9, 0, -200), 8.0)]
    pts = capsule_union(shape, 20000, seed=11)
    nodes = [np.array([0.0, 0, -12]), np.array([10.0, 0, -6]), np.array([10.0, 0, 10]), *_chain((0, 0, 25), (0, 0, 190), 12)]
    edges = [[0, 1], [1, 2], [2, 3]] + [[i, i + 1] for i in range(3, 14)]
    for s in (1, -1):
        start = len(nodes)
        nodes += _chain((9 * s, 0, -30), (9 * s, 0, -190), 9)
        edges += [[0, start]] + [[start + i, start + i + 1] for i in range(8)]
    nodes = np.array(nodes)
    radii = np.full(len(nodes), 9.0)
    radii[0] = 18.0
    labels = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=2), axis=1)
    return pts, labels, nodes, np.array(edges), radii


def test_junction_off_the_medial_axis_goes_into_the_ball_its_depth_climbs_to():
    # the deepest sample on the skeleton is the spine's ball (14.2 mm against 12 mm where
    # the spine branch passes the pelvis); before: the node went there, 31 mm up the spine
    pts, labels, nodes, edges, radii = _pelvis_missed_by_its_skeleton()
    _, out, out_edges, _ = centre_junctions(pts, labels, nodes, edges, radii)
    deg = np.bincount(out_edges.ravel(), minlength=len(out))
    (b,) = np.nonzero(deg > 2)[0]
    assert np.linalg.norm(out[b]) < 2.0, out[b]


def test_only_the_given_branch_nodes_are_placed():
    pts, labels, nodes, edges, radii = _pelvis_missed_by_its_skeleton()
    _, out, out_edges, _ = centre_junctions(pts, labels, nodes, edges, radii, only=np.array([], np.int64))
    assert np.array_equal(out, nodes) and np.array_equal(out_edges, edges)
    _, out, _, _ = centre_junctions(pts, labels, nodes, edges, radii, only=np.array([0]))
    assert np.linalg.norm(out[0]) < 2.0, out[0]


def test_junction_outside_the_shape_is_not_merged_as_a_shallow_one():
    # a pelvis (a trunk of radius 14 mm from z = 0 to 30, legs of radius 7 down from x = ±8)
    # and a chest at (0, 0, 30) with two arms and a neck. The pelvis's node is 4 mm in front
    # of the trunk, 0.26 r deep, and its spine branch runs outside the trunk up to the
    # chest, 2.5 r along it: from there the depth grows out of every window, as where the
    # contraction carried the crouch's torso forward (crouch with 10 % missing, seeds 10 and
    # 12). Before: merged into the chest as a shallow node, one branch node of valence 5.
    shape = [((0, 0, 0), (0, 0, 30), 14.0), ((8, 0, 0), (8, 0, -150), 7.0), ((-8, 0, 0), (-8, 0, -150), 7.0),
             ((0, 0, 30), (90, 0, 30), 6.0), ((0, 0, 30), (-90, 0, 30), 6.0), ((0, 0, 30), (0, 0, 100), 6.0)]
    pts = capsule_union(shape, 20000, seed=12)
    pelvis = np.array([0.0, -18, 0])
    nodes = [pelvis, np.array([0.0, 0, 30]), *_chain((0, -18, 7), (0, -18, 20), 3), *_chain((0, -10, 25), (0, -5, 28), 2)]
    edges = [[0, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 1]]
    branches = [(0, (8, -8, -12), (8, 0, -140), 8), (0, (-8, -8, -12), (-8, 0, -140), 8),
                (1, (12, 0, 30), (85, 0, 30), 8), (1, (-12, 0, 30), (-85, 0, 30), 8), (1, (0, 0, 42), (0, 0, 95), 8)]
    out, _, deg, _, _ = _centred(pts, nodes, edges, branches, {0: 16.0, 1: 14.0}, 6.0)
    assert sorted(deg[deg > 2].tolist()) == [3, 4]
    assert np.linalg.norm(out[0] - pelvis) < 1e-9


def test_junction_is_not_moved_to_where_its_branch_lines_meet_outside_the_shape():
    # a trunk along y (radius 12 mm) and two legs (radius 5) leaving it at 45° outwards; the
    # branch node sits on the trunk's axis, but the skeleton's branches run below their
    # parts, and their lines meet 15 mm under the axis, 3 mm out of the trunk (the
    # quadruped's hips, clean, seed 18). Without the points the node goes there.
    m = np.array([0.0, 0, -15])
    legs = [np.array([s, 0.0, -1]) / np.sqrt(2) for s in (1, -1)]
    shape = [((0, 60, 0), (0, -150, 0), 12.0)] + \
        [((14 * s, 0, -5), tuple(np.array([14 * s, 0, -5]) + 150 * d), 5.0) for s, d in zip((1, -1), legs)]
    pts = capsule_union(shape, 20000, seed=13)
    nodes = [np.zeros(3), *_chain(m + [0, -20, 0], m + [0, -64, 0], 5), *_chain(m + [0, 20, 0], m + [0, 64, 0], 5)]
    for d in legs:
        nodes += _chain(m + 20 * d, m + 64 * d, 5)
    nodes = np.array(nodes)
    edges = np.array([e for k in range(4) for e in [[0, 1 + 5 * k]] + [[1 + 5 * k + i, 2 + 5 * k + i] for i in range(4)]])
    radii = np.full(len(nodes), 6.0)
    radii[0] = 16.0
    assert np.linalg.norm(refine_junctions(nodes, edges, radii)[0] - m) < 1.5
    assert np.array_equal(refine_junctions(nodes, edges, radii, points=pts)[0], nodes[0])


def test_pelvis_in_the_crotch_goes_into_the_pelvis_not_the_top_of_a_thigh():
    # walk, clean, seed 11: the pelvis node lay in the crotch, 0.30 r deep, and its depth
    # climbs to a peak at the top of the left thigh (11.5 mm, 0.97 r; 0.55 % of the height
    # from the hip joint), shallower than the pelvis's ball that the skeleton passes
    # through. Taken as the junction's ball (before the depth bound), it held the node in
    # the crotch, 7.96 % from the pelvis joint.
    assert _branches("humanoid", "walk", 11, "pelvis")[1] < 2.0


def test_quadruped_hips_stay_inside_where_their_branch_lines_meet_under_the_belly():
    # clean, seed 18: refine_junctions moved the hips node 1.2 mm under the belly, where
    # centre_junctions finds no ball (hips 12.4 % of the height from the joint); with the
    # points it stays inside (2.24 %, the hips' floor is 2.6 %)
    assert _branches("quadruped", "rest", 18, "hips")[1] < 3.0


def test_handle_is_split_off_a_node_fused_below_the_hip_where_the_leg_runs_past_it():
    # clean, seed 18: the collapse fused the pelvis and the hip into one node in the crotch,
    # 0.34 r deep, below the hip; the hand's and the left leg's axes meet at the hip, 1.26 r
    # away, 1.25 r before the node on the hand's axis but 0.88 r past it on the leg's, which
    # the test for a node's own pair (past it on neither axis) vetoed: two branch nodes, the
    # hip 6.7 % from the nearest
    count, hip = _hand_on_hip(18)
    assert count == 3 and hip < 2.0, (count, hip)


def test_hip_is_split_off_once_a_join_closes_the_hands_loop():
    # 10 % missing, seed 9: a hole at the left shoulder cut the arm from the chest, so the
    # hand's branch was on no cycle when the fused pelvis node was tested, and the stricter
    # tests of a pair without a handle kept it; join_stumps then joined the arm to the chest
    # (the loop back) with the hip still in the pelvis: two branch nodes, the hip 7.2 % off
    count, hip = _hand_on_hip(9, missing=0.1)
    assert count == 3 and hip < 2.0, (count, hip)


@pytest.mark.parametrize("seed", [16, 18])
def test_looped_arm_and_neck_meeting_in_the_neck_do_not_split_the_chest(seed):
    # 10 % missing, seeds 16 and 18: the looped arm's and the head's axes met in the neck,
    # beside the chest node, and the chest was split in two (four branch nodes); the head's
    # axis runs through the head, and its way to that meeting point narrows in the neck to
    # 0.42 of the head's depth
    count, chest = _branches("humanoid", "hand_on_hip", seed, "chest", missing=0.1)
    assert count == 3 and chest < 3.0, (count, chest)


def test_chest_halves_on_the_handles_cycle_are_merged_where_the_head_runs_through_both():
    # clean, seed 46: the collapse left the chest in two nodes 1.3 r apart along the looped
    # arm's cycle, the head hanging from the upper one with the looped arm, the spine and the
    # other arm from the lower; the head's axis passes 0.87 r from the lower node. Not
    # merged along a cycle path (or with a bound of 0.8 r), they made four branch nodes
    count, chest = _branches("humanoid", "hand_on_hip", 46, "chest")
    assert count == 3 and chest < 2.5, (count, chest)


def test_t_pose_chest_is_not_split_where_the_other_arm_passes_within_a_radius():
    # T pose, clean, seed 46: the left arm's and the neck's axes meet 1.33 r above the chest
    # node, 0.79 r deep; the right arm's axis, bent down to the node, passes 1.08 r from
    # there and the spine's 0.94 r: with a bound of 0.75 r for a third axis the pair was
    # split off, a second chest node 12.5 mm above the first (three branch nodes)
    count, chest = _branches("humanoid", "tpose", 46, "chest")
    assert count == 2 and chest < 2.0, (count, chest)


def test_handle_meeting_its_limb_beside_a_shallow_fused_node_is_split_off_there():
    # 0.3 % noise, seed 23: the hand's and the left leg's axes met at the hip 0.74 r from
    # the fused pelvis node, under the 0.75 r that makes the node the pair's own junction,
    # but 0.72 r deep where the node was 0.48 r: the node lay off their junction, and with
    # no ball beside it the hip stayed fused (two branch nodes, the hip 6.6 % off)
    count, hip = _hand_on_hip(23, 0.003)
    assert count == 3 and hip < 2.0, (count, hip)


def test_handle_whose_first_node_lies_far_out_is_read_over_as_many_of_its_nodes():
    # 0.3 % noise, seed 63: the fused pelvis node took the hand's part of its branch, whose
    # first node lies 3.15 r out, so the window of 1-4 r held only its first three nodes,
    # 8.5 mm of it; their scatter tilted the axis 13 deg out of the body's plane (2 deg over
    # 3-6 r), and the hand's and the left leg's axes passed 0.63 r apart (over r/2) at the
    # hip: two branch nodes, the hip 6.84 % from the nearest
    count, hip = _hand_on_hip(63, 0.003)
    assert count == 3 and hip < 2.0, (count, hip)


def test_shallow_half_of_a_chest_outside_the_shape_is_merged_across_the_handles_cycle():
    # 0.3 % noise, seed 46: the collapse left the chest's upper half, with the looped arm and
    # the head, 0.21 r deep in the crease between the neck and the left shoulder, where the
    # depth climbs out of the shape; kept as a node outside the shape, it made four branch
    # nodes
    count, chest = _branches("humanoid", "hand_on_hip", 46, "chest", 0.003)
    assert count == 3 and chest < 2.0, (count, chest)


def test_trunk_on_the_handles_cycle_is_no_handle_with_a_limb():
    # 10 % missing, seed 60: the spine is on the looped arm's cycle; at the chest node its
    # axis (0.89 r deep) and the right arm's (0.57 r) met 0.73 r from the node, which was
    # taken for their junction, and the head and the looped left arm went to a ball beside
    # it: the chest in two, four branch nodes. The thinner branch of a handle's pair is the
    # handle; the spine is thicker than the arm. Then the looped left arm is, with the right
    # arm, whose axis runs through the node and 1.75 r on to meet the left's at the left
    # shoulder: a limb may run past the node by at most r (`past`), else the chest is split
    # there
    count, chest = _branches("humanoid", "hand_on_hip", 60, "chest", missing=0.1)
    assert count == 3 and chest < 4.0, (count, chest)


def test_chest_halves_that_the_centring_brings_within_merge_factor_are_one_node():
    # wave, 10 % missing, seed 86: the collapse left the chest as two valence-3 nodes 2.74 r
    # apart along the spine (past `merge_factor`, 2.5), the left arm on the lower one and
    # the raised arm and the head on the upper one; centred, they lay 1.37 r apart, the
    # raised arm's axis 0.58 r from the lower node, and stayed two (three branch nodes, the
    # chest 2.86 % from the nearest)
    count, chest = _branches("humanoid", "wave", 86, "chest", missing=0.1)
    assert count == 2 and chest < 2.0, (count, chest)


def test_arm_half_of_a_t_pose_chest_left_on_the_spine_is_merged_into_the_chest():
    # T pose, 10 % missing, seed 76: the right arm's half of the chest on the spine, 5 mm
    # from the spine joint, 2.64 r along the skeleton from the half with the left arm and the
    # head before the centring, 2.26 r after, the arm's axis 0.77 r from the other half:
    # three branch nodes
    count, chest = _branches("humanoid", "tpose", 76, "chest", missing=0.1)
    assert count == 2 and chest < 2.5, (count, chest)


def test_hip_beside_the_pelvis_is_not_merged_into_it_as_a_centred_half_along_the_cycle():
    # hand on hip, 0.3 % noise, seed 2: once centred, the hip node lay 1.05 r from the
    # pelvis node along the hand's cycle, the left leg's axis, tilted 14 deg into the
    # pelvis, 0.62 r from it, as a chest half's limb passes the other half; merged as
    # halves of one junction, the hip was fused (two branch nodes, 6.9 % off)
    count, hip = _hand_on_hip(2, 0.003)
    assert count == 3 and hip < 2.0, (count, hip)


def test_hip_beside_a_limbs_root_is_not_taken_for_a_half_of_the_pelvis():
    # hand on hip, 0.3 % noise, seed 29: with the hip and the pelvis on no cycle yet, 1.02 r
    # apart once centred, a limb of the pelvis node passed 0.11 r from the hip node on the
    # limb's own side, 58 deg off the line between them; read as a limb running into the
    # other node, the pair was merged and the hip fused (two branch nodes, 6.6 % off)
    count, hip = _hand_on_hip(29, 0.003)
    assert count == 3 and hip < 2.0, (count, hip)


def test_shallow_half_of_a_chest_outside_the_shape_is_merged_when_both_halves_have_three_branches():
    # wave, 0.3 % noise, seed 86: the chest's half with the left arm and the head lay 1.5 mm
    # outside the shape, in the crease between the neck and the left shoulder, 0.25 r deep
    # and 2.47 r along the spine from the half with the spine and the raised arm; kept as a
    # node outside the shape (off any cycle), it made three branch nodes
    count, chest = _branches("humanoid", "wave", 86, "chest", 0.003)
    assert count == 2 and chest < 2.0, (count, chest)


@pytest.mark.parametrize("seed, noise", [(114, 0.0), (170, 0.003)])
def test_chest_halves_in_one_ball_on_the_handles_cycle_are_merged(seed, noise):
    # hand on hip, clean s114 and 0.3 % noise s170: the chest in two valence-3 nodes
    # 1.15 and 0.93 r apart along the looped arm's cycle once centred, the ball at their
    # midpoint 14.6 and 13.4 mm deep (half their distance 8.3 and 7.5 mm), the axes of
    # their branches meeting no nearer than 2.1 and 2.2 r: four branch nodes, the limb's
    # reading (off a cycle) not made along a cycle
    count, chest = _branches("humanoid", "hand_on_hip", seed, "chest", noise)
    assert count == 3 and chest < 2.0, (count, chest)


def test_hip_beside_the_pelvis_in_no_ball_with_it_is_not_merged_along_the_cycle():
    # hand on hip, 0.3 % noise, seed 11: the hip node 8.4 mm deep, 22.3 mm from the pelvis
    # node (1.50 r along the cycle), its branches' axes meeting 1.07 r from it; the ball at
    # their midpoint is 9.3 mm deep, less than half their distance: two balls, a hip beside
    # the pelvis (merged: the hip fused, two branch nodes, 6.8 % off)
    count, hip = _hand_on_hip(11, 0.003)
    assert count == 3 and hip < 3.0, (count, hip)


@pytest.mark.parametrize("seed, noise, missing", [(29, 0.003, 0.0), (158, 0.0, 0.0)])
def test_handle_is_split_off_with_the_limb_it_rests_on_not_with_the_spine(seed, noise, missing):
    # hand on hip, 0.3 % noise s29 and clean s158: at the fused pelvis node (spine, both
    # legs, the hand) the hand's axis meets the spine's 0.72 and 0.93 r deep, the left leg's
    # 0.69 and 0.75 r, both beside the node; the deeper pair, the cycle's two branches, was
    # peeled off, and the hip node took the spine and the hand while the pelvis node kept
    # both legs: counts right, the hip pair wired the other way round
    sk, fig = figure_skeleton("humanoid", "hand_on_hip", seed, noise, missing)
    r = score(fig, sk.nodes, sk.edges)
    assert r["structure_ok"] == 1, r["structure_diff"]


def test_pairs_of_the_cycles_two_branches_give_way_to_a_handle_resting_on_a_limb():
    both = (0.9, {1, 2}, np.zeros(3), "both")
    resting = (0.7, {1, 3}, np.ones(3), "resting")
    limbs = (0.8, {3, 4}, np.ones(3), "limbs")
    assert _resting_first([both, resting]) == [resting]
    # without a handle resting on a limb, the cycle's pair stays, and so do two limbs
    assert _resting_first([both, limbs]) == [both, limbs]
    assert _resting_first([both]) == [both]


@pytest.mark.parametrize("seed", [53, 176])
def test_chest_half_on_the_spine_in_no_ball_with_the_other_is_merged_where_a_limb_runs_through(seed):
    # hand on hip, 10 % missing, s53 and s176: the chest's half with the right arm left on
    # the spine 1.9-2.1 r along the looped arm's cycle from the half with the head, the
    # depth at their midpoint 0.50 and 0.85 of half their distance (two balls by that
    # reading), though the other half's limb runs into it and neither is a junction of
    # its own: four branch nodes, the extra one 8.75 and 8.56 % of the height from any joint
    count, chest = _branches("humanoid", "hand_on_hip", seed, "chest", missing=0.1)
    assert count == 3 and chest < 2.0, (count, chest)


@pytest.mark.parametrize("seed", [81, 176])
def test_hip_shallower_than_half_the_pelvis_radius_is_split_off(seed):
    # hand on hip, 0.3 % noise, s81 and s176: the hand's and the left leg's axes meet 1.44
    # and 0.95 r from the fused pelvis node, 0.40 and 0.48 of its radius deep, under the
    # 0.5 r that bounds a pair of two limbs: the hip stayed fused (two branch nodes, the hip
    # 6.41 and 6.82 % from the nearest)
    count, hip = _hand_on_hip(seed, 0.003)
    assert count == 3 and hip < 2.0, (count, hip)


def test_looped_arm_and_head_meeting_shallow_in_the_neck_do_not_split_the_chest():
    # hand on hip, 0.3 % noise, seed 67: the looped arm's and the head's axes meet in the
    # neck 1.10 r from the chest node, 0.47 r deep (over `handle_depth`), the head's way
    # there narrowing to 0.51 of its axis's depth: split, four branch nodes
    count, chest = _branches("humanoid", "hand_on_hip", 67, "chest", 0.003)
    assert count == 3 and chest < 2.0, (count, chest)


def test_hip_is_split_off_a_centred_pelvis_node_whose_points_all_lie_nearer_to_it():
    # hand on hip, 10 % missing, seed 42: once a join closed the hand's loop, the split ran
    # again on the pelvis node centred in its ball; the hand's and the left leg's axes met
    # 20 mm from it, 0.76 r deep, but all 1260 of its points lay nearer to the node, so the
    # split was dropped and the hip stayed fused (two branch nodes, 6.7 % off)
    count, hip = _hand_on_hip(42, missing=0.1)
    assert count == 3 and hip < 2.0, (count, hip)


def test_hip_is_split_off_after_a_cut_leg_joins_the_pelvis_node_on_the_loop():
    # hand on hip, 10 % missing, seed 135: a hole cut the left leg below the hip and the
    # leg joined the pelvis node after the body's split, which held the hand, the spine and
    # the other leg; no join closed a cycle, so the split did not run again and the hip
    # stayed fused (two branch nodes, 6.56 % off: `extract.centre_joined_junctions`)
    count, hip = _hand_on_hip(135, missing=0.1)
    assert count == 3 and hip < 2.0, (count, hip)
