"""Union skeleton (Algorithm 5) and joint detection on stick figures with known joints."""
import numpy as np
import pytest

from skeleton.joints import detect_joints
from skeleton.union import union_skeleton
from sticks import JOINTED, posed, stick

TRUE_JOINTS = ["neck", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
               "l_hip", "r_hip", "l_knee", "r_knee"]


def bend(joints, child, angle, axis=(0, 1, 0)):
    """Rotate `child`'s subtree about its parent joint."""
    return posed(joints, child, angle, axis)


def poses():
    p1 = bend(bend(bend(JOINTED, "l_hand", 1.0), "r_foot", -0.9, (1, 0, 0)), "head", 0.5, (1, 0, 0))
    p2 = bend(bend(JOINTED, "l_elbow", -0.9), "l_knee", 0.7, (1, 0, 0))
    p3 = bend(bend(bend(JOINTED, "r_elbow", 0.8), "r_hand", -1.1), "l_foot", -0.8, (1, 0, 0))
    return [JOINTED, p1, p2, p3]


def scans(seed, noise=0.4):
    rng = np.random.default_rng(seed)
    out = []
    for p in poses():
        nodes, edges, ids = stick(p, step=rng.uniform(3.0, 5.0), rng=rng, noise=noise)
        out.append((nodes, edges, ids, p))
    return out


def test_union_gives_every_pose_a_position_for_every_shared_node():
    data = scans(0)
    u = union_skeleton([(n, e) for n, e, _, _ in data])
    shared = u.shared()
    assert shared.all()  # same topology in every pose: nothing is left out
    # Union key nodes sit on each pose's own key nodes: the hands are where the hands are.
    for i, (nodes, _, ids, _) in enumerate(data):
        m = u.matches[i]
        for limb in ("l_hand", "r_foot", "head"):
            ref_ids = data[u.reference][2]
            key = m.a.index_of(ref_ids[limb]) if m is not None else None
            if key is not None:
                assert np.allclose(u.positions[i, key], nodes[ids[limb]])
    # Interior union nodes lie on the pose's skeleton polyline (within the sampling noise).
    for i, (nodes, *_rest) in enumerate(data):
        d = np.min(np.linalg.norm(u.positions[i][:, None] - nodes[None], axis=2), axis=1)
        assert np.median(d) < 3.0


@pytest.mark.parametrize("seed", range(3))
def test_joints_found_within_3_percent_of_height(seed):
    data = scans(seed)
    u = union_skeleton([(n, e) for n, e, _, _ in data])
    j = detect_joints(u)
    height = 295.0
    ref_pose = data[u.reference][3]
    truth = np.array([ref_pose[name][0] for name in TRUE_JOINTS], float)
    found = j.xyz()
    d = np.linalg.norm(truth[:, None] - found[None], axis=2)
    hit = d.min(axis=1) < 0.03 * height
    assert hit.mean() >= 0.9, dict(zip(TRUE_JOINTS, d.min(axis=1).round(1)))
    false = (d.min(axis=0) >= 0.03 * height).sum()
    assert false <= 1


def test_leaf_registration_follows_a_junction_that_moves():
    # In one scan the skeleton's chest junction sits 15 mm towards the left arm (as when
    # extraction merges an arm hanging close to the torso): that arm's branch is 15 mm
    # shorter, the other's longer. Registered by normalised arc the elbows slide along the
    # arms; registered from the hands they stay on the elbows.
    rng = np.random.default_rng(5)
    data = []
    for k, p in enumerate(poses()):
        if k == 1:
            p = dict(p, chest=((15.0, 0.0, 215.0), "pelvis"))
        nodes, edges, ids = stick(p, step=4.0, rng=rng, noise=0.2)
        data.append((nodes, edges, p))

    def worst(registration):
        u = union_skeleton([(n, e) for n, e, _ in data], registration=registration)
        out = 0.0
        for limb in ("l_elbow", "r_elbow"):
            at_ref = np.array(data[u.reference][2][limb][0], float)
            node = int(np.nanargmin(np.linalg.norm(u.positions[u.reference] - at_ref, axis=1)))
            out = max(out, max(np.linalg.norm(u.positions[i, node] - np.array(p[limb][0], float))
                               for i, (_, _, p) in enumerate(data)))
        return out

    assert worst("leaf") < 2.0 < 5.0 < worst("arc")
    with pytest.raises(ValueError, match="registration"):
        union_skeleton([(n, e) for n, e, _ in data], registration="absolute")


