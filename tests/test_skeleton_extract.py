"""Skeleton extraction end to end on closed-form shapes with known curve skeletons."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from skeleton.errors import ComponentsError, InputError
from skeleton.extract import MIN_POINTS, centre_branch_nodes, extract_skeleton, join_facing_ends, run_extraction
from skeleton.neighbourhood import local_delaunay_one_rings
from skeleton.preview import render_preview
from skeleton.simplification import refine_embedding

from skeleton_shapes import Y_SHAPE, capsule_union, segment_distance, torus

OFFSET = np.array([500.0, -300.0, 50.0])   # nothing may depend on where the origin is
Y_SEGMENTS = [(np.add(a, OFFSET), np.add(b, OFFSET)) for a, b, _ in Y_SHAPE]


@pytest.fixture(scope="module")
def y_result():
    pts = capsule_union(Y_SHAPE, 4000, seed=5) + OFFSET
    return pts, run_extraction(pts)


def test_y_topology_is_three_ends_one_junction_no_cycle(y_result):
    _, res = y_result
    s = res.skeleton
    assert len(s.ends()) == 3
    assert len(s.branch_nodes()) == 1
    assert s.cycle_count() == 0 and s.component_count() == 1
    assert s.root == int(s.branch_nodes()[0])


def test_y_nodes_lie_on_the_true_axes(y_result):
    pts, res = y_result
    s = res.skeleton
    height = np.ptp(pts[:, 2])
    d = segment_distance(s.nodes, Y_SEGMENTS)
    assert d.mean() < 0.005 * height
    assert np.percentile(d, 95) < 0.015 * height
    junction = s.nodes[s.branch_nodes()[0]]
    assert np.linalg.norm(junction - (OFFSET + [0, 0, 400])) < 0.04 * height
    # ends at the capsule tips' centres (the bone ends), within a few % of the height
    tips = OFFSET + np.array([[0, 0, 0], [200, 0, 600], [-200, 0, 600]])
    ends = s.nodes[s.ends()]
    gap = np.linalg.norm(ends[:, None] - tips[None], axis=2).min(0)
    assert (gap < 0.02 * height).all(), gap


def test_y_every_point_belongs_to_one_node_and_radii_match(y_result):
    pts, res = y_result
    s = res.skeleton
    ids = np.concatenate(s.points)
    assert np.array_equal(np.sort(ids), np.arange(len(pts)))
    # the radius of a node on the stem is ≈ 40 mm, on an arm ≈ 30 mm
    d_stem = segment_distance(s.nodes, Y_SEGMENTS[:1])
    stem = (d_stem < 5) & (s.nodes[:, 2] - OFFSET[2] > 80) & (s.nodes[:, 2] - OFFSET[2] < 300)
    assert stem.sum() >= 2
    np.testing.assert_allclose(s.radii[stem], 40.0, rtol=0.1)
    mid_arm = (np.abs(s.nodes[:, 0] - OFFSET[0]) > 80) & (np.abs(s.nodes[:, 0] - OFFSET[0]) < 160)
    assert mid_arm.sum() >= 2
    np.testing.assert_allclose(s.radii[mid_arm], 30.0, rtol=0.1)


def test_torus_gives_one_cycle_on_its_core_circle():
    R, r = 200.0, 40.0
    pts = torus(R, r, 4000, seed=2) + OFFSET
    s = extract_skeleton(pts)
    assert s.cycle_count() == 1
    assert len(s.ends()) == 0 and len(s.branch_nodes()) == 0
    q = s.nodes - OFFSET
    d = np.hypot(np.hypot(q[:, 0], q[:, 1]) - R, q[:, 2])
    assert d.mean() < 0.01 * 2 * (R + r)
    assert d.max() < 0.03 * 2 * (R + r)
    # the loop goes all the way round
    angles = np.sort(np.arctan2(q[:, 1], q[:, 0]))
    assert np.diff(np.r_[angles, angles[0] + 2 * np.pi]).max() < np.pi / 4


def test_parallel_tubes_a_few_samples_apart_stay_apart():
    # Two parallel capsules whose surfaces are 20 mm (≈ 3 sample spacings) apart: D does
    # not connect them, so their skeletons stay apart however the contraction moves points.
    caps = [((0, 0, 0), (0, 0, 400), 30.0), ((80, 0, 0), (80, 0, 400), 30.0)]
    pts = capsule_union(caps, 4000, seed=4) + OFFSET
    res = run_extraction(pts, components="all")
    s = res.skeleton
    assert len(res.component_sizes) == 2
    assert s.component_count() == 2 and s.cycle_count() == 0 and len(s.ends()) == 4
    d = segment_distance(s.nodes, [(np.add(a, OFFSET), np.add(b, OFFSET)) for a, b, _ in caps])
    assert d.max() < 5.0


def test_components_option(tmp_path):
    big = capsule_union([((0, 0, 0), (0, 0, 300), 30.0)], 3000, seed=6)
    small = capsule_union([((400, 0, 0), (400, 0, 100), 20.0)], 600, seed=7)
    pts = np.vstack([big, small]) + OFFSET
    with pytest.raises(ComponentsError, match="2 disconnected components") as info:
        run_extraction(pts, components="error")
    assert info.value.sizes == [3000, 600]
    largest = run_extraction(pts)                     # default "largest"
    assert largest.component_sizes == [3000, 600]
    assert np.array_equal(largest.skipped_points, np.arange(3000, 3600))
    assert largest.skeleton.component_count() == 1
    both = run_extraction(pts, components="all")
    assert both.skeleton.component_count() == 2 and len(both.skipped_points) == 0
    with pytest.raises(InputError, match="components="):
        run_extraction(pts, components="some")


def test_duplicates_are_merged_and_every_copy_is_listed():
    pts = capsule_union(Y_SHAPE, 3000, seed=8) + OFFSET
    dup = np.vstack([pts, pts[:200]])
    res = run_extraction(dup)
    assert res.duplicates_merged == 200
    s = res.skeleton
    owner = np.empty(len(dup), int)
    for i, p in enumerate(s.points):
        owner[p] = i
    assert np.array_equal(np.sort(np.concatenate(s.points)), np.arange(len(dup)))
    assert np.array_equal(owner[3000:], owner[:200])
    assert len(s.ends()) == 3 and len(s.branch_nodes()) == 1


@pytest.mark.parametrize("bad, message", [
    (np.zeros((0, 3)), "at least"),
    (np.zeros((10, 3)) + np.arange(10)[:, None], "10 points"),
    (np.zeros((100, 2)), r"shape \(n, 3\)"),
    ("points", "numeric"),
])
def test_bad_input_is_named(bad, message):
    with pytest.raises(InputError, match=message):
        extract_skeleton(bad)


def test_nan_is_reported_with_its_index():
    pts = capsule_union(Y_SHAPE, 500, seed=9)
    pts[17, 1] = np.nan
    pts[40, 0] = np.inf
    with pytest.raises(InputError, match=r"2 of 500 points .*\(first at index 17\)"):
        extract_skeleton(pts)


def test_all_copies_of_one_point_is_too_few():
    with pytest.raises(InputError, match="1 distinct points"):
        extract_skeleton(np.ones((200, 3)))


def test_collinear_points_are_named():
    line = np.column_stack([np.linspace(0, 100, 500), np.zeros(500), np.zeros(500)])
    with pytest.raises(InputError, match="collinear"):
        extract_skeleton(line)


def test_bad_k():
    pts = capsule_union(Y_SHAPE, 500, seed=9)
    with pytest.raises(InputError, match="k=2"):
        extract_skeleton(pts, k=2)


def test_preview_png_has_three_panels(tmp_path, y_result):
    pts, res = y_result
    out = render_preview(pts, res.skeleton, tmp_path / "p.png", panel_px=300)
    img = cv2.imread(str(out))
    assert img.shape == (300, 900, 3)
    # skeleton edges are drawn in red over a white background with grey points
    red = (img[:, :, 2] > 180) & (img[:, :, 1] < 80) & (img[:, :, 0] < 80)
    assert red[:, :300].sum() > 100 and red[:, 300:600].sum() > 50 and red[:, 600:].sum() > 100


def test_a_limb_tip_cut_off_by_a_hole_is_joined_to_its_end():
    # A 25 mm slab missing across one arm of the Y, 60–35 mm short of the arm's end, cuts
    # its tip off: D has a second, small component. Its skeleton continues the arm's end,
    # so the arm ends at its cap's centre (200, 0, 600) instead of at the edge of the hole.
    # `attach_piece` joins it; without it another join does (`join_limb`), so the rule
    # alone is tested on T pose with 10 % missing, seed 4, in test_skeleton_pieces.py.
    pts = capsule_union(Y_SHAPE, 4000, seed=5)
    a, b = np.array([0.0, 0.0, 400.0]), np.array([200.0, 0.0, 600.0])
    u = (b - a) / np.linalg.norm(b - a)
    along = (pts - a) @ u
    cut = (along > np.linalg.norm(b - a) - 60) & (along < np.linalg.norm(b - a) - 35) & (pts[:, 0] > 0)
    pts = pts[~cut] + OFFSET
    res = run_extraction(pts)
    s = res.skeleton
    assert len(res.component_sizes) == 2 and res.component_sizes[1] < 0.1 * len(pts)
    assert len(res.skipped_points) == 0
    assert len(s.ends()) == 3 and len(s.branch_nodes()) == 1
    assert s.cycle_count() == 0 and s.component_count() == 1
    tip = b + OFFSET
    assert np.linalg.norm(s.nodes[s.ends()] - tip, axis=1).min() < 0.02 * np.ptp(pts[:, 2])


def test_branch_nodes_leave_a_far_anchor_for_their_normal_lines():
    # A tube of radius 10 along z in five slabs; the anchors (contracted positions) lie 30 mm
    # off the axis, as the crouched humanoid's torso does. One pass of the embedding keeps
    # ~9 % of that offset; the branch nodes are then centred, and the ends left alone.
    pts = capsule_union([((0, 0, 0), (0, 0, 100), 10.0)], 4000, seed=4)
    normals = local_delaunay_one_rings(pts, 10).normals
    labels = np.clip(np.round((pts[:, 2] - 10) / 20), 0, 4).astype(np.int64)
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    anchors = np.column_stack([np.full(5, 30.0), np.zeros(5), 10.0 + 20.0 * np.arange(5)])
    once = refine_embedding(pts, normals, labels, anchors, 0.05)
    off_axis = np.linalg.norm(once[:, :2], axis=1)
    assert (off_axis[1:4] > 2.0).all()
    out = centre_branch_nodes(pts, normals, labels, once, edges, 0.05)
    assert (np.linalg.norm(out[1:4, :2], axis=1) < 0.3).all()
    assert np.array_equal(out[[0, 4]], once[[0, 4]])


def test_a_thin_limb_cut_across_by_a_wide_hole_is_joined_to_its_end():
    # A Y with arms of radius 12; a 60 mm slab (5 radii, more than `attach_factor`) is
    # missing across one arm, 130–70 mm short of its end. The tip lies on the arm's axis
    # beyond the gap, which is shorter than the arm left on the body, so it is joined
    # (`attach_piece`'s wide case; the shape is joined without that case too, so the rule
    # alone is tested on rest with 10 % missing, seed 44, in test_skeleton_pieces.py).
    shape = [((0, 0, 0), (0, 0, 300), 30.0), ((0, 0, 300), (177, 0, 477), 12.0), ((0, 0, 300), (-177, 0, 477), 12.0)]
    pts = capsule_union(shape, 8000, seed=6)
    a, b = np.array([0.0, 0.0, 300.0]), np.array([177.0, 0.0, 477.0])
    u = (b - a) / np.linalg.norm(b - a)
    along = (pts - a) @ u
    cut = (along > np.linalg.norm(b - a) - 130) & (along < np.linalg.norm(b - a) - 70) & (pts[:, 0] > 0)
    pts = pts[~cut]
    res = run_extraction(pts)
    s = res.skeleton
    assert len(res.component_sizes) == 2 and len(res.skipped_points) == 0
    assert len(s.ends()) == 3 and len(s.branch_nodes()) == 1 and s.component_count() == 1
    assert np.linalg.norm(s.nodes[s.ends()] - b, axis=1).min() < 0.02 * np.ptp(pts[:, 2])


def test_a_ring_cut_across_by_a_hole_stays_a_ring():
    # A 50 mm slab missing across a ring (core radius 200, tube 20): D stays in one piece,
    # its skeleton is a path whose two ends face each other across the gap (about 10
    # degrees off their axes). Joined, it is one cycle on the core circle again
    # (`join_facing_ends`, or `join_stumps` without it: the rule alone is tested on hand
    # on hip with 10 % missing, seed 6, in test_skeleton_pieces.py).
    pts = torus(200.0, 20.0, 4000, seed=2)
    pts = pts[~((pts[:, 0] > 0) & (np.abs(pts[:, 1]) < 25.0))] + OFFSET
    res = run_extraction(pts)
    s = res.skeleton
    assert res.component_sizes == [len(pts)]
    assert s.cycle_count() == 1 and len(s.ends()) == 0 and len(s.branch_nodes()) == 0
    q = s.nodes - OFFSET
    assert np.abs(np.hypot(q[:, 0], q[:, 1]) - 200.0).max() < 10.0


def test_two_ends_side_by_side_are_not_joined():
    # Legs of an arch, their surfaces 30 mm (2 radii) apart, like a crouch's feet: each
    # end sees the other at right angles to its axis, so the arch keeps its two ends.
    caps = [((0, 0, 0), (0, 0, 300), 15.0), ((60, 0, 0), (60, 0, 300), 15.0), ((0, 0, 300), (60, 0, 300), 15.0)]
    s = extract_skeleton(capsule_union(caps, 5000, seed=3) + OFFSET)
    assert len(s.ends()) == 2 and s.cycle_count() == 0


def test_a_tip_too_small_to_contract_is_joined_at_the_centre_of_its_cap():
    # A 48 mm slab missing across one arm of the Y (radius 30), from 30 mm short of the
    # end of its axis to 18 mm beyond: the 43 points of the tip's cap left beyond it are a
    # component too small to skeletonise (< MIN_POINTS). Their normal lines meet at the
    # cap's centre (200, 0, 600), which becomes the arm's end; left out, the arm ended at
    # the hole's near side, and at their centroid the end would lie 24 mm beyond.
    pts = capsule_union(Y_SHAPE, 4000, seed=5)
    a, b = np.array([0.0, 0.0, 400.0]), np.array([200.0, 0.0, 600.0])
    length = np.linalg.norm(b - a)
    along = (pts - a) @ ((b - a) / length)
    pts = pts[~((along > length - 30) & (along < length + 18) & (pts[:, 0] > 0))] + OFFSET
    res = run_extraction(pts, fill_holes=False)   # filled, the tip is no component of its own
    s = res.skeleton
    assert res.component_sizes[1] < MIN_POINTS and len(res.skipped_points) == 0
    assert len(s.ends()) == 3 and len(s.branch_nodes()) == 1 and s.component_count() == 1
    assert np.linalg.norm(s.nodes[s.ends()] - (b + OFFSET), axis=1).min() < 5.0


def _rings_at(xs: np.ndarray, first_label: int) -> tuple[np.ndarray, np.ndarray]:
    """12 points on a 5 mm ring in the y-z plane around each x of `xs` (mm), labelled from
    `first_label` on, one label per ring."""
    t = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    pts = np.vstack([np.column_stack([np.full(12, x), 5 * np.cos(t), 5 * np.sin(t)]) for x in xs])
    return pts, np.repeat(first_label + np.arange(len(xs)), 12)


def test_an_end_facing_another_across_a_gap_is_joined_unless_a_third_part_lies_nearer():
    # Two straight branches along x, their ends at x = −20 (pointing +x) and x = 40
    # (pointing −x), 60 mm apart, less than either branch (80 mm). Alone they are joined
    # (one limb cut by a hole); with a third part's node between them at x = 10 (an arm's
    # stump facing the chest, with the head beyond it: hand_on_hip/missing seed 7), the
    # nearer part is what the end points at, and nothing is joined.
    left, right = np.array([-100.0, -80, -60, -40, -20]), np.array([120.0, 100, 80, 60, 40])
    pl, ll = _rings_at(left, 0)
    pr, lr = _rings_at(right, 5)
    nodes = np.column_stack([np.r_[left, right], np.zeros(10), np.zeros(10)])
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [5, 6], [6, 7], [7, 8], [8, 9]])
    got = join_facing_ends(np.vstack([pl, pr]), np.r_[ll, lr], nodes, edges, np.full(10, 5.0))
    assert len(got) == len(edges) + 1 and set(got[-1]) == {4, 9}
    # the third part: a path of five nodes across x = 10, only its middle one has points
    pm, _ = _rings_at(np.array([10.0]), 12)
    third = np.column_stack([np.full(5, 10.0), [-60.0, -30.0, 0.0, 30.0, 60.0], np.zeros(5)])
    nodes3 = np.vstack([nodes, third])
    edges3 = np.vstack([edges, [[10, 11], [11, 12], [12, 13], [13, 14]]])
    points3 = np.vstack([pl, pr, pm])
    labels3 = np.r_[ll, lr, np.full(12, 12)]
    got = join_facing_ends(points3, labels3, nodes3, edges3, np.full(15, 5.0))
    assert len(got) == len(edges3)
