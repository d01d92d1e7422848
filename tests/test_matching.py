"""Skeleton matching (Algorithms 1–4) on skeletons whose correspondence is known."""
import numpy as np
import pytest

from skeleton.branches import collapse, central_key_node
from skeleton.matching import evaluate, match_graphs, match_skeletons

from sticks import HUMANOID, posed, stick


def test_collapse_keeps_branch_lengths_and_node_counts():
    nodes, edges, ids = stick(step=5.0)
    g = collapse(nodes, edges)
    assert sorted(g.valence.tolist()) == [1] * 5 + [3, 4]
    assert len(g.branches) == 6
    arm = next(b for b in g.branches if ids["l_hand"] in (b.path[0], b.path[-1]))
    true_len = (np.linalg.norm(np.subtract(HUMANOID["l_elbow"][0], HUMANOID["chest"][0]))
                + np.linalg.norm(np.subtract(HUMANOID["l_hand"][0], HUMANOID["l_elbow"][0])))
    assert arm.length == pytest.approx(true_len)
    assert arm.former_nodes == len(arm.path) - 2 > 10


def test_central_root_is_the_same_junction_in_two_poses():
    a = collapse(*stick(step=5.0)[:2])
    b = collapse(*stick(posed(HUMANOID, "l_elbow", 1.2), step=4.0)[:2])
    assert a.key_nodes[central_key_node(a)] == 0  # pelvis
    assert b.key_nodes[central_key_node(b)] == 0


@pytest.mark.parametrize("seed", range(5))
def test_limbs_map_onto_the_same_limbs_across_poses_and_samplings(seed):
    rng = np.random.default_rng(seed)
    pose = posed(posed(HUMANOID, "l_elbow", rng.uniform(-1.5, 1.5)), "r_knee",
                 rng.uniform(-1.0, 1.0), axis=(1, 0, 0))
    na, ea, ida = stick(HUMANOID)                       # ground-truth joints only
    nb, eb, idb = stick(pose, step=rng.uniform(3, 6), rng=rng, noise=0.8)  # "extracted"
    m = match_skeletons(na, ea, nb, eb)
    pairs = dict(m.node_pairs())
    for limb in ("head", "l_hand", "r_hand", "l_foot", "r_foot", "pelvis", "chest"):
        assert pairs[ida[limb]] == idb[limb], limb


def test_an_extra_limb_is_left_unmapped_and_the_rest_matches():
    # The figure with the extra limb is the second skeleton: its pelvis has valence 4, and a
    # node may only map onto one of equal or higher valence (CanMatch).
    with_tail = dict(HUMANOID, tail_tip=((0, -60, 120), "pelvis"))
    na, ea, ida = stick(HUMANOID, step=5.0)
    nb, eb, idb = stick(with_tail, step=4.0)
    m = match_skeletons(na, ea, nb, eb)
    pairs = dict(m.node_pairs())
    assert idb["tail_tip"] not in pairs.values()
    for limb in ("head", "l_hand", "r_hand", "l_foot", "r_foot", "pelvis", "chest"):
        assert pairs[ida[limb]] == idb[limb]
    tail = next(j for j, br in enumerate(m.b.branches) if idb["tail_tip"] in br.path)
    assert tail not in {j for _, j in m.best.branch_pairs}
    assert len(m.best.branch_pairs) == len(m.a.branches)


def test_the_next_best_solutions_are_the_mirrored_ones():
    na, ea, ida = stick(step=5.0)
    m = match_skeletons(na, ea, na, ea)
    assert m.best.error == 0 and m.best.geometry == 0
    mirrored = [s for s in m.solutions[1:] if s.error == 0]
    assert mirrored, "the left/right swap has the same topology and must be a candidate"
    assert all(s.geometry > 5 for s in mirrored)  # mm: a swapped pair of limbs is far off


def test_evaluate_agrees_with_the_incremental_search():
    na, ea, _ = stick(step=5.0)
    nb, eb, _ = stick(posed(HUMANOID, "l_knee", 0.7), step=3.0)
    a, b = collapse(na, ea), collapse(nb, eb)
    sols, _ = match_graphs(a, b, central_key_node(a))
    for s in sols:
        err, pairs = evaluate(a, b, list(s.assignment))
        assert err == pytest.approx(s.error)
        assert sorted(pairs) == sorted(s.branch_pairs)