def test_a_joint_that_never_moved_is_placed_by_symmetry():
    # r_hip never moves in these poses; only its twin l_hip does.
    data = scans(1)
    u = union_skeleton([(n, e) for n, e, _, _ in data])
    with_sym = detect_joints(u)
    without = detect_joints(u, symmetric=False)
    r_hip = np.array(JOINTED["r_hip"][0], float)
    near = lambda j: np.linalg.norm(j.xyz() - r_hip, axis=1).min()
    assert near(without) > 0.03 * 295
    assert near(with_sym) < 0.03 * 295
    assert with_sym.by_symmetry.any()


def test_one_pose_is_not_enough():
    n, e, _, _ = scans(0)[0]
    with pytest.raises(ValueError, match="at least two poses"):
        detect_joints(union_skeleton([(n, e)]))


def test_a_node_off_a_straight_bone_does_not_turn_it():
    # Bones are lines fitted over the bone scale, not chords to one point: a node of a
    # straight forearm displaced 3 mm off the bone in one pose (an extraction's noise) turns
    # the bend by less than 15 degrees (the chord to the point `scale` away turned it by 19).
    from skeleton.joints import _paths_to_leaves, _through_trunk, bend_change
    ps = [JOINTED, posed(JOINTED, "l_hand", 0.8), posed(JOINTED, "l_hand", -0.6, (0, 0, 1)), JOINTED]
    data = []
    for i, p in enumerate(ps):
        nodes, edges, _ = stick(p, step=3.0)
        if i == 3:
            mid = (np.array(p["r_elbow"][0]) + np.array(p["r_hand"][0])) / 2
            nodes = nodes.copy()
            nodes[np.argmin(np.linalg.norm(nodes - mid, axis=1))] += [0.0, 0.0, 3.0]
        data.append((nodes, edges))
    u = union_skeleton(data)
    ref, shared = u.positions[u.reference], u.shared()
    paths = _through_trunk(_paths_to_leaves(len(ref), u.edges, u.root, shared), len(ref), u.edges, u.root, shared)
    path = min(paths, key=lambda p: np.linalg.norm(ref[p[-1]] - JOINTED["r_hand"][0]))
    forearm = [k for k, node in enumerate(path) if -120 < ref[node][0] < -90]
    assert bend_change(u, path, 16.0)[forearm].max() < 15.0


@pytest.mark.parametrize("seed", range(6))
def test_one_joint_per_rotation_peak(seed):
    # A shin node 18 mm below the knee (about one bone scale): the leg bends at both in one
    # pose. The change of bend is one peak along the leg: one joint, between the two, not a
    # second one a node away.
    leg = dict(JOINTED, l_shin=((18, 0, 57), "l_knee"), l_foot=((18, 0, 5), "l_shin"))
    ps = [leg, posed(posed(leg, "l_shin", 0.45, (1, 0, 0)), "l_foot", 0.45, (1, 0, 0)),
          posed(leg, "l_hand", 0.8), posed(leg, "r_hand", 0.8)]
    rng = np.random.default_rng(seed)
    u = union_skeleton([stick(p, step=rng.uniform(3, 5), rng=rng, noise=0.3)[:2] for p in ps])
    j = detect_joints(u, symmetric=False)
    ref = ps[u.reference]
    on_leg = [x for x in j.xyz() if x[0] > 5 and x[2] < 110]
    assert len(on_leg) == 1, np.round(on_leg, 1)
    for name in ("l_knee", "l_shin"):
        assert np.linalg.norm(on_leg[0] - np.array(ref[name][0])) < 14.0


