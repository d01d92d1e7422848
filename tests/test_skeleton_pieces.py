"""Pieces of a cloud cut off by holes: limbs joined to the body at their root (`join_limb`),
separate objects left out."""
from __future__ import annotations

import numpy as np
import pytest

from sim.figures import make_figure, sample_cloud
from skeleton.extract import (_faces_back, _far_rim, _folded_part, _tip_end, _tip_nodes, join_bent_ends, join_cut,
                              run_extraction)

from skeleton_shapes import capsule_union, end_gap

OFFSET = np.array([-250.0, 400.0, 30.0])   # nothing may depend on where the origin is

#: A trunk with a neck and two arms meeting at a chest (0, 0, 300): the chest stays a
#: junction (trunk, neck, left arm) when the right arm is cut off.
BODY = [((0, 0, 0), (0, 0, 300), 30.0), ((0, 0, 300), (0, 0, 400), 15.0),
        ((0, 0, 300), (250, 0, 300), 12.0), ((0, 0, 300), (-250, 0, 300), 12.0)]


@pytest.fixture(scope="module")
def body_points():
    return capsule_union(BODY, 9000, seed=11)


def _holed(pose: str, seed: int):
    """The humanoid in `pose` sampled with 20k points and 10 % of its surface missing in
    patches (bench seed `seed`), and its extraction without the holes filled
    (`skeleton.holes`): the rules for pieces are tested on the pieces as a hole leaves them
    (the fill changes them: other component sizes, some cut limbs joined again)."""
    fig = make_figure("humanoid", pose)
    pts, _ = sample_cloud(fig, 20000, missing_fraction=0.1, seed=seed)
    return fig, run_extraction(pts, fill_holes=False)


def _assert_piece_joined(pose: str, seed: int, piece: int, topology: tuple[int, int, int],
                         ends: tuple[str, ...]) -> None:
    """In `_holed(pose, seed)`, the component of `piece` points is joined (no point left
    out), the skeleton has `topology` (`_topology`) and each joint of `ends` has a skeleton
    end within 2 % of the height."""
    fig, res = _holed(pose, seed)
    assert piece in res.component_sizes and len(res.skipped_points) == 0
    assert _topology(res.skeleton) == topology
    for name in ends:
        assert end_gap(res.skeleton, fig, name) < 2.0, name


def _topology(s) -> tuple[int, int, int]:
    """The skeleton's ends, branch nodes and independent cycles."""
    return len(s.ends()), len(s.branch_nodes()), s.cycle_count()


def test_an_arm_cut_off_at_the_shoulder_joins_the_chest(body_points):
    # A 25 mm slab missing across the right arm where it leaves the trunk (x from −60 to
    # −35, the trunk's surface at −30): the whole arm is a component with no end of the
    # body's skeleton pointing at it. It is joined to the chest junction, which gets its
    # fourth branch, and the arm's far end is its tip.
    pts = body_points
    pts = pts[~((pts[:, 0] > -60) & (pts[:, 0] < -35) & (np.abs(pts[:, 2] - 300) < 20))] + OFFSET
    res = run_extraction(pts, fill_holes=False)   # the cut as the slab leaves it
    s = res.skeleton
    assert len(res.component_sizes) == 2 and res.component_sizes[1] > 0.1 * res.component_sizes[0]
    assert len(res.skipped_points) == 0
    assert s.component_count() == 1 and s.cycle_count() == 0
    assert len(s.ends()) == 4 and len(s.branch_nodes()) == 1
    deg = np.bincount(s.edges.ravel(), minlength=len(s.nodes))
    assert deg[s.branch_nodes()[0]] == 4
    assert np.linalg.norm(s.nodes[s.branch_nodes()[0]] - (np.array([0, 0, 300]) + OFFSET)) < 30.0
    tip = np.array([-250.0, 0, 300]) + OFFSET
    assert np.linalg.norm(s.nodes[s.ends()] - tip, axis=1).min() < 0.02 * np.ptp(pts[:, 2])


@pytest.mark.parametrize("capsule, why", [
    # parallel to the trunk, 24 mm (2 radii) beside it: the body is 90° off its axis
    (((66, 0, 60), (66, 0, 200), 12.0), "beside"),
    # pointing at the trunk along its axis, but 160 mm away: farther than its length
    # (100 mm) and than `attach_factor` radii
    (((-290, 0, 150), (-190, 0, 150), 12.0), "in line, far"),
])
def test_a_separate_object_stays_a_component_of_its_own(body_points, capsule, why):
    other = capsule_union([capsule], 1200, seed=12)
    pts = np.vstack([body_points, other]) + OFFSET
    res = run_extraction(pts)
    s = res.skeleton
    assert res.component_sizes == [len(body_points), len(other)], why
    assert np.array_equal(res.skipped_points, np.arange(len(body_points), len(pts))), why
    assert s.component_count() == 1 and len(s.ends()) == 4 and len(s.branch_nodes()) == 1, why


def test_a_figure_whose_arm_a_hole_cut_off_has_its_five_ends():
    # Simulator humanoid in T pose, 10 % of the surface missing (seed 3): a hole at the
    # right shoulder cuts the whole arm off (1747 points, 10.1 % of the rest) and another
    # the shin below the knee. Both are joined: 5 ends and 2 branch nodes as the figure
    # has, the right hand's end at its tip, only outliers skipped.
    fig, res = _holed("tpose", 3)
    s = res.skeleton
    assert len(res.component_sizes) >= 3 and res.component_sizes[1] > 0.1 * res.component_sizes[0]
    assert len(res.skipped_points) < 50
    assert _topology(s) == (5, 2, 0)
    assert end_gap(s, fig, "r_hand_end") < 2.0