def test_a_cycle_matches_a_cycle():
    # Hand on hip: the left hand joins the pelvis, closing a loop.
    loop = posed(HUMANOID, "l_elbow", 0.0)
    na, ea, ida = stick(loop, step=5.0, extra=[("l_hand", "pelvis")])
    nb, eb, idb = stick(loop, step=4.0, extra=[("l_hand", "pelvis")])
    m = match_skeletons(na, ea, nb, eb)
    pairs = dict(m.node_pairs())
    assert pairs[ida["chest"]] == idb["chest"] and pairs[ida["pelvis"]] == idb["pelvis"]
    assert len(m.best.branch_pairs) == len(m.a.branches)


def test_pruned_search_finds_what_the_exhaustive_one_finds_visiting_less():
    na, ea, _ = stick(step=5.0)
    nb, eb, _ = stick(posed(HUMANOID, "r_elbow", -0.8), step=4.0)
    fast = match_skeletons(na, ea, nb, eb)
    slow = match_skeletons(na, ea, nb, eb, exhaustive=True)
    assert fast.best.assignment == slow.best.assignment
    assert fast.searched < slow.searched


def test_a_hand_on_hip_loop_is_broken_off_the_hip_to_match_a_free_arm():
    # The hand resting on the hip closes a loop that the free-armed figure has not: the arm
    # joins the hip junction (merged with the pelvis, as extraction gives it). Unbroken, the
    # free hand can map onto no node of the loop and the whole arm goes unmatched; broken by
    # duplicating the junction at the arm's end, the arm is a limb again and maps onto the arm.
    from sticks import HAND_ON_HIP, HAND_ON_HIP_EDGE, JOINTED
    na, ea, ida = stick(JOINTED, step=5.0)
    nb, eb, idb = stick(HAND_ON_HIP, step=4.0, extra=HAND_ON_HIP_EDGE)
    whole = match_skeletons(na, ea, nb, eb, break_cycles=False)
    assert dict(whole.node_pairs()).get(ida["l_hand"]) is None
    m = match_skeletons(na, ea, nb, eb)
    pairs = dict(m.node_pairs())
    hand = pairs[ida["l_hand"]]
    assert m.twins == {hand: idb["pelvis"]}            # the pelvis, with l_hip merged into it
    assert np.allclose(m.b.nodes[hand], m.b.nodes[idb["pelvis"]])
    for limb in ("head", "r_hand", "l_foot", "r_foot", "pelvis", "chest"):
        assert pairs[ida[limb]] == idb[limb], limb
    arm = next(j for i, j in m.best.branch_pairs if ida["l_elbow"] in m.a.branches[i].path)
    assert idb["l_elbow"] in m.b.branches[arm].path
    assert len(m.best.branch_pairs) == len(m.a.branches)
    assert m.best.error < whole.best.error / 3
    assert m.to_json()["twins_b"] == [[hand, idb["pelvis"]]]


def test_break_cycle_duplicates_the_node_at_one_end_of_a_branch():
    from skeleton.branches import break_cycle, cycle_branches
    nodes, edges, ids = stick(HUMANOID, extra=[("l_hand", "pelvis")])
    g = collapse(nodes, edges)
    # The loop: the spine and the arm, both from the chest to the pelvis; legs, head and the
    # other arm are bridges.
    loop = cycle_branches(g)
    assert len(loop) == 2
    assert all(set(g.key_nodes[list(g.branches[i].ends)]) == {ids["pelvis"], ids["chest"]} for i in loop)
    arm = next(i for i in loop if ids["l_elbow"] in g.branches[i].path)
    end = 0 if g.branches[arm].path[0] == ids["pelvis"] else 1
    n2, e2, (dup, twin) = break_cycle(nodes, edges, g, arm, end)
    assert twin == ids["pelvis"] and dup == len(nodes) and np.allclose(n2[dup], n2[twin])
    tree = collapse(n2, e2)
    assert cycle_branches(tree) == []
    assert len(tree.branches) == len(g.branches) and len(e2) == len(edges)
    hand_end = next(b for b in tree.branches if ids["l_elbow"] in b.path)
    assert dup in (hand_end.path[0], hand_end.path[-1])
    assert hand_end.length == pytest.approx(g.branches[arm].length)
    with pytest.raises(ValueError, match="branch=99"):
        break_cycle(nodes, edges, g, 99, 0)


