"""Clean-up rules of the skeleton graph on hand-made graphs with known answers."""
from __future__ import annotations

import numpy as np

from skeleton.junctions import centre_junctions, merge_close_branch_nodes, split_junctions
from skeleton.simplification import (collapse_to_skeleton, narrow_cycle_nodes, prune_short_branches,
                                     zip_spurious_cycles)

from skeleton_shapes import capsule_union, end_gap, figure_skeleton, torus


def _chain(a, b, k):
    return [np.asarray(a, float) + t * (np.asarray(b, float) - a) for t in np.linspace(0, 1, k)]


def _star():
    # junction 0 at the origin; three long arms of 5 nodes (20 mm apart); one 8 mm spur
    nodes = [np.zeros(3)]
    edges = []
    for d in ([100, 0, 0], [-100, 0, 0], [0, 100, 0]):
        start = len(nodes)
        nodes += _chain(np.array(d) / 5, d, 5)
        edges += [[0, start]] + [[start + i, start + i + 1] for i in range(4)]
    nodes.append(np.array([0.0, 0.0, 8.0]))
    edges.append([0, len(nodes) - 1])
    return np.array(nodes), np.array(edges)


def test_short_spur_is_pruned_and_its_points_go_to_the_junction():
    nodes, edges = _star()
    radii = np.full(len(nodes), 10.0)
    labels = np.repeat(np.arange(len(nodes)), 10)
    new_labels, new_edges = prune_short_branches(nodes, edges, radii, labels, prune_factor=2.0)
    spur = len(nodes) - 1
    assert spur not in new_edges
    assert (new_labels[labels == spur] == 0).all()
    assert len(new_edges) == len(edges) - 1
    # a long arm that holds almost no points is a strip of surface, not a limb
    thin = labels.copy()
    thin[np.isin(labels, [11, 12, 13, 14, 15])] = 1
    _, e2 = prune_short_branches(nodes, edges, radii, thin, prune_factor=0.5, support_fraction=0.1)
    assert not np.isin(e2, [11, 12, 13, 14, 15]).any()


def _star_with_head(head_length: float, head_points: int):
    """`_star` whose spur is a one-node "head" `head_length` mm above the junction holding
    `head_points` points (the other 16 nodes 10 each)."""
    nodes, edges = _star()
    nodes[-1] = [0.0, 0.0, head_length]
    counts = np.full(len(nodes), 10)
    counts[-1] = head_points
    return nodes, edges, np.repeat(np.arange(len(nodes)), counts)


def test_a_short_leaf_holding_many_points_is_kept_unless_it_hangs_from_a_narrow_ring():
    # a head 1.5 radii from its junction (the collapse drew the chest up to it) holding 30
    # of the 190 points (16 %): kept with keep_factor 1.4, keep_share 5 %, where the length
    # rule alone (keep_share 0) removes it
    nodes, edges, labels = _star_with_head(15.0, 30)
    radii = np.full(len(nodes), 10.0)
    head = len(nodes) - 1
    _, kept = prune_short_branches(nodes, edges, radii, labels, 2.0, 0.1, keep_factor=1.4, keep_share=0.05)
    assert (kept == head).any(1).sum() == 1
    _, gone = prune_short_branches(nodes, edges, radii, labels, 2.0, 0.1, keep_factor=1.4, keep_share=0.0)
    assert not (gone == head).any()
    # ... not when it holds few points (5 of 165, 3 %), nor more than the median leaf (60:
    # a whole limb bunched up by the contraction), nor when it is shorter than keep_factor
    # radii (12 mm), nor when its junction is on a ring that zip_spurious_cycles may close
    # (the ring's tip becomes the end instead)
    for length, held, rings in ((15.0, 5, None), (15.0, 60, None), (12.0, 30, None),
                                (15.0, 30, np.arange(len(nodes)) == 0)):
        nodes, edges, labels = _star_with_head(length, held)
        _, out = prune_short_branches(nodes, edges, radii, labels, 2.0, 0.1, keep_factor=1.4, keep_share=0.05,
                                      rings=rings)
        assert not (out == head).any(), (length, held)