def test_joint_placed_on_the_reference_pose_axis_when_the_trunk_bends():
    # In one pose the trunk bends at the spine and the neck (a crouch), so registered by the
    # trunk onto the reference (or the reference onto it), the upper-arm axes come a little
    # off: the reference's own axis weighs more, and the shoulders land within a millimetre
    # (with all axes weighted alike, up to 1.6 mm).
    body = dict(JOINTED, spine=((0, 0, 185), "pelvis"), chest=((0, 0, 215), "spine"))
    crouch = posed(posed(body, "chest", 0.25, (1, 0, 0)), "neck", 0.2, (1, 0, 0))
    ps = [crouch, posed(body, "l_elbow", 0.6),
          posed(posed(body, "l_elbow", -0.5, (1, 0, 0)), "r_elbow", 0.7), posed(body, "r_elbow", -0.6, (1, 0, 0))]
    for seed in range(6):
        rng = np.random.default_rng(seed)
        u = union_skeleton([stick(p, step=rng.uniform(3, 5), rng=rng, noise=0.3)[:2] for p in ps])
        j = detect_joints(u)
        for name in ("l_shoulder", "r_shoulder"):
            true = np.array(ps[u.reference][name][0])
            assert np.linalg.norm(j.xyz() - true, axis=1).min() < 1.0, (seed, name)


def test_a_branch_that_turns_only_at_its_junction_gets_a_joint():
    # The head turns about the neck, 25 mm above the chest junction, but (as an extracted
    # skeleton of a nodding figure does) every pose's skeleton runs straight from the
    # junction to the head: the turn shows only at the junction. A joint is found on the
    # head branch, on the skeleton node 1.5 bone scales past the junction: within 3 mm of the
    # neck when the reference pose's head did not turn, 8-10 mm when it did (its chord runs
    # off the neck); placed on the child axes it was 5-17 mm off (they meet towards the
    # junction). With no turn there is none within 35 mm. A 26 degree nod turns the chord
    # from the junction by only 18 degrees, under the threshold: the chord's turn is scaled
    # up by the branch's length over its length beyond the joint.
    def straight_head(p):
        q = {k: v for k, v in p.items() if k != "neck"}
        q["head"] = (p["head"][0], "chest")
        return q

    neck = np.array(JOINTED["neck"][0], float)
    for angle, near in ((0.6, lambda d, turned: d < (12.0 if turned else 3.0)),
                        (0.45, lambda d, turned: d < (12.0 if turned else 3.0)),
                        (0.0, lambda d, turned: d > 35.0)):
        for seed in range(3):
            rng = np.random.default_rng(seed)
            ps = [straight_head(JOINTED), straight_head(posed(JOINTED, "head", angle, (1, 0, 0))),
                  straight_head(posed(JOINTED, "l_elbow", 0.7)),
                  straight_head(posed(JOINTED, "r_elbow", -0.6, (1, 0, 0)))]
            u = union_skeleton([stick(p, step=rng.uniform(3, 5), rng=rng, noise=0.3)[:2] for p in ps])
            d = np.linalg.norm(detect_joints(u).xyz() - neck, axis=1).min()
            assert near(d, u.reference == 1), (angle, seed, u.reference, d)


def test_one_badly_registered_pose_drags_the_joint_less():
    # A straight parent bone down to a joint at the origin and a child bone along +x, in four
    # poses turning the child about the joint; in one of them the child bone runs 30 mm off
    # the joint (as a pose whose parent registration is off brings it). The lines are
    # reweighted by how far they pass from the estimate: the joint moves 6.5 mm along the
    # reference's axis, against 17 mm with all lines weighted alike.
    from scipy.spatial.transform import Rotation
    from skeleton.joints import _on_child_axis
    from skeleton.union import UnionSkeleton
    parent = np.stack([np.zeros(30), np.zeros(30), np.linspace(100, 3, 30)], axis=1)
    child = np.stack([np.linspace(3, 60, 20), np.zeros(20), np.zeros(20)], axis=1)
    poses = []
    for k, rotvec in enumerate([(0, 0, 0), (0, 0.5, 0), (0.6, 0, 0), (0, 0, 0.7)]):
        c = child @ Rotation.from_rotvec(rotvec).as_matrix().T + ([0, 30.0, 0] if k == 3 else 0)
        poses.append(np.vstack([parent, np.zeros((1, 3)), c]))
    positions = np.stack(poses)
    n = positions.shape[1]
    u = UnionSkeleton(positions, np.array([(i, i + 1) for i in range(n - 1)]), root=0, reference=0,
                      branch=np.zeros(n, int), arc=np.linspace(0, 1, n))
    place = lambda robust: _on_child_axis(u, list(range(n)), 30, {30}, np.zeros(n, bool), 15.0,
                                          robust=robust)[0]
    assert np.linalg.norm(place(0.65)) < 8.0 < 15.0 < np.linalg.norm(place(1e9))