def test_a_foot_cut_off_below_the_ankle_continues_the_leg_s_end():
    # Humanoid in T pose, 10 % missing (seed 4): a hole below the left ankle cuts the foot
    # off (696 points); the leg's skeleton ends at the hole's edge and the foot lies beyond
    # it, 20.1 mm across, where `attach_piece` reads a continuation of that end. `join_limb`
    # offers no link for it: without `attach_piece` the foot was left out (the left foot's
    # end 11.35 % of the height from the nearest skeleton end). The Y-tip test of
    # test_skeleton_extract.py is joined by `join_limb` too, so it does not tell.
    _assert_piece_joined("tpose", 4, 696, (5, 2, 0), ("l_foot_end",))


def test_toes_cut_off_in_front_of_an_ankle_continue_the_leg_s_end():
    # Crouched humanoid, 10 % missing (seed 5): the right foot's toes (82 points) are cut
    # off in front of the ankle, where the leg's skeleton ends; they lie at right angles
    # to the shin, so `attach_piece` does not take them. The body point nearest them
    # belongs to a node 1.7 radii above that end: joining there would leave the end as a
    # stub and make a third branch node, so they are joined to the end itself.
    fig, res = _holed("crouch", 5)
    s = res.skeleton
    assert _topology(s) == (5, 2, 0)
    assert end_gap(s, fig, "r_foot_end") < 2.0


def test_of_two_pieces_the_one_across_the_smaller_gap_is_joined_first():
    # Walking humanoid, 10 % missing (seed 10): holes cut the left leg below the knee and
    # above the ankle, so the shin (545 points) and the foot (617) are pieces of their own.
    # The foot lies on the knee's axis across the shin's place (61.6 mm), so taken first,
    # by size, it was joined to the knee's end; the shin then joined the knee as a third
    # branch (3 branch nodes, a cycle through the foot, the foot's end lost: 41 %). The
    # shin, 8.0 mm from the knee's end, goes first and the foot continues the shin.
    fig, res = _holed("walk", 10)
    s = res.skeleton
    assert {545, 617} <= set(res.component_sizes)
    assert _topology(s) == (5, 2, 0)
    assert end_gap(s, fig, "l_foot_end") < 2.0


def test_toes_beside_one_foot_s_end_join_the_other_foot_s_ankle_across_the_smaller_gap():
    # Crouched humanoid, 10 % missing (seed 11): the right foot's toes (116 points) are cut
    # off in front of the right ankle, 10.6 mm from its end but 104 degrees off the shin,
    # and lie 24.4 mm beside the left foot's end, barely in front of it: as its
    # continuation they took the left foot's end away (end error 14.5 %). Joined as a limb
    # across the smaller gap, at the right ankle's end, both feet keep their ends.
    _assert_piece_joined("crouch", 11, 116, (5, 2, 0), ("l_foot_end", "r_foot_end"))


def test_toes_that_face_an_ankle_s_end_across_a_wide_hole_continue_it():
    # Waving humanoid, 10 % missing (seed 14): a hole of 23 mm (4.3 radii) cut the left
    # foot's toes (136 points) off in front of the ankle, where the leg's skeleton ends
    # (once the shin, a piece too, is joined). They point at the ankle's end (5 degrees
    # off their axis) at right angles to the shin, and are too short (1 mm) for the
    # in-line case of a limb: they were left out (end error 8.8 %). The ankle's branch is
    # longer than the gap: joined there, the left foot's end is at its tip. They also lie
    # 23.8 mm behind the right foot's end, where `attach_piece` takes them (the in-line
    # case reaches only 4.3 r): without `_stump`, or with `join_limb` asked only when no
    # end takes a piece (b7ac69d), they became that end's continuation, the right foot's
    # end lost (9.8 % of the height off).
    _assert_piece_joined("wave", 14, 136, (5, 2, 0), ("l_foot_end", "r_foot_end"))


def test_a_hand_cut_off_across_a_wide_hole_continues_the_forearm_s_end():
    # Humanoid at rest, 10 % missing (seed 44): a hole across the right wrist leaves the
    # hand's tip a 70-point piece 23.5 mm (4.76 r) beyond the forearm's end, more than
    # `attach_factor` r, but 4 degrees off the forearm's axis and nearer than its 127 mm
    # branch is long: `attach_piece`'s wide case joins it (without it the right hand's end
    # is 9.3 % of the height off). The Y of test_skeleton_extract.py cut by a 60 mm slab
    # is joined by `join_limb` too, so it does not tell.
    _assert_piece_joined("rest", 44, 70, (5, 2, 0), ("r_hand_end",))


def test_a_piece_behind_an_end_whose_last_edge_is_degenerate_is_not_attached():
    # The collapse can leave an end node on top of its neighbour (wave with 10 % missing,
    # seed 6: the head's end and its neighbour at the same place), so the last edge gives
    # no direction: the raised arm, which a hole had cut off at the shoulder and which lies
    # beside and below the head's end (129 degrees off the neck's axis), was taken for the
    # head's continuation. "Beyond the end" is read on the branch's axis (2 r back).
    from skeleton.extract import attach_piece

    rng = np.random.default_rng(0)
    z = rng.uniform(0.0, 100.0, 3000)
    t = rng.uniform(0.0, 2 * np.pi, 3000)
    points = np.column_stack([10 * np.cos(t), 10 * np.sin(t), z]) + OFFSET
    nodes = np.vstack([np.column_stack([np.zeros(10), np.zeros(10), np.arange(0.0, 100.0, 10.0)]),
                       [[1e-3, 0.0, 100.0], [0.0, 0.0, 100.0]]]) + OFFSET
    edges = np.array([[i, i + 1] for i in range(11)])
    node_of = np.minimum(np.rint(z / 10).astype(int), 10)
    node_of[z > 97.0] = 11
    radii = np.full(len(nodes), 10.0)
    s = rng.uniform(0.0, 1.0, 400)[:, None]
    piece_points = (np.array([-32.0, 0.0, 88.0]) + s * np.array([-30.0, 0.0, -30.0])
                    + rng.normal(0.0, 2.0, (400, 3)) + OFFSET)
    piece_nodes = np.array([[-32.0, 0.0, 88.0], [-62.0, 0.0, 58.0]]) + OFFSET
    piece_labels = (s[:, 0] > 0.5).astype(int)
    args = (points, node_of, nodes, edges, radii, piece_points, piece_labels, piece_nodes,
            np.array([[0, 1]]), 3.5)
    assert attach_piece(*args) is None
    # the same piece straight beyond the end is its continuation
    ahead = piece_points - OFFSET
    ahead = np.column_stack([ahead[:, 2] - 88.0, ahead[:, 1], 132.0 - ahead[:, 0]]) + OFFSET
    ahead_nodes = np.column_stack([piece_nodes[:, 2] - OFFSET[2] - 88.0, piece_nodes[:, 1] - OFFSET[1],
                                   132.0 - (piece_nodes[:, 0] - OFFSET[0])]) + OFFSET
    link = attach_piece(points, node_of, nodes, edges, radii, ahead, piece_labels, ahead_nodes,
                        np.array([[0, 1]]), 3.5)
    assert (link.main, link.piece) == (11, 0)