def _cross_with_head(head_points: int):
    """Junction 0 at the origin with four 100 mm arms of 5 nodes along ±x and ±y holding
    170, 215, 290 and 350 points, and a one-node head 17 mm above it (1.7 radii at radius
    10: between keep_factor 1.4 and prune_factor 2) holding `head_points`; the junction
    holds 100."""
    nodes, edges, counts = [np.zeros(3)], [], [100]
    for d, held in zip(([100, 0, 0], [-100, 0, 0], [0, 100, 0], [0, -100, 0]), (170, 215, 290, 350)):
        start = len(nodes)
        nodes += _chain(np.array(d) / 5, d, 5)
        edges += [[0, start]] + [[start + i, start + i + 1] for i in range(4)]
        counts += [held // 5] * 5
    nodes.append(np.array([0.0, 0.0, 17.0]))
    edges.append([0, len(nodes) - 1])
    counts.append(head_points)
    return np.array(nodes), np.array(edges), np.repeat(np.arange(len(nodes)), counts)


def test_a_short_leaf_is_weighed_against_the_median_of_the_other_leaves():
    # walk with 10 % missing, seed 83: the head (1.98 r) held the median of the five leaf
    # branches, so "fewer than the median leaf" could never hold for it; against the other
    # four (215 and 290 here: 252.5) a head of 220 points is kept, one of 260 (more than the
    # others' median: a limb bunched up) is not
    for held, kept in ((220, True), (260, False)):
        nodes, edges, labels = _cross_with_head(held)
        radii = np.full(len(nodes), 10.0)
        _, out = prune_short_branches(nodes, edges, radii, labels, 2.0, 0.1, keep_factor=1.4, keep_share=0.03)
        assert (out == len(nodes) - 1).any() == kept, held


def test_a_short_leaf_counts_the_points_its_junction_holds_beyond_it_on_its_side():
    # tpose with 0.3 % noise, seed 85: the collapse carried the head's ball down into the
    # neck's junction (4230 points, 21 % of the cloud) and left the head a one-node leaf of
    # its top (171 points, 1.75 r): fewer than keep_share and than support_fraction x the
    # median leaf, so it was pruned (4 ends, head end 55.9 % of the height away). Here the
    # cross's head (17 mm up, 1.7 radii, its points reaching 27 mm) holds 10 points and the
    # junction 100: 60 on a ring of its radius round it and 40 of the head's, 12-22 mm up,
    # which count for the head (50 points, 4.4 % of 1135): kept. Removed with those 40 on
    # the ring too, without the points, or with the 40 reaching past the head (20-40 mm up:
    # a body the junction holds on a spur's side, not a part the leaf ends)
    nodes, edges, labels = _cross_with_head(10)
    head = len(nodes) - 1
    rng = np.random.default_rng(3)
    d = rng.normal(size=(len(labels), 3))
    points = nodes[labels] + 10.0 * d / np.linalg.norm(d, axis=1)[:, None]
    ring = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    own = np.nonzero(labels == 0)[0]
    points[own] = 10.0 * np.column_stack([np.cos(ring), np.sin(ring), np.zeros(100)])
    carried, past = points.copy(), points.copy()
    carried[own[:40]] = np.column_stack([rng.uniform(-8, 8, (40, 2)), rng.uniform(12, 22, 40)])
    past[own[:40]] = np.column_stack([rng.uniform(-8, 8, (40, 2)), rng.uniform(20, 40, 40)])
    radii = np.full(len(nodes), 10.0)
    rules = (2.0, 0.1, 1.4, 0.03)
    assert points[labels == head, 2].max() < 27.0
    assert (prune_short_branches(nodes, edges, radii, labels, *rules, points=carried)[1] == head).any()
    for p in (points, None, past):
        assert not (prune_short_branches(nodes, edges, radii, labels, *rules, points=p)[1] == head).any()
    # hand on hip with 10 % missing, seed 70: a shoulder stub 2.03 r long (its arm a piece
    # that a hole cut off) held 203 points and its junction 289 beyond it, 2.7 % of the
    # cloud in all: not a part by keep_share, and the support rule reads the leaf's own
    # points (counted with the junction's it was kept, an end too many). Here a leaf 21 mm
    # up holding 10 points, with 20 of the junction's 12-22 mm up (30 < 34): removed
    stub = nodes.copy()
    stub[head] = (0.0, 0.0, 21.0)
    lifted = points.copy()
    lifted[labels == head] += (0.0, 0.0, 4.0)
    lifted[own[:20]] = carried[own[:20]]
    assert not (prune_short_branches(stub, edges, radii, labels, *rules, points=lifted)[1] == head).any()


def test_a_tpose_whose_head_the_collapse_carried_into_the_neck_keeps_its_head_end():
    # tpose with 0.3 % noise, seed 85 (the test above, end to end)
    sk, fig = figure_skeleton("humanoid", "tpose", 85, noise=0.003)
    assert len(sk.ends()) == 5 and len(sk.branch_nodes()) == 2
    assert end_gap(sk, fig, "head_end") < 2.0


def test_a_walk_whose_left_arm_joins_the_neck_through_a_hole_keeps_one_chest_junction():
    # walk with 10 % missing, seed 83: two holes over the left shoulder join the left arm to
    # the neck node; the head leaf (the median leaf) was pruned, the head came back as a
    # hidden leaf of the arm's node 56 mm above the chest node (5 ends, 3 branch nodes, the
    # chest 5.38 % of the height off). Kept, the neck and chest nodes merge
    sk, fig = figure_skeleton("humanoid", "walk", 83, missing=0.1)
    deg = np.bincount(sk.edges.ravel(), minlength=len(sk.nodes))
    chest = fig.joints[fig.joint_names.index("chest")]
    assert (deg == 1).sum() == 5 and (deg > 2).sum() == 2
    assert np.linalg.norm(sk.nodes[deg > 2] - chest, axis=1).min() < 0.03 * fig.height_mm


def test_a_short_leaf_holding_many_points_that_leaves_the_body_counts_its_end_radius():
    # a head 12 mm above its junction, shorter than keep_factor radii (14 mm), whose end node
    # is the centre of a ball as thick as the body (10 mm): it reaches 12 + 10 mm >=
    # prune_factor x 10 mm, and its points reach farther up than the junction's own (a ball
    # of 10 mm round the junction): kept when the points are given, removed by the length
    # rules without them
    nodes, edges, labels = _star_with_head(12.0, 30)
    head = len(nodes) - 1
    d = np.random.default_rng(0).normal(size=(len(labels), 3))
    points = nodes[labels] + 10.0 * d / np.linalg.norm(d, axis=1)[:, None]
    radii = np.full(len(nodes), 10.0)
    rules = (2.0, 0.1, 1.4, 0.05)
    assert (prune_short_branches(nodes, edges, radii, labels, *rules, points=points)[1] == head).any()
    assert not (prune_short_branches(nodes, edges, radii, labels, *rules)[1] == head).any()
    # ... not with a thinner end (7 mm: 12 + 7 < 20 mm), nor with an end whose ball holds the
    # junction (13 mm, more than its 12 mm from it), nor when the junction's points reach
    # farther that way (its ball 20 mm higher: a fold of the body that the junction holds)
    thin, thick = radii.copy(), radii.copy()
    thin[head], thick[head] = 7.0, 13.0
    body = points.copy()
    body[labels == 0, 2] += 20.0
    for r, p in ((thin, points), (thick, points), (radii, body)):
        assert not (prune_short_branches(nodes, edges, r, labels, *rules, points=p)[1] == head).any()


def _crouched_chest(head: np.ndarray, leaf_arm: bool = False, branches=([1, 0, -1], [-1, 0, -1], [0, 0.3, -1])):
    """A junction at the origin whose branches (by default three, all leaving it downwards:
    the chest of a crouch, two arms and the spine) have 5 nodes of 10 points each, 20 mm
    apart, and whose own points are a ring of 20 round it plus `head` (m, 3) mm; with
    `leaf_arm` the last branch is a single end node 40 mm away instead."""
    nodes, edges, counts = [np.zeros(3)], [], [20 + len(head)]
    for i, d in enumerate(branches):
        k = 1 if leaf_arm and i == len(branches) - 1 else 5
        u = np.asarray(d, float) / np.linalg.norm(d)
        start = len(nodes)
        nodes += [u * (20.0 * (i + 1) if k > 1 else 40.0) for i in range(k)]
        edges += [[0, start]] + [[start + i, start + i + 1] for i in range(k - 1)]
        counts += [10] * k
    nodes = np.array(nodes)
    labels = np.repeat(np.arange(len(nodes)), counts)
    rng = np.random.default_rng(1)
    points = nodes[labels] + 10.0 * rng.normal(size=(len(labels), 3)) / np.sqrt(3)
    ring = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    points[:20] = 10.0 * np.column_stack([np.cos(ring), np.sin(ring), np.zeros(20)])
    points[20:20 + len(head)] = head
    return nodes, np.array(edges), labels, points


def test_a_round_part_hidden_in_a_junction_gets_its_own_leaf():
    # crouch with 0.3 % noise, seeds 73 and 75: the collapse drew the chest junction into
    # the head ball, whose points it holds (23 and 18 % of the cloud), and no leaf stands
    # for the head. Here the junction holds a ball of 80 points of radius 12 mm 18 mm above
    # it, beyond all three branches: its points beyond them become a new leaf (node N) of
    # the junction, where pruning alone leaves the junction with its three branches
    rng = np.random.default_rng(0)
    d = rng.normal(size=(80, 3))
    ball = np.array([0.0, 0.0, 18.0]) + 12.0 * d / np.linalg.norm(d, axis=1)[:, None]
    nodes, edges, labels, points = _crouched_chest(ball)
    radii = np.full(len(nodes), 10.0)
    rules = (2.0, 0.1, 1.4, 0.03)
    out, e = prune_short_branches(nodes, edges, radii, labels, *rules, points=points)
    leaf = len(nodes)
    assert [0, leaf] in e.tolist() and np.bincount(e.ravel())[leaf] == 1
    assert (out == leaf).sum() >= 0.03 * len(labels) and (points[out == leaf, 2] > 6.0).all()
    plain, e0 = prune_short_branches(nodes, edges, radii, labels, *rules)
    assert np.array_equal(plain, labels) and len(e0) == len(edges)
    # ... not for fewer points than keep_share, nor for a flat flap (an ear: 80 points in
    # the plane y = 0), nor when a neighbour of the junction is an end (what lies beyond a
    # limb's last stretch is its tip, which `refine_ends` finds), nor at a node whose two
    # branches are 117 degrees apart (a bent trunk: the mean of their unit directions is
    # 0.52 long, under ONE_SIDE) with the ball 30 mm beyond it
    flap = ball * np.array([1.0, 0.0, 1.0])
    bent = ([np.cos(np.radians(31.5)), 0, np.sin(np.radians(31.5))],
            [-np.cos(np.radians(31.5)), 0, np.sin(np.radians(31.5))])
    low = ball - np.array([0.0, 0.0, 48.0])
    for head, share, leaf_arm, branches in ((ball, 0.4, False, None), (flap, 0.03, False, None),
                                            (ball, 0.03, True, None), (low, 0.03, False, bent)):
        nodes, edges, labels, points = (_crouched_chest(head, leaf_arm) if branches is None
                                        else _crouched_chest(head, leaf_arm, branches))
        out, e = prune_short_branches(nodes, edges, np.full(len(nodes), 10.0), labels, 2.0, 0.1, 1.4, share,
                                      points=points)
        assert out.max() < len(nodes) and e.max() < len(nodes), (share, leaf_arm)


def test_a_crouch_whose_chest_junction_holds_the_head_gets_its_head_end():
    # crouch with 0.3 % noise, seed 75: the collapse put the chest junction at the head's
    # centre (18 % of the points), the head was no leaf (4 ends, head end 77.6 % of the
    # height away); `prune_short_branches` gives the head's points beyond the junction a
    # leaf (`_hidden_leaves`)
    sk, fig = figure_skeleton("humanoid", "crouch", 75, noise=0.003)
    assert len(sk.ends()) == 5 and len(sk.branch_nodes()) == 2
    assert end_gap(sk, fig, "head_end") < 2.0


def test_narrow_cycle_nodes_are_those_the_zip_closes():
    # the head loop of the zip test below (6 mm wide on a body of radius 10) and a ring of
    # radius 40 through the same junction (node 0, at the origin)
    left = _chain([0, -3, 0], [0, -3, 60], 4)
    right = _chain([0, 3, 60], [0, 3, 0], 4)
    a = np.linspace(0, 2 * np.pi, 12, endpoint=False)[1:]
    wide = np.column_stack([40 * np.cos(a) - 40, np.zeros(11), 40 * np.sin(a)])
    nodes = np.array([np.zeros(3), *left, np.array([0, 0, 66.0]), *right, *wide])
    ring = [0, *range(10, 21)]
    edges = [[i, i + 1] for i in range(9)] + [[9, 0]] + [[ring[i], ring[(i + 1) % 12]] for i in range(12)]
    narrow = narrow_cycle_nodes(nodes, np.array(edges), np.full(len(nodes), 10.0), cycle_factor=2.5)
    assert narrow[:10].all() and not narrow[10:].any()


def test_narrow_loop_is_zipped_from_its_tip_and_a_wide_one_kept():
    # a "head" loop: two paths from a junction up to a tip 60 mm above, 6 mm apart, on a
    # body of radius 10; it must become one path up the middle with the tip an end
    left = _chain([0, -3, 0], [0, -3, 60], 4)
    right = _chain([0, 3, 60], [0, 3, 0], 4)
    nodes = np.array([np.zeros(3), *left, np.array([0, 0, 66.0]), *right, np.array([0, 0, -80.0]),
                      np.array([60, 0, 0.0])])
    ring = list(range(0, 10))
    edges = [[ring[i], ring[i + 1]] for i in range(9)] + [[9, 0], [0, 10], [0, 11]]
    radii = np.full(len(nodes), 10.0)
    labels = np.arange(len(nodes))
    new_labels, out = zip_spurious_cycles(nodes, np.array(edges), radii, labels, cycle_factor=2.5)
    used = np.unique(new_labels)
    deg = np.bincount(out.ravel(), minlength=len(nodes))
    assert len(out) == len(used) - 1                  # a tree
    assert deg[new_labels[5]] == 1                    # the tip (0, 0, 66) is an end again
    # the two sides are merged pairwise at equal heights: 1 with 9, ..., 4 with 6
    assert all(new_labels[a] == new_labels[b] for a, b in ((1, 9), (2, 8), (3, 7), (4, 6)))
    assert deg[new_labels[0]] == 3 and new_labels[10] == 10 and new_labels[11] == 11
    # the same loop around a body of radius 1 mm encloses empty space: kept
    kept_labels, kept = zip_spurious_cycles(nodes, np.array(edges), np.full(len(nodes), 1.0), labels,
                                            cycle_factor=2.5)
    assert len(kept) == len(edges) and np.array_equal(kept_labels, labels)


def _ring(R: float, count: int) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, count, endpoint=False)
    return np.column_stack([R * np.cos(a), R * np.sin(a), np.zeros(count)])