def test_the_branch_a_broken_cycle_leaves_does_not_rate_by_its_length():
    # The free figure's right arm is 8 mm longer than its left (as extracted arms are); the
    # hand-on-hip figure's broken arm runs on from the hand to the hip junction, longer
    # than any arm. Rated by length, the free right arm fits the broken arm better than the
    # right arm does, the left/right swap rates best and the geometry never sees the
    # right assignment; the broken branch pairs at no cost and the geometry decides.
    from sticks import HAND_ON_HIP, HAND_ON_HIP_EDGE, JOINTED
    longer = dict(JOINTED, r_hand=((-138, 0, 215), "r_elbow"))
    na, ea, ida = stick(longer, step=5.0)
    nb, eb, idb = stick(HAND_ON_HIP, step=4.0, extra=HAND_ON_HIP_EDGE)
    m = match_skeletons(na, ea, nb, eb)
    pairs = dict(m.node_pairs())
    assert pairs[ida["r_hand"]] == idb["r_hand"]
    assert m.twins == {pairs[ida["l_hand"]]: idb["pelvis"]}


def test_geometry_prefers_no_solution_that_leaves_a_limb_out():
    # With a wide shortlist, leaving the arm that moved unmatched gives the smallest mean
    # distance over the remaining branches (0 mm here); solutions that pair every branch
    # come first, and among them the geometry finds the arm.
    na, ea, ida = stick(HUMANOID, step=5.0)
    nb, eb, idb = stick(posed(HUMANOID, "l_elbow", 1.6), step=4.0)
    m = match_skeletons(na, ea, nb, eb, tolerance=40.0)
    assert any(len(s.branch_pairs) < len(m.a.branches) for s in m.solutions)
    assert len(m.best.branch_pairs) == len(m.a.branches)
    pairs = dict(m.node_pairs())
    for limb in ("head", "l_hand", "r_hand", "l_foot", "r_foot"):
        assert pairs[ida[limb]] == idb[limb], limb


def _fingered(joints, lengths_l, lengths_r):
    """`joints` with fingers of the given lengths (mm) fanned out of each hand."""
    out = dict(joints)
    for side, sgn, lengths in (("l", 1, lengths_l), ("r", -1, lengths_r)):
        hand = np.array(joints[f"{side}_hand"][0], float)
        for k, length in enumerate(lengths):
            ang = np.radians(-40 + 20 * k)
            out[f"{side}_f{k}"] = (tuple(hand + length * np.array([sgn * np.cos(ang), 0.0, np.sin(ang)])),
                                   f"{side}_hand")
    return out


FIVE = [14, 16, 17, 16, 13]


def test_fingers_are_detail_left_out_of_the_match():
    """Five fingers a hand against four on one hand: with them in, the backtracking took 74 s
    (5.6 million partial assignments) and mapped neither hand; left out, 38."""
    na, ea, ia = stick(_fingered(HUMANOID, FIVE, FIVE), step=5)
    nb, eb, ib = stick(_fingered(posed(HUMANOID, "l_elbow", 0.5), [15, 17, 15, 12], [13, 17, 16, 15, 14]), step=5)
    m = match_skeletons(na, ea, nb, eb)
    pairs = dict(m.node_pairs())
    assert m.complete and m.searched < 1000
    for n in ("head", "l_hand", "r_hand", "l_foot", "r_foot"):
        assert pairs[ia[n]] == ib[n], n
    assert not {ia[f"l_f{k}"] for k in range(5)} & set(pairs)


def test_a_search_past_its_budget_returns_the_best_found_and_says_so():
    na, ea, _ = stick(_fingered(HUMANOID, FIVE, FIVE), step=5)
    nb, eb, _ = stick(_fingered(posed(HUMANOID, "l_elbow", 0.5), [15, 17, 15, 12], [13, 17, 16, 15, 14]), step=5)
    m = match_skeletons(na, ea, nb, eb, detail=None, max_visits=20_000)
    assert not m.complete and m.solutions and np.isfinite(m.best.error)
    assert m.to_json()["complete"] is False
    # A pair the bound handles is untouched by the budget.
    a, b = stick(), stick(posed(HUMANOID, "l_elbow", 0.5))
    free, tight = match_skeletons(*a[:2], *b[:2], max_visits=None), match_skeletons(*a[:2], *b[:2], max_visits=10_000)
    assert tight.complete and tight.node_pairs() == free.node_pairs()
