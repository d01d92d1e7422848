"""Laplacian contraction of point clouds (Au et al. 2008 / Cao et al. 2010)."""
from __future__ import annotations

import numpy as np

from skeleton.contraction import contract
from skeleton.neighbourhood import local_delaunay_one_rings

from skeleton_shapes import capsule_union, end_gap, segment_distance

AXIS = ((0.0, 0.0, 0.0), (0.0, 0.0, 400.0))


def test_capsule_contracts_onto_its_axis():
    pts = capsule_union([(*AXIS, 40.0)], 3000, seed=1)
    rings = local_delaunay_one_rings(pts, 10)
    res = contract(pts, rings.triangles)
    d = segment_distance(res.positions, [AXIS])
    # from 40 mm on the surface; the skeleton nodes are re-centred later (refinement)
    assert np.median(d) < 0.15 * 40.0
    assert np.percentile(d, 95) < 0.5 * 40.0
    assert res.area_ratios[res.iterations - 1] < 0.1
    assert res.stop_reason in ("collapsed", "area_grew", "area_ratio")
    # the attraction weights keep the tube from collapsing lengthwise into a point
    assert np.ptp(res.positions[:, 2]) > 0.5 * 400.0


def test_contraction_does_not_depend_on_the_unit():
    pts = capsule_union([(*AXIS, 40.0)], 2000, seed=2)
    rings = local_delaunay_one_rings(pts, 10)
    mm = contract(pts, rings.triangles)
    m = contract(pts / 1000.0, rings.triangles)
    assert m.iterations == mm.iterations
    np.testing.assert_allclose(m.positions * 1000.0, mm.positions, atol=1e-3)


def test_an_iteration_that_shrinks_the_area_by_under_5_percent_is_discarded():
    # Hand on hip with 0.3 % noise (seed 5): the fifth iteration shrinks the total one-ring
    # area by 4.5 % only (0.1309 -> 0.1250 of the start), carrying the centroid 0.51 % of the
    # diagonal and changing the spread by 0.6 %, within max_drift and max_spread; kept, the
    # collapse leaves a fourth branch node; discarded, the figure's three (the left hip 0.72 %
    # of the height from its joint). Likewise with 10 % missing, seed 2 (area 3.3 % down in
    # the body's fourth iteration; kept, the left hip fuses into the pelvis, 6.7 % off). The
    # crouch with noise (seed 3), on which the rule was found, no longer needs it: max_drift
    # (2.5 % since c088339) discards the same iteration.
    from sim.figures import make_figure, sample_cloud
    from skeleton.extract import run_extraction

    fig = make_figure("humanoid", "hand_on_hip")
    pts, _ = sample_cloud(fig, 20000, noise_mm=0.003 * fig.height_mm, seed=5)
    res = run_extraction(pts)
    sk = res.skeleton
    assert len(sk.branch_nodes()) == 3 and sk.cycle_count() == 1 and len(sk.ends()) == 4
    hip = fig.joints[fig.joint_names.index("l_hip")]
    assert np.linalg.norm(sk.nodes[sk.branch_nodes()] - hip, axis=1).min() < 0.02 * fig.height_mm
    assert res.contraction[0].stop_reason == "stalled"


def test_an_iteration_that_carries_the_cloud_along_is_discarded():
    # The crouched humanoid with 0.5 mm noise (seed 3): its seventh iteration moves the
    # contracted cloud's centroid by 4.7 % of the bounding diagonal while the torso, already
    # a curve, slides on from 10 to 30 mm below where it was, towards the feet; the coarser
    # clustering that follows fused the legs (4 ends).
    from sim.figures import make_figure, sample_cloud

    fig = make_figure("humanoid", "crouch")
    pts, _ = sample_cloud(fig, 20000, noise_mm=0.5, seed=3)
    res = contract(pts, local_delaunay_one_rings(pts, 12).triangles)
    torso = (pts[:, 2] > 120) & (pts[:, 2] < 170)
    assert abs(np.mean(res.positions[torso, 2] - pts[torso, 2])) < 15.0     # 29.5 mm kept
    assert res.stop_reason == "drifted"


def test_an_iteration_that_spreads_the_collapsed_cloud_is_discarded():
    # The waving humanoid with noise (seed 17): its limbs are curves after five iterations
    # while the torso is still open; the sixth grows the RMS distance to the centroid by
    # 4.6 % (collapsed iterations grow it by at most 2-3 % elsewhere) as the torso is
    # dragged up the raised arm, and the small head then ends up at the junction (4 ends).
    from sim.figures import make_figure, sample_cloud
    from skeleton.extract import run_extraction

    fig = make_figure("humanoid", "wave")
    pts, _ = sample_cloud(fig, 20000, noise_mm=0.003 * fig.height_mm, seed=17)
    res = run_extraction(pts)
    sk = res.skeleton
    assert len(sk.ends()) == 5                                     # 4 kept (head end 26.6 %)
    assert end_gap(sk, fig, "head_end") < 2.0
    assert [c.stop_reason for c in res.contraction] == ["spread_grew"]