def test_ring_round_a_narrow_handle_is_kept_and_one_inside_a_body_zipped():
    # the core ring of a torus with R = 2 r: loop radius / node radius = 2 < cycle_factor,
    # so the radius alone zips it; its points put a wall between the ring's centre and its
    # nodes (the hole's inner side), so it is a handle and stays a cycle
    nodes = _ring(20.0, 12)
    edges = np.array([[i, (i + 1) % 12] for i in range(12)])
    radii = np.full(12, 10.0)
    pts = torus(20.0, 10.0, 6000, seed=3)
    labels = np.argmin(np.linalg.norm(pts[:, None, :2] / np.linalg.norm(pts[:, None, :2], axis=2, keepdims=True)
                                      * 20.0 - nodes[None, :, :2], axis=2), axis=1)
    kept_labels, kept = zip_spurious_cycles(nodes, edges, radii, labels, 2.5, pts)
    assert len(kept) == 12 and np.array_equal(kept_labels, labels)
    _, zipped = zip_spurious_cycles(nodes, edges, radii, labels, 2.5)
    assert len(zipped) == len(np.unique(zipped)) - 1          # without the points: zipped
    # the same ring inside a sphere of radius 35 (a hole in the sampling of a body): no wall
    # between its centre and its nodes, zipped
    rng = np.random.default_rng(4)
    ball = rng.normal(size=(6000, 3))
    ball = 35.0 * ball / np.linalg.norm(ball, axis=1, keepdims=True)
    labels = np.argmin(np.linalg.norm(ball[:, None] - nodes[None], axis=2), axis=1)
    _, inside = zip_spurious_cycles(nodes, edges, radii, labels, 2.5, ball)
    assert len(inside) == len(np.unique(inside)) - 1          # a tree