@pytest.mark.parametrize("seed", range(2))
def test_a_scan_that_lost_a_limb_is_left_out_of_the_union(seed):
    # A fifth scan whose skeleton lost the left arm matches the reference 30-70 times worse
    # than the other four: it is left out, and the left arm's joints are still found (kept
    # in, it cuts the arm out of the intersection and the nearest joints are 8-13 cm away).
    # The four scans of one figure are never left out.
    data = scans(seed)
    u = union_skeleton([(n, e) for n, e, _, _ in data])
    assert not u.excluded.any()
    rng = np.random.default_rng(seed)
    lost = {k: v for k, v in posed(JOINTED, "r_foot", 0.8, (1, 0, 0)).items()
            if k not in ("l_shoulder", "l_elbow", "l_hand")}
    nodes, edges, _ = stick(lost, step=4.0, rng=rng, noise=0.4)
    inputs = [(n, e) for n, e, _, _ in data] + [(nodes, edges)]
    u = union_skeleton(inputs)
    assert u.excluded.tolist() == [False] * 4 + [True]
    assert np.isnan(u.positions[4]).all()
    ref = data[u.reference][3]
    for kept, near in ((u, lambda d: d < 0.03 * 295), (union_skeleton(inputs, outlier_factor=None), lambda d: d > 50.0)):
        found = detect_joints(kept).xyz()
        for name in ("l_shoulder", "l_elbow"):
            assert near(np.linalg.norm(found - np.array(ref[name][0]), axis=1).min()), name


@pytest.mark.parametrize("seed", range(2))
def test_of_three_scans_the_one_that_lost_a_limb_is_left_out(seed):
    # Two scans and a third whose skeleton lost the left arm (the simulated humanoid's crouch
    # at 20k points, seed 3, lost an arm and matched the wave 6.3 times worse than the walk
    # did): measured against the median of the others, here the one other scan, it is the
    # outlier and is left out; the two whole scans are not.
    data = scans(seed)[:3]
    rng = np.random.default_rng(seed)
    lost = {k: v for k, v in posed(JOINTED, "r_foot", 0.8, (1, 0, 0)).items()
            if k not in ("l_shoulder", "l_elbow", "l_hand")}
    nodes, edges, _ = stick(lost, step=4.0, rng=rng, noise=0.4)
    inputs = [(n, e) for n, e, _, _ in data[:2]] + [(nodes, edges)]
    u = union_skeleton(inputs)
    assert u.excluded.tolist() == [False, False, True]
    assert u.shared().sum() > 0.9 * len(u.shared())
    assert not union_skeleton([(n, e) for n, e, _, _ in data]).excluded.any()


@pytest.mark.parametrize("seed", range(3))
def test_a_junction_that_moves_makes_no_trunk_joint(seed):
    # In one scan the pelvis junction sits 6 mm forward, so the trunk and both legs turn into
    # it. Along the trunk (between two junctions) the turn reaches past one bone scale: with
    # a one-scale margin there it reads as a joint of the straight trunk; with the default
    # two scales there is none.
    data = scans(seed)
    nodes, edges, ids, pose = data[2]
    nodes = nodes.copy()
    nodes[ids["pelvis"]] += [0.0, 6.0, 0.0]
    data[2] = (nodes, edges, ids, pose)
    u = union_skeleton([(n, e) for n, e, _, _ in data])
    on_trunk = lambda j: [x for x in j.xyz() if abs(x[0]) < 8 and 150 < x[2] < 215]
    assert on_trunk(detect_joints(u)) == []
    assert len(on_trunk(detect_joints(u, trunk_margin=15.0))) == 1