def test_toes_too_short_for_an_axis_behind_an_ankle_s_end_are_its_tip():
    # Crouched humanoid, 10 % missing (seed 15): a hole took the left foot's instep; its toes
    # (57 points, a skeleton of no length) lie 20.3 mm (2.84 r) from the left ankle's end
    # but 107 degrees off the shin, which slopes back to the heel: behind the end. They were
    # taken for the continuation of the right foot's complete end, 27.8 mm away at 82
    # degrees (left foot end 14.3 % off). With no axis of their own they are the tip of the
    # nearest end within `attach_factor` r, whatever side of it they lie on.
    _assert_piece_joined("crouch", 15, 57, (5, 2, 0), ("l_foot_end", "r_foot_end"))


def test_a_forearm_whose_upper_arm_a_hole_took_joins_where_its_axis_points():
    # Hand on hip, 10 % missing (seed 14): holes took the right upper arm, so the hanging
    # forearm (1242 points) is a piece 32.3 mm (5.2 r) from the body. The body points that
    # face its end across the gap are a handful at the gap's edge, their centroid 38 degrees
    # off the forearm's axis, and the arm was left out (3 ends, right hand 50.6 % off). The
    # body point nearest its end node lies 10 degrees off the axis, at the shoulder: in
    # line, nearer than the forearm is long, so it is joined there.
    _assert_piece_joined("hand_on_hip", 14, 1242, (4, 3, 1), ("r_hand_end",))


def test_a_forearm_cut_at_the_elbow_on_the_hand_s_loop_is_joined_to_the_upper_arm():
    # Hand on hip, 10 % missing (seed 6): a hole at the left elbow cuts the looped arm, but
    # the cloud stays one piece (the hand rests on the hip), so no piece is joined. The
    # forearm's end (68, 10, 187) faces the upper arm's end at the elbow (87, 10, 204),
    # 25.1 mm away: `join_facing_ends` joins them and the loop is closed again (4 ends,
    # 3 branch nodes, 1 cycle); switched off, 6 ends and no cycle. The ring test of
    # test_skeleton_extract.py is closed by `join_stumps` too, so it does not tell.
    fig, res = _holed("hand_on_hip", 6)
    assert res.component_sizes == [20000]
    assert _topology(res.skeleton) == (4, 3, 1)


def test_a_forearm_joined_beside_the_upper_arm_s_end_is_joined_to_that_end():
    # Hand on hip, 10 % missing (seed 2): a hole at the right elbow cuts the forearm off.
    # `join_limb` finds its root at a node of the upper arm 3.4 mm (0.6 r) short of the
    # upper arm's end (-49, 8, 198), 8 mm above the elbow joint; `_snap` moves the join to
    # that end, the nearest node of valence other than 2 within 2 r. Joined where found,
    # the end stayed a spur beside the forearm (5 ends, 4 branch nodes); with `_snap`, the
    # figure's 4, 3, 1. crouch s5 (the toes' test) passes without `_snap`.
    fig, res = _holed("hand_on_hip", 2)
    assert len(res.component_sizes) > 1
    assert _topology(res.skeleton) == (4, 3, 1)


def test_an_arm_stump_that_a_hole_left_facing_the_chest_closes_the_loop_again():
    # Hand on hip, 10 % missing (seed 7): a hole at the left shoulder cut the arm off the
    # chest, but the hand on the hip holds it, so the cloud stays in one piece and no piece
    # is joined: the arm ended 8.1 mm (1.23 r) from the chest, 32 degrees off its axis
    # (5 ends, no cycle). Joined to the chest, the figure's loop is back.
    fig, res = _holed("hand_on_hip", 7)
    s = res.skeleton
    assert _topology(s) == (4, 3, 1)
    for name in ("r_hand_end", "head_end", "l_foot_end", "r_foot_end"):
        assert end_gap(s, fig, name) < 2.0, name


def _junction_gap(s, fig, name: str) -> float:
    """Distance of the skeleton's branch node nearest to the figure's joint `name`, % of its
    height."""
    joint = fig.joints[fig.joint_names.index(name)]
    return float(100 * np.linalg.norm(s.nodes[s.branch_nodes()] - joint, axis=1).min() / fig.height_mm)


def test_a_leg_cut_off_at_the_hip_makes_its_pelvis_in_the_pelvis():
    # wave with 10 % missing, seed 10: a hole round the right hip cuts the leg off; it
    # joins at a node of the left leg's path in the crotch, 0.16 r deep, which no step
    # after the joins moved (pelvis 5.81 % of the height from its joint) until
    # centre_joined_junctions
    fig, res = _holed("wave", 10)
    gap = _junction_gap(res.skeleton, fig, "pelvis")
    assert gap < 2.0, gap