def test_ring_around_a_hole_in_a_chest_becomes_one_junction():
    # a hole in the chest's sampling: the spine (node 0) ends in a ring that goes up either
    # side, past one arm each (nodes 2 and 8), up the neck to the top of the head (node 5);
    # zipped from the head down, the arms leave one node and the head is an end again
    ring = [[0, 0, 0], [-12, 0, 10], [-14, 0, 25], [-6, 0, 45], [-3, 0, 70], [0, 0, 90],
            [3, 0, 70], [6, 0, 45], [14, 0, 25], [12, 0, 10]]
    nodes = np.array(ring + [[0, 0, -40], [-60, 0, 20], [60, 0, 20]], float)
    edges = [[i, (i + 1) % 10] for i in range(10)] + [[0, 10], [2, 11], [8, 12]]
    radii = np.full(len(nodes), 15.0)
    new_labels, out = zip_spurious_cycles(nodes, np.array(edges), radii, np.arange(len(nodes)), 2.5)
    deg = np.bincount(out.ravel(), minlength=len(nodes))
    assert new_labels[2] == new_labels[8] and deg[new_labels[2]] == 4
    assert deg[new_labels[5]] == 1 and len(out) == len(np.unique(new_labels)) - 1


def test_split_junction_is_merged_but_a_loop_is_not_closed():
    nodes, edges = _star()
    # the third arm and the spur hang from a second junction 5 mm from the first
    nodes = np.vstack([nodes, [5.0, 0, 0]])
    j2 = len(nodes) - 1
    edges = np.array([e for e in edges.tolist() if e not in ([0, 11], [0, 16])] + [[0, j2], [j2, 11], [j2, 16]])
    radii = np.full(len(nodes), 10.0)
    labels = np.arange(len(nodes))
    new_labels, new_edges = merge_close_branch_nodes(nodes, edges, radii, labels, merge_factor=2.0)
    assert new_labels[j2] == new_labels[0]
    deg = np.bincount(new_edges.ravel())
    assert deg.max() == 4 and (deg > 2).sum() == 1
    # a 5 mm loop between the two junctions would be lost by the merge: not merged. The
    # path 0-j2 is then on a cycle, but the arm along -x runs through j2 (halves of one
    # junction, `_limb_runs_through`): only the cycle count stops it
    looped = np.vstack([edges, [[0, 16]]])
    lab2, e2 = merge_close_branch_nodes(nodes, looped, radii, labels, merge_factor=2.0)
    assert len(e2) - len(np.unique(lab2)) + 1 == 1