def test_an_elbow_is_placed_by_its_distance_from_the_hand():
    # In one scan the chest junction sits 18 mm towards the left arm, so the union's nodes
    # slide along that arm and the upper arm registers 1-3 mm off along its axis. The elbow
    # bends in two poses, 70 mm of skeleton from the hand end in both: placed at that
    # distance on the reference's forearm axis it lands within a millimetre (1.5-3.5 mm
    # through the registration alone).
    import functools
    from skeleton import joints
    ps = [JOINTED, posed(posed(JOINTED, "l_hand", 0.9), "l_elbow", 0.4, (1, 0, 0)),
          posed(JOINTED, "l_hand", -0.7, (0, 0, 1)), posed(JOINTED, "l_elbow", -0.5)]
    worst = {0.0: 0.0, 10.0: 0.0}
    for seed in range(4):
        rng = np.random.default_rng(seed)
        data = [stick(dict(p, chest=((18.0, 0.0, 215.0), "pelvis")) if k == 2 else p,
                      step=rng.uniform(3, 5), rng=rng, noise=0.3)[:2] for k, p in enumerate(ps)]
        u = union_skeleton(data)
        true = np.array(ps[u.reference]["l_elbow"][0], float)
        for weight in worst:
            place = joints._on_child_axis
            joints._on_child_axis = functools.partial(place, anchor_weight=weight)
            try:
                found = detect_joints(u).xyz()
            finally:
                joints._on_child_axis = place
            worst[weight] = max(worst[weight], np.linalg.norm(found - true, axis=1).min())
    assert worst[10.0] < 1.2 < 2.0 < worst[0.0], worst


# --- extracted skeletons (issue 6) -------------------------------------------------------
# The whole chain: four poses of the procedural humanoid, each sampled into a noisy cloud,
# skeletonised, the union built and the joints detected. Every listed joint turns by more
# than the threshold in one of nod, walk, wave, crouch but the left elbow (14 degrees in
# walk; placed by symmetry); nod is the only pose that turns the neck.
EXTRACTED_POSES = ("nod", "walk", "wave", "crouch")
LIMB_JOINTS = ["l_elbow", "r_elbow", "l_knee", "r_knee"]


@pytest.fixture(scope="module")
def extracted():
    from sim.figures import make_figure, sample_cloud
    from skeleton.extract import extract_skeleton
    figures, skeletons = [], []
    for pose in EXTRACTED_POSES:
        fig = make_figure("humanoid", pose)
        points, _ = sample_cloud(fig, 10000, noise_mm=0.5, seed=1)
        s = extract_skeleton(points)
        figures.append(fig)
        skeletons.append((s.nodes, s.edges))
    return figures, skeletons, make_figure("humanoid", "rest").height_mm


def test_joints_on_skeletons_extracted_from_noisy_clouds(extracted):
    """The issue's figure: at least 90 % of the listed joints within 3 % of the height (with
    nine joints, all nine) and at most one false joint (a detection near no articulation of
    the figure). This scan set (10k points, noise 0.5 mm, seed 1) measured 9 of 9 and 0 false
    at e4fccb9 (seeds 2 and 3 too); with the extraction of 5446a21 and the joints before
    faf4179 it was 9 of 9 and 2 false (the crouch's left ankle 13 mm off and a joint near its
    right toes), before b89c9ae 8 of 9 and 3 false."""
    figures, skeletons, height = extracted
    u = union_skeleton(skeletons)
    j = detect_joints(u)
    ref = figures[u.reference]
    tol = 0.03 * height
    truth = np.array([ref.joints[ref.joint_names.index(n)] for n in TRUE_JOINTS])
    d = np.linalg.norm(truth[:, None] - j.xyz()[None], axis=2).min(axis=1)
    report = dict(zip(TRUE_JOINTS, d.round(1)))
    assert all(d[TRUE_JOINTS.index(n)] < tol for n in LIMB_JOINTS), report
    assert (d < tol).mean() >= 0.9, report
    rig = np.array([x for x, n in zip(ref.joints, ref.joint_names) if not n.endswith("_end")])
    false = np.linalg.norm(rig[:, None] - j.xyz()[None], axis=2).min(axis=0) >= tol
    assert false.sum() <= 1, j.xyz()[false].round(1)