def test_a_shin_whose_thigh_stump_was_pruned_joins_where_its_axis_points():
    # Humanoid at rest, 10 % missing (seed 22): a hole across the right knee leaves the
    # thigh a 14.7 mm stump (0.77 r), which pruning removes, and the shin and foot a piece
    # (1599 points) whose upper end sees the other knee 25.1 mm away, 99 degrees off its
    # axis: left out, the pelvis was no junction (22.9 % off) and the right foot had no end.
    # The body its axis points at, the thigh's points, lies 35.5 mm up: joined there.
    fig, res = _holed("rest", 22)
    s = res.skeleton
    assert 1599 in res.component_sizes
    assert _topology(s) == (5, 2, 0)
    assert end_gap(s, fig, "r_foot_end") < 2.0
    assert _junction_gap(s, fig, "pelvis") < 2.0


def test_an_upper_arm_beside_the_chest_behind_its_joined_forearm_is_left_out():
    # Walking humanoid, 10 % missing (seed 26): holes cut the left arm at the shoulder and
    # above the elbow. The forearm (1254 points) sees the chest 33.8 mm away, 63 degrees
    # off its axis, and is joined where its axis points, 43.6 mm up (the left hand's end
    # was lost, 55 %). The upper arm (427 points) lies 0.9 r beside the chest and faces
    # the forearm's joined end only along its axis, within `attach_factor` r: a piece of
    # the limb that the join spans, not a limb of its own (joined, a sixth end).
    fig, res = _holed("walk", 26)
    s = res.skeleton
    assert {1254, 427} <= set(res.component_sizes) and len(res.skipped_points) >= 427
    assert _topology(s) == (5, 2, 0)
    assert end_gap(s, fig, "l_hand_end") < 2.0


def test_an_arm_whose_axis_points_at_the_head_does_not_take_its_end():
    # Waving humanoid, 10 % missing (seed 8): a hole at the left shoulder cuts the hanging
    # arm off; its axis points up past the neck at the head, 44 mm away. Joined there, the
    # head's end would be the arm's root: a limb joins no end it does not continue.
    fig, res = _holed("wave", 8)
    assert end_gap(res.skeleton, fig, "head_end") < 2.0


def test_a_head_cut_off_at_the_neck_with_no_axis_of_its_own_joins_the_chest():
    # Waving humanoid, 10 % missing (seed 50): a hole round the neck cuts the head off
    # (1869 points); its skeleton is two nodes 6 mm apart across it, shorter than its
    # radius (17.4 mm), so it has no axis to face the body with, and the body has no neck
    # stub pointing at it. It lies 14.1 mm (0.81 r) from the chest's points: joined there
    # (the figure's 5 ends); left out, 4 ends and the head's points skipped.
    fig, res = _holed("wave", 50)
    assert 1869 in res.component_sizes and len(res.skipped_points) == 0
    assert _topology(res.skeleton) == (5, 2, 0)
    assert _junction_gap(res.skeleton, fig, "chest") < 2.0


def test_an_arm_whose_cut_end_node_holds_a_sliver_of_the_rim_joins_the_chest():
    # T pose, 10 % missing (seed 50): a hole at the left shoulder cuts the arm off (2337
    # points). The collapse left its root end on a sliver of the cut's rim (19 points,
    # 11.5 mm beside the node behind it, which holds 224), so the axis read to that end
    # points 40 degrees off the arm and the chest's facing points lie 106 degrees off it.
    # Read without that node the arm faces the chest (8.8 mm, 1.22 r): joined, the left
    # hand has its end (left out, 55.5 % of the height off).
    fig, res = _holed("tpose", 50)
    assert 2337 in res.component_sizes and len(res.skipped_points) == 0
    assert _topology(res.skeleton) == (5, 2, 0)
    assert end_gap(res.skeleton, fig, "l_hand_end") < 2.0


@pytest.mark.parametrize("seed", [47, 30])
def test_a_forearm_end_facing_the_hip_across_a_wide_hole_closes_the_loop_at_the_hip(seed):
    # Hand on hip, 10 % missing (seeds 47, 30): a hole took the left forearm's lower half,
    # but the hand still rests on the hip, so the cloud is one piece. The forearm's end
    # faces the trunk at the hip 24.8 and 23.5 mm (3.70 and 3.45 r) away, more than
    # `attach_factor` r, the facing points 5 and 11 degrees off its axis and nearer than its
    # 112 and 111 mm branch is long: the wide case of `attach_piece` seen from a stump.
    # Joined, the loop is back (4 ends, 1 cycle; left, 5 ends and none). The pelvis node it
    # joins lies 23.3 and 21.0 mm off the forearm's axis (its radius 13.1 and 15.9 mm):
    # joined straight to it, the hip stayed fused into the pelvis (2 branch nodes, the hip
    # 6.74 and 6.59 % of the height from the nearest); through a node on the axis at the
    # far side of the hole (`_far_rim`), the hand's axis meets the left leg's at the hip.
    fig, res = _holed("hand_on_hip", seed)
    s = res.skeleton
    assert res.component_sizes == [20000]
    assert _topology(s) == (4, 3, 1)
    assert _junction_gap(s, fig, "l_hip") < 2.0