def test_junctions_on_a_handle_are_not_merged():
    # the same split junction, but the third arm's tip is joined back to the first arm: a
    # handle (an arm resting on the hip) that meets the body at a junction of its own 1.2 r
    # beside the other, off the axis of the other's leaf arm (a hip beside the pelvis)
    nodes, edges = _star()
    nodes[16] = [0.0, 0.0, 20.0]
    nodes = np.vstack([nodes, [0.0, 0.0, 12.0]])
    j2 = len(nodes) - 1
    edges = [e for e in edges.tolist() if e not in ([0, 11], [0, 16])] + [[0, j2], [j2, 11], [j2, 16]]
    edges = np.array(edges + [[15, 5]])
    radii = np.full(len(nodes), 10.0)
    labels = np.arange(len(nodes))
    new_labels, new_edges = merge_close_branch_nodes(nodes, edges, radii, labels, merge_factor=2.0)
    assert new_labels[j2] != new_labels[0] and len(new_edges) == len(edges)
    # on that axis (5 mm along it), the leaf arm runs through both: halves of one junction
    nodes[j2] = [5.0, 0.0, 0.0]
    new_labels, new_edges = merge_close_branch_nodes(nodes, edges, radii, labels, merge_factor=2.0)
    assert new_labels[j2] == new_labels[0] and len(new_edges) == len(edges) - 1