def test_a_bend_within_a_bone_of_the_tip_makes_no_joint():
    # The last 10 mm of the head (less than the 16 mm bone scale) turns in one pose: the
    # bend change rises towards the tip up to the last node it is measured at and is never
    # seen to fall, so it is the end's shape, not a joint (without the rule: one at z 282-284
    # in all four seeds).
    crowned = dict(JOINTED, head=((0, 0, 285), "neck"), crown=((0, 0, 295), "head"))
    ps = [crowned, posed(crowned, "crown", 1.0, (1, 0, 0)), posed(crowned, "l_elbow", 0.7),
          posed(crowned, "r_elbow", -0.6, (1, 0, 0))]
    for seed in range(4):
        rng = np.random.default_rng(seed)
        u = union_skeleton([stick(p, step=rng.uniform(3, 5), rng=rng, noise=0.3)[:2] for p in ps])
        x = detect_joints(u).xyz()
        assert not (x[:, 2] > 260).any(), (seed, np.round(x[x[:, 2] > 260], 1))


def test_the_union_reference_can_be_chosen():
    data = scans(0)
    skels = [(n, e) for n, e, _, _ in data]
    default = union_skeleton(skels).reference
    other = (default + 1) % len(skels)
    u = union_skeleton(skels, reference=other)
    assert u.reference == other and u.matches[other] is None
    # Its key nodes are that input's own: the reference pose's hands are where they are.
    nodes, _, ids, _ = data[other]
    for limb in ("l_hand", "r_foot", "head"):
        assert np.linalg.norm(u.positions[other] - nodes[ids[limb]], axis=1).min() < 1e-9
    with pytest.raises(ValueError, match="reference=4"):
        union_skeleton(skels, reference=4)


# JOINTED with feet: an ankle 15 mm above the sole and a foot 35 mm long, forward (-y).
FOOTED = dict(JOINTED, l_ankle=((18, 0, 15), "l_knee"), l_foot=((18, -35, 5), "l_ankle"),
              r_ankle=((-18, 0, 15), "r_knee"), r_foot=((-18, -35, 5), "r_ankle"))
FOOTED["l_knee"] = ((18, 0, 75), "l_hip")
FOOTED["r_knee"] = ((-18, 0, 75), "r_hip")


def test_no_joint_where_the_reference_limb_lost_its_end():
    # The reference's legs stop 10 mm above the ankles (a crouch's foot skeleton ends near
    # them), 45 mm short of the others': the union lays the others' ankle bend onto the
    # reference's shin, which is no joint (without the rule: one 12 mm above each ankle,
    # z 26-27, in every seed).
    cut = {k: v for k, v in FOOTED.items() if k not in ("l_foot", "r_foot")}
    cut["l_ankle"], cut["r_ankle"] = ((18, 0, 25), "l_knee"), ((-18, 0, 25), "r_knee")
    ps = [cut, posed(FOOTED, "l_foot", 0.8, (1, 0, 0)), posed(FOOTED, "l_ankle", -0.9, (1, 0, 0)),
          posed(posed(FOOTED, "r_elbow", 0.8), "l_elbow", -0.7)]
    ankles = np.array([FOOTED["l_ankle"][0], FOOTED["r_ankle"][0]], float)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        u = union_skeleton([stick(p, step=rng.uniform(3, 5), rng=rng, noise=0.3)[:2] for p in ps],
                           reference=0)
        x = detect_joints(u).xyz()
        shin = x[x[:, 2] < 60]
        off = np.linalg.norm(shin[:, None] - ankles[None], axis=2).min(axis=1)
        assert (off < 9.0).all(), (seed, np.round(shin[off >= 9.0], 1))
        # The knee that bends stays.
        assert np.linalg.norm(x - np.array(FOOTED["l_knee"][0]), axis=1).min() < 9.0, seed