def test_a_stump_joins_through_the_far_rim_only_when_the_body_node_lies_off_its_axis():
    # An end at x = 0 whose axis runs along +x (from the node 10 mm back), the body's points
    # facing it across the hole 20-30 mm on: a body node within its radius (5 mm) of the
    # axis takes the join itself; one 12 mm off it, through a node on the axis level with
    # the facing points' centroid, 25 mm on.
    nodes = np.array([[0.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [40.0, 3.0, 0.0], [40.0, 12.0, 0.0]]) + OFFSET
    radii = np.array([4.0, 4.0, 5.0, 5.0])
    rim = np.array([[20.0, 4.0, 0.0], [30.0, -4.0, 0.0], [25.0, 0.0, 3.0]]) + OFFSET
    axis = nodes[0] - nodes[1]
    assert _far_rim(nodes, radii, 0, 2, axis, rim) is None
    np.testing.assert_allclose(_far_rim(nodes, radii, 0, 3, axis, rim), OFFSET + [25.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("seed", [158, 166])
def test_a_stump_whose_far_rim_is_in_the_hole_joins_through_the_hand_folded_into_the_pelvis(seed):
    # Hand on hip, 10 % missing (seeds 158, 166): a hole took the left forearm between the
    # elbow and the wrist, and the wrist and hand, resting on the hip, are in the pelvis
    # node. The upper arm's stump points across the hole, its far rim in the hole itself:
    # joined straight to the pelvis, the hip stayed fused into it (2 branch nodes, the hip
    # 6.47 and 6.58 % of the height from the nearest). Through a node at the pelvis node's
    # points beyond its radius on the stump's side (`_folded_part`), at the wrist, the hip
    # is a branch node of its own (2.38 and 0.85 %).
    fig, res = _holed("hand_on_hip", seed)
    s = res.skeleton
    assert len(res.skipped_points) == 0
    assert _topology(s) == (4, 3, 1)
    assert _junction_gap(s, fig, "l_hip") < 3.0


def test_the_folded_part_of_a_body_node_is_its_points_beyond_its_radius_on_the_rim_s_side():
    # A body node at the origin (radius 10 mm) with a ring of points round it, 8 mm out, and
    # a blob of 60 points 25-30 mm out towards a stump's far rim at x = 40 mm (4 radii): the
    # blob is the folded part; the ring (within the radius) and a blob as far out on the
    # other side are not.
    ring = np.array([[8 * np.cos(t), 8 * np.sin(t), 0.0] for t in np.linspace(0, 2 * np.pi, 12, endpoint=False)])
    blob = np.random.default_rng(3).uniform([25.0, -3.0, -3.0], [30.0, 3.0, 3.0], (60, 3))
    points = np.vstack([ring, blob, -blob, [[35.0, 0.0, 0.0]]]) + OFFSET
    labels = np.array([0] * 132 + [1])      # the last point is another node's
    nodes = np.array([[0.0, 0.0, 0.0], [35.0, 0.0, 0.0]]) + OFFSET
    radii = np.array([10.0, 5.0])
    rim = OFFSET + [40.0, 0.0, 0.0]
    assert sorted(_folded_part(points, labels, nodes, radii, 0, rim, 3.0).tolist()) == list(range(12, 72))
    # a part of fewer than MIN_POINTS (50) points is none
    few = np.concatenate([np.arange(12), np.arange(12, 61)])
    assert len(_folded_part(points[few], labels[few], nodes, radii, 0, rim, 3.0)) == 0
    # with a radius of 31 mm the blob lies inside the node's cross-section
    assert len(_folded_part(points, labels, nodes, np.array([31.0, 5.0]), 0, rim, 1.0)) == 0
    # a far rim within `reach` radii of the node is in the node's own junction (a hip, a
    # shoulder): nothing of it is folded
    assert len(_folded_part(points, labels, nodes, radii, 0, rim, 4.0)) == 0


@pytest.mark.parametrize("seed", [62, 72])
def test_two_arm_stumps_that_a_hole_at_the_elbow_left_facing_each_other_close_the_loop(seed):
    # Hand on hip, 10 % missing (seeds 62, 72): a hole at the left elbow, where the arm
    # bends by 100 degrees, left the upper arm's end and the forearm's 6.1 and 7.7 mm apart
    # (1.0-1.5 r), each seeing the other 60-67 degrees off its axis, past `LIMB_CONE`: 6
    # ends and no cycle. Both see each other in front (`_faces_back`): joined, the figure's
    # 4 ends, 3 branch nodes and the loop.
    fig, res = _holed("hand_on_hip", seed)
    assert _topology(res.skeleton) == (4, 3, 1)


@pytest.mark.parametrize("seed", [29, 88])
def test_the_stumps_of_an_arm_cut_at_the_bent_elbow_are_joined_where_their_axes_meet(seed):
    # Hand on hip, 10 % missing (seeds 29, 88): a hole at the left elbow, where the arm
    # bends by 99 degrees, left the upper arm's end and the forearm's 18.0 and 17.7 mm
    # apart, one seeing the other 95-98 degrees off its axis (no reading of
    # `join_stumps` took them; at seed 88 `join_facing_ends` was blocked by the upper
    # arm's own nodes): 6 ends and no cycle. Their axes meet in front of both, at the
    # elbow (`join_bent_ends`): joined, the figure's 4 ends, 3 branch nodes and the loop.
    fig, res = _holed("hand_on_hip", seed)
    assert _topology(res.skeleton) == (4, 3, 1)


def _two_ends(second_tip, second_back):
    """A path whose two ends, nodes 0 (at the origin, its axis +x) and 3 (at `second_tip`,
    its branch along `second_back` behind it), have 20 mm of straight branch behind them,
    joined far away (node 6); radii 5 mm."""
    nodes = np.array([[0.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [-20.0, 0.0, 0.0],
                      second_tip, np.add(second_tip, second_back), np.add(second_tip, 2 * np.asarray(second_back)),
                      [-150.0, -150.0, -150.0]])
    edges = np.array([[0, 1], [1, 2], [3, 4], [4, 5], [2, 6], [5, 6]])
    return nodes + OFFSET, edges, np.full(7, 5.0)


@pytest.mark.parametrize("tip, back, joined", [
    ((30.0, -20.0, 0.0), (0.0, -10.0, 0.0), True),     # an L: the axes meet 30 mm and 20 mm on
    ((30.0, -80.0, 0.0), (0.0, -10.0, 0.0), False),    # the same L, its joint 80 mm on (> 2 x 3.5 r)
    ((30.0, 20.0, 0.0), (0.0, -10.0, 0.0), False),     # they meet 20 mm behind the second end
    ((0.0, 20.0, 0.0), (-10.0, 0.0, 0.0), False),      # side by side, parallel
    ((30.0, -20.0, 8.0), (0.0, -10.0, 0.0), False),    # the lines pass 8 mm apart (> r)
])
def test_two_ends_are_joined_only_when_their_axes_meet_in_front_of_both(tip, back, joined):
    nodes, edges, radii = _two_ends(tip, back)
    got = join_bent_ends(nodes, edges, radii, 3.5)
    assert (len(got) == len(edges) + 1) is joined
    if joined:
        assert sorted(got[-1].tolist()) == [0, 3]


@pytest.mark.parametrize("axis_x, valence, faces", [(1.0, 1, True), (-1.0, 1, False), (1.0, 2, False)])
def test_an_end_faces_back_only_when_the_stump_s_points_lie_in_front_of_it(axis_x, valence, faces):
    # Node 0 at the origin with its branch along x behind it (axis +x) or in front of it
    # (axis −x), the stump's points 10 mm on along +x: an end sees them in front only with
    # the axis +x; a node inside a branch (a second neighbour) is no end.
    nodes = np.array([[0.0, 0.0, 0.0], [-10.0 * axis_x, 0.0, 0.0], [-20.0 * axis_x, 0.0, 0.0],
                      [0.0, 10.0, 0.0]]) + OFFSET
    adj = [{1} | ({3} if valence == 2 else set()), {0, 2}, {1}, {0} if valence == 2 else set()]
    radii = np.full(4, 3.0)
    points = nodes[[0, 0, 1, 1]] + np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    labels = np.array([0, 0, 1, 1])
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(5))
    facing = OFFSET + np.array([[10.0, 2.0, 0.0], [10.0, -2.0, 0.0], [12.0, 0.0, 0.0]])
    assert _faces_back(points, order, bounds, nodes, adj, radii, 0, facing) is faces


def test_a_forearm_whose_hand_a_hole_took_joins_the_hip_where_its_axis_points():
    # Hand on hip, 10 % missing (seed 8): a hole took the left hand; the forearm's end at
    # the wrist faces the hip 18.4 mm (3.8 r) away, the nearest body points 71 degrees off
    # its axis, beside the waist: no reading of `join_stumps` took it (5 ends, 2 branch
    # nodes, no cycle). Its axis meets the hip 24.3 mm on: joined there, through the far
    # rim, the loop is back and the hip has its own branch node.
    fig, res = _holed("hand_on_hip", 8)
    assert _topology(res.skeleton) == (4, 3, 1)
    assert _junction_gap(res.skeleton, fig, "l_hip") < 2.0


def test_a_head_whose_tip_node_reads_its_axis_into_the_body_is_not_joined_to_the_chest():
    # Hand on hip, 0.3 % noise (seed 116): the head's tip node, of radius 1.8 mm, reads its
    # axis over 3.6 mm, pointing down into the head, and it meets the chest 39.9 mm (22 r)
    # on: joined there (the axis reading of `join_stumps` without its bound of 2 x
    # attach_factor x r), 3 ends, 2 cycles and no head end. No hole is there to join across.
    fig = make_figure("humanoid", "hand_on_hip")
    pts, _ = sample_cloud(fig, 20000, noise_mm=0.003 * fig.height_mm, seed=116)
    sk = run_extraction(pts).skeleton
    assert _topology(sk) == (4, 3, 1)
    assert end_gap(sk, fig, "head_end") < 2.0


def test_a_shin_and_foot_whose_skeleton_has_a_stub_at_the_heel_continue_the_knee_s_end():
    # Crouch, 10 % missing (seed 63): holes cut the left leg below the knee (1220 points, the
    # shin's lower half and the foot). Its skeleton has a leaf at the heel 3.2 mm from the
    # ankle's node (radius 6.3 mm), so it was no path and no join looked at it: left out,
    # the left foot's end 14.6 % of the height off. Without the stub (`_drop_stubs`) it
    # joins the knee's end as a limb.
    _assert_piece_joined("crouch", 63, 1220, (5, 2, 0), ("l_foot_end",))


def test_a_leg_cut_off_at_the_hip_joins_where_the_body_nearest_its_end_node_lies():
    # Waving humanoid, 10 % missing (seed 48): a hole round the left hip cuts the leg off
    # (2696 points). The body point nearest its upper end node lies within 30 degrees of
    # its axis and the gap is shorter than the leg: read there (062182b), the leg joins
    # the trunk above the crotch; without that reading it was left out (4 ends, 1 branch
    # node, pelvis 20 % of the height off).
    fig, res = _holed("wave", 48)
    assert 2696 in res.component_sizes and len(res.skipped_points) == 0
    assert _topology(res.skeleton) == (5, 2, 0)
    assert _junction_gap(res.skeleton, fig, "pelvis") < 2.0
    assert end_gap(res.skeleton, fig, "l_foot_end") < 2.0


def test_a_foot_fragment_joins_its_own_shin_not_the_other_foot_s_end():
    # Hand on hip, 10 % missing (seed 48): holes cut the left leg below the knee and above
    # the ankle; the shin (210 points) continues the thigh's end, and a 38-point fragment
    # of the foot lies 20.8 mm in front of the shin's end, on its axis (`_stump`), and
    # 22.0 mm from the right foot's end. It joins the shin across the smaller gap. Without
    # `_stump`, with `join_limb` asked only when no end takes the piece, or with
    # `attach_piece` choosing its end by gap / r (b7ac69d) it became the right foot's
    # continuation: that foot's end lost (13.5-50.6 % of the height off).
    fig, res = _holed("hand_on_hip", 48)
    assert {210, 38} <= set(res.component_sizes)
    assert _topology(res.skeleton) == (4, 3, 1)
    assert end_gap(res.skeleton, fig, "r_foot_end") < 2.0


def test_toes_joined_as_the_continuation_of_a_stump_join_its_end_not_the_node_beside_it():
    # Waving humanoid, 10 % missing (seed 46): the left toes (187 points) are cut off in
    # front of the ankle, 23.5 mm from the body, more than the toes are long, and are
    # joined because they continue the ankle's stump (`_stump`). The reading found a shin
    # node 14 mm above the ankle's end, more than twice its radius: joined there, the end
    # stayed a spur (6 ends, 3 branch nodes). Joined to the stump's end, the figure's 5, 2.
    _assert_piece_joined("wave", 46, 187, (5, 2, 0), ("l_foot_end",))


@pytest.mark.parametrize("pose, seed, piece, topology, foot", [
    # Hand on hip (seed 65): the right toes (366 points, 16.8 mm long) lie 23.7 mm (3.8 r)
    # from the right heel's end, 59 degrees off their axis and 39 off the shin's, and
    # 22.7 mm beside the left foot's end. Left out, the right foot's end was 11.3 % off.
    ("hand_on_hip", 65, 366, (4, 3, 1), "r_foot_end"),
    # Crouch (seed 67): the right toes (293 points) lie 10.9 mm (1.6 r) from the heel's end
    # but behind it (the crouched shin slopes back to the heel); the point nearest them is
    # the shin's, 61 degrees off their axis. Left out, the right foot's end was 13.1 % off.
    ("crouch", 67, 293, (5, 2, 0), "r_foot_end"),
])
def test_toes_bent_off_the_shin_and_cut_off_across_the_foot_join_the_heel_s_end(pose, seed, piece, topology,
                                                                                 foot):
    # A hole across the middle of the foot leaves the toes a piece that neither the end's
    # axis nor the toes' own reads (`attach_piece`, `join_limb`): the foot is bent off the
    # shin at the ankle. The gap to the heel is a cut (the surfaces along it, mean |cosine|
    # 0.45 and 0.37 to the way across), the gap to the other foot is not (0.78 and 0.71:
    # side by side, facing): `join_cut` joins the toes to the heel's end, and both feet
    # have their ends.
    fig, res = _holed(pose, seed)
    assert piece in res.component_sizes and len(res.skipped_points) == 0
    assert _topology(res.skeleton) == topology
    for name in ("l_foot_end", "r_foot_end"):
        assert end_gap(res.skeleton, fig, name) < 2.0, name


def _tube(x0: float, x1: float, radius: float, count: int, rng: np.random.Generator,
          centre=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Points (mm) on the side of a tube along x from `x0` to `x1` around the axis through
    `centre` (y, z), and their outward unit normals."""
    t = rng.uniform(0, 2 * np.pi, count)
    normals = np.stack([np.zeros(count), np.cos(t), np.sin(t)], axis=1)
    points = np.stack([rng.uniform(x0, x1, count), np.zeros(count), np.zeros(count)], axis=1)
    points[:, 1:] += np.asarray(centre) + radius * normals[:, 1:]
    return points + OFFSET, normals


def _tube_limb(rng: np.random.Generator):
    """A limb: 3000 points (mm) with their normals on a tube of radius 5 mm along x from
    x = -5 to 85, its skeleton nodes every 10 mm from 0 to its end at x = 80 (edges along
    the path) and each point's nearest node; returns points, normals, nodes, edges, node_of."""
    points, normals = _tube(-5.0, 85.0, 5.0, 3000, rng)
    nodes = np.stack([np.arange(0.0, 90.0, 10.0), np.zeros(9), np.zeros(9)], axis=1) + OFFSET
    edges = np.array([[i, i + 1] for i in range(8)])
    node_of = np.clip(np.rint((points[:, 0] - OFFSET[0]) / 10.0), 0, 8).astype(int)
    return points, normals, nodes, edges, node_of


@pytest.mark.parametrize("beside, joined", [(False, True), (True, False)])
def test_a_one_node_fragment_joins_the_end_it_continues_across_a_cut_not_one_it_lies_beside(beside, joined):
    # A limb (a tube of radius 5 mm along x, skeleton nodes every 10 mm up to its end at
    # x = 80) and a fragment with a skeleton of one node (no edge): 10 mm beyond the end on
    # the same axis, a slice of the limb that a hole across it cut off (the rims' normals
    # across the gap: `join_cut` joins it to the end), or beside the limb's end, facing it
    # (normals along the gap: left out). A one-node piece is a path for `join_cut`.
    rng = np.random.default_rng(3)
    points, normals, nodes, edges, node_of = _tube_limb(rng)
    radii = np.full(9, 5.0)
    if beside:
        piece_points, piece_normals = _tube(77.0, 83.0, 5.0, 200, rng, centre=(0.0, 20.0))
        piece_node = np.array([[80.0, 0.0, 20.0]]) + OFFSET
    else:
        piece_points, piece_normals = _tube(95.0, 101.0, 5.0, 200, rng)
        piece_node = np.array([[98.0, 0.0, 0.0]]) + OFFSET
    link = join_cut(points, normals, node_of, nodes, edges, radii, piece_points, piece_normals,
                    piece_node, np.zeros((0, 2), np.int64), np.array([5.0]), 3.5)
    if joined:
        assert link is not None and link.main == 8 and link.piece == 0 and 9.0 < link.gap < 11.0
    else:
        assert link is None


def test_a_foot_that_faces_the_shin_s_tip_joins_the_shin_s_end_not_the_node_above_it():
    # Hand on hip, 10 % missing (seed 100): holes cut the left leg below the knee and below
    # the ankle. The foot (314 points) faces the shin's points 15.6 mm away, nearest at a
    # shin node 11.5 mm (2.1 of its radii) above the shin's end, on the end's tip (within
    # the 2 r its axis is read over) and with the foot beyond the end on that axis
    # (`_tip_end`). Joined at that node (main), the shin's end stayed a spur: 5 ends and a
    # fourth branch node at the ankle; joined to the end, the figure's 4, 3 and the loop.
    _assert_piece_joined("hand_on_hip", 100, 314, (4, 3, 1), ("l_foot_end",))


def test_toes_beside_the_other_foot_join_the_ankle_fragment_joined_to_their_shin():
    # Crouch, 10 % missing (seed 75): holes left the right ankle a 125-point fragment with
    # no axis (0.7 mm long), joined to the shin's end as its tip, and the right toes a
    # 75-point one. From the ankle fragment's two nodes, the new end's, the toes lay
    # 25.9 mm away, from the left foot's end 25.0 mm, and they were taken for the left
    # foot's continuation (its end lost: 14.5 % of the height off). The end's points are
    # read over its tip (`_tip_nodes`, back to the first node its radius from it): with
    # the shin's end node, 18.6 mm, and the toes join the right ankle.
    fig, res = _holed("crouch", 75)
    assert {125, 75} <= set(res.component_sizes) and len(res.skipped_points) == 0
    assert _topology(res.skeleton) == (5, 2, 0)
    for name in ("l_foot_end", "r_foot_end"):
        assert end_gap(res.skeleton, fig, name) < 2.0, name


def _straight_limb(first_edge: float):
    """A path of 8 nodes along x (radii 5 mm): node 0 at the origin, nodes 1-6 every 10 mm
    from `first_edge` on, node 7 the far end; returns nodes, adjacency, radii."""
    from skeleton.simplification import adjacency_sets
    x = np.concatenate([[0.0], first_edge + 10.0 * np.arange(7)])
    nodes = np.stack([x, np.zeros(8), np.zeros(8)], axis=1) + OFFSET
    edges = np.array([[i, i + 1] for i in range(7)])
    return nodes, adjacency_sets(8, edges), np.full(8, 5.0)


@pytest.mark.parametrize("first_edge, reach, tip", [(10.0, 5.0, [0, 1]), (0.7, 5.0, [0, 1, 2]),
                                                     (4.0, 5.0, [0, 1, 2]), (10.0, 200.0, [0, 1, 2, 3, 4, 5, 6])])
def test_an_end_s_tip_reaches_back_to_the_first_node_its_radius_from_it(first_edge, reach, tip):
    # Radius 5 mm: an end 10 mm from its neighbour has the two of them for its tip; one on
    # top of its neighbour (0.7 mm, a fragment with no axis joined there) or 4 mm from it
    # reaches on to the node 10 mm on from the neighbour, the first 5 mm or more back.
    # Past the whole branch, the tip stops before its last node (valence ≠ 2).
    nodes, adj, _ = _straight_limb(first_edge)
    assert _tip_nodes(nodes, adj, 0, reach) == tip


@pytest.mark.parametrize("b0, tip, joined", [
    (1, (-15.0, 3.0, 0.0), 0),     # b0 on end 0's tip (10 mm back, 2 r), the piece beyond it
    (2, (-15.0, 3.0, 0.0), 2),     # b0 20 mm back, past the tip: the piece faces the limb's side
    (1, (15.0, 20.0, 0.0), 1),     # the piece beside the limb, not beyond end 0
    (6, (95.0, 0.0, 0.0), 7),      # the other end's tip
])
def test_a_piece_facing_an_end_s_tip_joins_that_end(b0, tip, joined):
    nodes, adj, radii = _straight_limb(10.0)
    assert _tip_end(nodes, adj, radii, b0, np.asarray(tip) + OFFSET) == joined


def test_toes_beside_the_other_foot_s_end_are_not_taken_for_its_tip():
    # Hand on hip, 10 % missing (seed 95): holes cut the left leg below the knee and across
    # the foot; the left toes (95 points, 1.2 mm long: no axis) lay 23.9 mm (3.44 r) behind
    # the right foot's end, beside it, and were taken for its tip (the right foot's end
    # lost, 11.5 % of the height off). The gap to that end reads two parts side by side
    # (mean |cosine| of the normals to the way across 0.70, `SIDE_COS`); to the left
    # ankle's end, 24.4 mm in front of it, a cut (0.33), and `join_cut` joins them there.
    fig, res = _holed("hand_on_hip", 95)
    assert 95 in res.component_sizes and len(res.skipped_points) == 0
    assert _topology(res.skeleton) == (4, 3, 1)
    for name in ("l_foot_end", "r_foot_end"):
        assert end_gap(res.skeleton, fig, name) < 2.0, name


@pytest.mark.parametrize("read_normals, joined", [(True, False), (False, True)])
def test_a_piece_with_no_axis_beside_an_end_behind_it_is_not_its_tip(read_normals, joined):
    # A limb (a tube of radius 5 mm along x, nodes every 10 mm up to its end at x = 80) and
    # a one-node piece beside it, behind the end (x 62-68, its axis 17 mm off the limb's:
    # 7 mm = 1.4 r between the surfaces). Within `attach_factor` r, a piece with no axis
    # is the end's tip on whatever side of it it lies, unless the normals at the two sides
    # run along the way across (side by side, `SIDE_COS`): read, they refuse it.
    from skeleton.extract import attach_piece

    rng = np.random.default_rng(5)
    points, normals, nodes, edges, node_of = _tube_limb(rng)
    piece_points, piece_normals = _tube(62.0, 68.0, 5.0, 200, rng, centre=(17.0, 0.0))
    piece_node = np.array([[65.0, 17.0, 0.0]]) + OFFSET
    link = attach_piece(points, node_of, nodes, edges, np.full(9, 5.0), piece_points, np.zeros(200, int),
                        piece_node, np.zeros((0, 2), np.int64), 3.5,
                        *((normals, piece_normals) if read_normals else ()))
    if joined:
        assert link is not None and link.main == 8 and 6.0 < link.gap < 8.0
    else:
        assert link is None