def test_branch_node_is_centred_in_a_pelvis_between_parallel_legs():
    # a wide pelvis (capsule along x, radius 25) with a spine up and two legs down, all
    # parallel: the branches' axes meet nowhere; the largest inscribed ball is at the
    # pelvis centre (0, 0, 0). The branch node starts 22 mm low, at the crotch.
    shape = [((-20, 0, 0), (20, 0, 0), 25.0), ((0, 0, 0), (0, 0, 150), 12.0),
             ((20, 0, 0), (20, 0, -150), 10.0), ((-20, 0, 0), (-20, 0, -150), 10.0)]
    pts = capsule_union(shape, 20000, seed=3)
    spine = [[0, 0, z] for z in (10, 40, 70, 100, 130)]
    legs = [[x, 0, z] for x in (20, -20) for z in (-30, -60, -90, -120)]
    nodes = np.array([[0.0, 0.0, -22.0], *spine, *legs])
    edges = [[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [0, 6], [6, 7], [7, 8], [8, 9],
             [0, 10], [10, 11], [11, 12], [12, 13]]
    radii = np.full(len(nodes), 15.0)
    labels = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=2), axis=1)
    _, out, out_edges, _ = centre_junctions(pts, labels, nodes, np.array(edges), radii)
    assert np.linalg.norm(out[0]) < 3.0, out[0]
    assert np.array_equal(out[1:], nodes[1:]) and np.array_equal(out_edges, np.sort(edges, 1))
    # on a tube of even thickness the depth is flat: the node stays where it is
    tube = capsule_union([((0, 0, -200), (0, 0, 200), 20.0)], 8000, seed=4)
    line = np.array([[0, 0, z] for z in np.linspace(-150, 150, 13)] + [[15, 0, 0.0], [0, 15, 0.0]])
    star = np.array([[i, i + 1] for i in range(12)] + [[6, 13], [6, 14]])
    tube_labels = np.argmin(np.linalg.norm(tube[:, None] - line[None], axis=2), axis=1)
    _, moved, _, _ = centre_junctions(tube, tube_labels, line, star, np.full(len(line), 20.0))
    assert len(moved) == len(line) and np.linalg.norm(moved[6] - line[6]) < 5.0