def test_no_joint_where_the_reference_skeleton_folds_back():
    # The reference's right thigh skeleton runs down to z 100, back up to 122 and down to
    # the knee (a crouch's leg skeleton doubled back at its pelvis junction): the 180
    # degree fold is left out of the bends and no joint is reported near it (without the
    # rule: one at z 113-117, 18-22 mm from any joint, in every seed). The left leg, which
    # bends, keeps its hip and knee.
    hairpin = dict(JOINTED, r_dip=((-18, 0, 100), "r_hip"), r_up=((-18, 4, 122), "r_dip"))
    hairpin["r_knee"] = ((-18, 0, 75), "r_up")
    ps = [hairpin, posed(JOINTED, "l_knee", 0.7, (1, 0, 0)),
          posed(posed(JOINTED, "l_foot", -0.9, (1, 0, 0)), "l_elbow", 0.8),
          posed(posed(JOINTED, "l_knee", 0.8, (1, 0, 0)), "r_elbow", -0.7)]
    true = np.array([xyz for name, (xyz, _) in JOINTED.items()
                     if not name.endswith(("hand", "foot", "head"))], float)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        u = union_skeleton([stick(p, step=rng.uniform(3, 5), rng=rng, noise=0.3)[:2] for p in ps],
                           reference=0)
        x = detect_joints(u).xyz()
        off = np.linalg.norm(x[:, None] - true[None], axis=2).min(axis=1)
        assert (off < 9.0).all(), (seed, np.round(x[off >= 9.0], 1))
        for name in ("l_hip", "l_knee"):
            assert np.linalg.norm(x - np.array(JOINTED[name][0]), axis=1).min() < 9.0, (seed, name)


@pytest.mark.parametrize("seed", range(2))
def test_a_scan_whose_skeleton_folds_back_is_left_out_of_the_union(seed):
    # A fifth scan, sparser than the others (the paper's rule would make it the reference),
    # whose right thigh skeleton doubles back (down to z 100, up to 122, down to the knee):
    # it is left out and the other four give the union its reference (without the rule it
    # is the reference).
    data = scans(seed)
    hairpin = dict(JOINTED, r_dip=((-18, 0, 100), "r_hip"), r_up=((-18, 4, 122), "r_dip"))
    hairpin["r_knee"] = ((-18, 0, 75), "r_up")
    rng = np.random.default_rng(seed)
    nodes, edges, _ = stick(hairpin, step=7.0, rng=rng, noise=0.3)
    inputs = [(n, e) for n, e, _, _ in data] + [(nodes, edges)]
    u = union_skeleton(inputs)
    assert u.excluded.tolist() == [False] * 4 + [True] and u.reference != 4
    assert union_skeleton(inputs, fold_deg=None).reference == 4
    # Two scans that do not fold are enough to leave it out (walk, wave and a folded
    # crouch); with only one, none is left out.
    assert union_skeleton(inputs[2:]).excluded.tolist() == [False, False, True]
    assert not union_skeleton(inputs[3:]).excluded.any()


@pytest.mark.parametrize("seed", range(3))
def test_a_pose_with_the_hand_on_the_hip_gives_its_arm_joints(seed):
    # The hand resting on the hip closes a loop through the arm. Matched as a tree broken off
    # the hip (`skeleton.matching.match_skeletons`' break_cycles), that pose's arm is part of
    # the union: the left shoulder and elbow are found and placed in it too, within 3 % of
    # the height. Matched whole, its arm maps onto nothing: it is cut out of the union (or
    # the pose left out), and the joints have no position in that pose.
    from sticks import HAND_ON_HIP, HAND_ON_HIP_EDGE
    rng = np.random.default_rng(seed)
    ps = poses()
    ps[2] = posed(HAND_ON_HIP, "l_knee", 0.7, (1, 0, 0))
    data = [stick(p, step=rng.uniform(3.0, 5.0), rng=rng, noise=0.3,
                  extra=HAND_ON_HIP_EDGE if k == 2 else ())[:2] for k, p in enumerate(ps)]
    tol = 0.03 * 295

    def arm_error(**options):
        u = union_skeleton(data, **options)
        j = detect_joints(u)
        worst = 0.0
        for name in ("l_shoulder", "l_elbow"):
            at_ref = np.linalg.norm(j.xyz() - np.array(ps[u.reference][name][0]), axis=1)
            if not at_ref.size or at_ref.min() >= tol:
                return np.inf
            in_hoh = np.linalg.norm(j.positions[2, at_ref.argmin()] - np.array(ps[2][name][0]))
            worst = max(worst, in_hoh if np.isfinite(in_hoh) else np.inf)
        return worst

    assert arm_error() < tol
    assert not arm_error(break_cycles=False) < tol