def test_collapse_of_a_triangle_strip_leaves_a_path():
    # a strip of triangles along x: two rows of nodes, every quad split in two
    top = np.column_stack([np.arange(10) * 10.0, np.zeros(10), np.full(10, 2.0)])
    bottom = np.column_stack([np.arange(10) * 10.0 + 5, np.zeros(10), np.zeros(10)])
    pos = np.vstack([top, bottom])
    edges = [[i, i + 1] for i in range(9)] + [[10 + i, 11 + i] for i in range(9)] + \
        [[i, 10 + i] for i in range(10)] + [[i + 1, 10 + i] for i in range(9)]
    owner, kept_edges, kept = collapse_to_skeleton(pos, np.array(edges))
    # no triangle left
    adj = [set() for _ in range(len(pos))]
    for a, b in kept_edges:
        adj[a].add(b)
        adj[b].add(a)
    assert not any(adj[a] & adj[b] for a, b in kept_edges)
    assert len(kept_edges) == len(kept) - 1           # a tree: a path along the strip
    assert np.ptp(pos[kept, 0]) > 60.0
    assert set(owner.tolist()) == set(kept.tolist())


def _annulus_round_a_triangular_hole():
    # inner ring: 3 nodes round the hole (a 3-cycle that is no face); outer ring: 6 nodes;
    # the band between them triangulated
    inner = [[10 * np.cos(a), 10 * np.sin(a), 0.0] for a in np.radians([0, 120, 240])]
    outer = [[25 * np.cos(a), 25 * np.sin(a), 0.0] for a in np.radians(np.arange(0, 360, 60))]
    faces = []
    for k in range(3):
        o0, o1, o2 = 3 + 2 * k, 3 + 2 * k + 1, 3 + (2 * k + 2) % 6
        faces += [[k, o0, o1], [k, o1, o2], [k, (k + 1) % 3, o2]]
    faces = np.array(faces)
    edges = np.unique(np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [0, 2]]]), 1), axis=0)
    return np.array(inner + outer), edges, faces


def test_collapse_over_faces_keeps_a_ring_round_a_hole_that_has_three_nodes():
    pos, edges, faces = _annulus_round_a_triangular_hole()
    _, kept_edges, kept = collapse_to_skeleton(pos, edges, faces=faces)
    assert len(kept_edges) == len(kept)              # one cycle: the ring round the hole
    # any three mutually connected nodes taken for a triangle: the hole's 3-cycle collapses
    _, tree_edges, tree = collapse_to_skeleton(pos, edges)
    assert len(tree_edges) == len(tree) - 1