def test_the_reference_is_a_tree_when_one_scan_closes_a_loop():
    # Of a free-armed scan and a hand-on-hip one, the looped skeleton has fewer nodes (the
    # paper's rule would make it the reference), but the free arm cannot match its loop:
    # the tree is the reference, the loop is broken to fit it, and the arm is shared.
    from sticks import HAND_ON_HIP, HAND_ON_HIP_EDGE
    free = stick(posed(JOINTED, "l_knee", 0.7, (1, 0, 0)), step=3.0)
    loop = stick(HAND_ON_HIP, step=5.0, extra=HAND_ON_HIP_EDGE)
    assert len(loop[0]) < len(free[0])
    u = union_skeleton([free[:2], loop[:2]])
    assert u.reference == 0
    elbow = np.array(JOINTED["l_elbow"][0], float)
    near = np.linalg.norm(u.positions[0] - elbow, axis=1) < 5.0
    assert (near & u.shared()).any()


@pytest.mark.parametrize("seed", range(3))
def test_no_twin_joint_beside_a_joint_the_twin_limb_shows(seed):
    # Both elbows bend, but the right one sits 20 mm (1.2 bone scales) further out along its
    # arm than the left one's mirror image (the arms are equally long): the right arm's own
    # elbow is that joint, and no second one is mirrored onto the arm beside it (within one
    # bone scale only, it was: a false joint 20 mm from the elbow).
    body = dict(JOINTED, r_elbow=((-100, 0, 215), "r_shoulder"))
    ps = [body, posed(body, "l_hand", 0.9), posed(body, "r_hand", -0.9), posed(body, "l_foot", 0.7, (1, 0, 0))]
    rng = np.random.default_rng(seed)
    u = union_skeleton([stick(p, step=rng.uniform(3, 5), rng=rng, noise=0.3)[:2] for p in ps])
    j = detect_joints(u)
    ref = ps[u.reference]
    forearm_and_elbow = [x for x in j.xyz() if x[0] < -55 and x[2] > 190]
    assert len(forearm_and_elbow) == 1, np.round(forearm_and_elbow, 1)
    assert np.linalg.norm(forearm_and_elbow[0] - np.array(ref["r_elbow"][0])) < 0.03 * 295


def test_arms_of_crosswise_lengths_map_left_onto_left():
    # The free right arm is 22 mm shorter in one scan, the left arm in the other (a walk's
    # extracted arms were 161 and 155 mm long, a wave's 151 and 162): topologically the
    # left/right swap rates best, by more than the matching's default shortlist. The
    # union's wider shortlist (tolerance 10) lets the geometry pair left with left (with
    # 5 it swapped them).
    a = dict(JOINTED, r_hand=((-108, 0, 215), "r_elbow"))
    b = posed(dict(JOINTED, l_hand=((108, 0, 215), "l_elbow")), "l_hand", 0.6)
    (na, ea, ida), (nb, eb, idb) = stick(a, step=4.0), stick(b, step=4.0)
    u = union_skeleton([(na, ea), (nb, eb)])
    ids_ref, ids_other = (ida, idb) if u.reference == 0 else (idb, ida)
    pairs = dict(u.matches[1 - u.reference].node_pairs())
    for limb in ("l_hand", "r_hand", "l_foot", "r_foot", "head"):
        assert pairs[ids_ref[limb]] == ids_other[limb], limb