def _fused_junction(arms_above: bool):
    """A valence-4 node at the origin (radius 14 mm) with a spine up and two legs down
    (x = ±17 mm); the fourth branch is either a hand's, coming down at 45° onto the left
    leg's axis at (17, 0, -10), or a T of two arms along z = 14 whose axis crosses the
    trunk's one radius above the node (a T-pose chest, one junction). Returns the skeleton,
    the surface points of the capsules and each point's nearest node."""
    nodes = [np.zeros(3)]
    edges = []
    # the trunk is thinner than the node's radius in the T, so that only the third branch
    # through the meeting point tells the T from a hip (depth at the meeting point 0.8 r)
    capsules = [((0, 0, -10), (0, 0, 200), 11.0 if arms_above else 14.0), ((17, 0, -10), (17, 0, -200), 10.0),
                ((-17, 0, -10), (-17, 0, -200), 10.0)]
    chains = [((0, 0, 20), (0, 0, 200)), ((17, 0, -25), (17, 0, -200)), ((-17, 0, -25), (-17, 0, -200))]
    if arms_above:
        capsules += [((0, 0, 14), (150, 0, 14), 8.0), ((0, 0, 14), (-150, 0, 14), 8.0)]
        chains += [((20, 0, 14), (150, 0, 14)), ((-20, 0, 14), (-150, 0, 14))]
    else:
        hip, up = np.array([17.0, 0, -10]), np.array([1.0, 0, 1]) / np.sqrt(2)
        capsules.append((tuple(hip), tuple(hip + 140 * up), 6.0))
        chains.append((tuple(hip + 25 * up), tuple(hip + 140 * up)))
    for a, b in chains:
        start = len(nodes)
        nodes += _chain(a, b, 8)
        edges += [[0, start]] + [[start + i, start + i + 1] for i in range(7)]
    nodes = np.array(nodes)
    pts = capsule_union(capsules, 12000, seed=5)
    labels = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=2), axis=1)
    radii = np.full(len(nodes), 10.0)
    radii[0] = 14.0
    return nodes, np.array(edges), radii, pts, labels


def test_hand_fused_into_the_pelvis_is_split_off_at_the_hip():
    nodes, edges, radii, pts, labels = _fused_junction(arms_above=False)
    new_labels, new_nodes, new_edges = split_junctions(pts, labels, nodes, edges, radii)
    assert len(new_nodes) == len(nodes) + 1
    deg = np.bincount(new_edges.ravel(), minlength=len(new_nodes))
    hip = len(nodes)
    assert deg[0] == 3 and deg[hip] == 3
    assert np.linalg.norm(new_nodes[hip] - [17, 0, -10]) < 0.3 * radii[0]
    # the hip takes the hand's and the left leg's branches, the pelvis keeps spine and right leg
    hand_first, left_leg_first = 1 + 3 * 8, 1 + 8
    assert {hand_first, left_leg_first, 0} == set(new_edges[(new_edges == hip).any(1)].ravel()) - {hip}
    assert (new_labels == hip).any() and (new_labels == 0).any()


def test_four_way_junction_whose_branches_meet_at_one_point_is_not_split():
    # the arms' axis crosses the trunk's at (0, 0, 14): all four branches meet there, so the
    # node is misplaced (refine_junctions' business), not two junctions
    nodes, edges, radii, pts, labels = _fused_junction(arms_above=True)
    new_labels, new_nodes, new_edges = split_junctions(pts, labels, nodes, edges, radii)
    assert len(new_nodes) == len(nodes)
    assert np.array_equal(new_edges, edges) and np.array_equal(new_labels, labels)


def test_a_head_on_a_neck_drawn_short_by_a_raised_arm_keeps_its_end():
    # wave with 0.3 % noise, seed 20: the raised arm drew the junction up to the neck and
    # the head is a short leaf of it; prune_short_branches' end-radius rule (given the
    # points by extract._prune) keeps it (4 ends and the head end 26.7 % of the height
    # away without it). Seed 16, where the rule was found, keeps its head without it since
    # the contraction stops on spread_grew (c088339)
    sk, fig = figure_skeleton("humanoid", "wave", 20, noise=0.003)
    assert len(sk.ends()) == 5
    assert end_gap(sk, fig, "head_end") < 2.0


def test_a_spur_on_the_pelvis_does_not_count_the_root_of_the_leg_beside_it():
    # hand on hip with 10 % missing, seed 108: a spur 1.29 r long on the pelvis node, whose
    # points beyond the pelvis on its side were mostly the right leg's root (689 of them,
    # 3.7 % of the cloud, 450 nearer the spur's way than the leg's), was kept as a fifth end
    sk, fig = figure_skeleton("humanoid", "hand_on_hip", 108, missing=0.1)
    assert len(sk.ends()) == 4 and len(sk.branch_nodes()) == 3
