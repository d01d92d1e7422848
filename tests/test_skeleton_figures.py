"""Skeletons of the simulator's articulated figures against their ground-truth bones.

Small clouds (5–6k points) keep most of this fast; the humanoid at rest is also checked at
15k points against the issue's targets themselves (node error mean < 0.5 %, p95 < 1.5 %,
junctions and ends within 2 % of the height), and with noise at 20k points. bench/bench_skeleton.py
measures all poses at 20k points and more, against pc-skeletor; its structural check
(`structure_diff`: which key nodes each chain joins, not only how many there are) is
pinned down here on closed-form graphs at the true joints.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from sim.figures import make_figure, sample_cloud
from skeleton.extract import run_extraction
from skeleton.simplification import SimplificationParams

from skeleton_shapes import figure_skeleton, segment_distance

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from bench_skeleton import RING, key_chains, score  # noqa: E402
from skeleton_floors import true_graph  # noqa: E402


def _truth(fig):
    edges = np.array(list(fig.bones) + list(fig.extra_edges))
    deg = np.bincount(edges.ravel(), minlength=len(fig.joints))
    segments = [(fig.joints[a], fig.joints[b]) for a, b in edges]
    return segments, np.nonzero(deg == 1)[0], np.nonzero(deg > 2)[0]


def _check(fig, skel, node_mean, node_p95, junction, end):
    """Node, junction and end errors within the given fractions of the figure's height."""
    segments, ends, branches = _truth(fig)
    h = fig.height_mm
    d = segment_distance(skel.nodes, segments)
    assert d.mean() < node_mean * h, d.mean() / h
    assert np.percentile(d, 95) < node_p95 * h
    gap_j = np.linalg.norm(fig.joints[branches][:, None] - skel.nodes[skel.branch_nodes()][None], axis=2).min(1)
    assert (gap_j < junction * h).all(), gap_j / h
    gap_e = np.linalg.norm(fig.joints[ends][:, None] - skel.nodes[skel.ends()][None], axis=2).min(1)
    assert (gap_e < end * h).all(), gap_e / h


@pytest.fixture(scope="module")
def humanoid_rest():
    return make_figure("humanoid", "rest")


def test_humanoid_rest_has_five_ends_two_junctions_no_cycle(humanoid_rest):
    fig = humanoid_rest
    pts, _ = sample_cloud(fig, 5000, seed=1)
    skel = run_extraction(pts).skeleton
    assert len(skel.ends()) == 5
    assert sorted(skel.degrees()[skel.branch_nodes()].tolist()) == [3, 4]   # pelvis, chest
    assert skel.cycle_count() == 0 and skel.component_count() == 1
    _check(fig, skel, node_mean=0.005, node_p95=0.015, junction=0.025, end=0.025)


def test_humanoid_with_noise_of_0_3_percent(humanoid_rest):
    fig = humanoid_rest
    pts, _ = sample_cloud(fig, 5000, noise_mm=0.003 * fig.height_mm, seed=1)
    skel = run_extraction(pts).skeleton
    assert len(skel.ends()) == 5 and len(skel.branch_nodes()) == 2 and skel.cycle_count() == 0
    _check(fig, skel, node_mean=0.006, node_p95=0.015, junction=0.03, end=0.03)


def test_humanoid_at_15k_points_meets_the_issue_targets(humanoid_rest):
    fig = humanoid_rest
    pts, _ = sample_cloud(fig, 15000, seed=1)
    skel = run_extraction(pts).skeleton
    assert len(skel.ends()) == 5 and len(skel.branch_nodes()) == 2 and skel.cycle_count() == 0
    _check(fig, skel, node_mean=0.005, node_p95=0.015, junction=0.02, end=0.02)


def test_noisy_humanoid_at_20k_points_has_its_pelvis_in_the_pelvis():
    # The contraction leaves the torso a sheet whose crotch edge rises between the legs;
    # the collapse put the pelvis node on that edge, 18 mm (6 % of the height) below the
    # joint in this cloud. Centred on the largest inscribed ball it is within 2 %. The
    # chest stays 4–8 mm above its joint, near the middle of the chest, where a curve
    # skeleton sees the arms join (the joint is where the clavicle axes meet inside it).
    skel, fig = figure_skeleton("humanoid", "rest", seed=1, noise=0.003)
    assert len(skel.ends()) == 5 and len(skel.branch_nodes()) == 2 and skel.cycle_count() == 0
    _check(fig, skel, node_mean=0.005, node_p95=0.015, junction=0.03, end=0.02)
    pelvis = fig.joints[fig.joint_names.index("pelvis")]
    gap = np.linalg.norm(skel.nodes[skel.branch_nodes()] - pelvis, axis=1).min()
    assert gap < 0.02 * fig.height_mm, gap / fig.height_mm


def test_crouching_humanoid_ends_at_its_toes():
    # Crouched, the shins slope back towards the heels; each foot collapses into one end
    # node, and the tip of the branch is followed along the surface to the toe (in space
    # the heel can be the farther from the shin). With noise, seed 5: the left foot's end
    # is 0.49 % of the height from the toe, 12.9 % with the tip taken farthest in space.
    # Seed 1, where the rule was found (10 % off), ends at its toes either way now that the
    # cap's normal lines place the end.
    skel, fig = figure_skeleton("humanoid", "crouch", seed=5, noise=0.003)
    assert len(skel.ends()) == 5 and len(skel.branch_nodes()) == 2 and skel.cycle_count() == 0
    _check(fig, skel, node_mean=0.005, node_p95=0.015, junction=0.03, end=0.02)


@pytest.mark.parametrize("seed", [4])
def test_crouched_humanoid_with_noise_keeps_its_legs_and_pelvis(seed):
    # crouch, 0.5 mm noise, 20k points. Seed 3: the contraction's seventh iteration (area
    # shrunk by a factor 0.86 only, the cross-sections already gone) drew both legs into the
    # torso's sheet: one branch node, four ends. Seed 4: the pelvis node, 7 mm deep (r 17 mm),
    # moved 36 mm down the right thigh, whose tube is 8.6 mm deep, 36 mm from the pelvis.
    # Two rules of centre_junctions keep it now, each enough alone: a node in no ball moves
    # only into a ball at least `ball` r deep (9261ad4), and a shallow node takes the ball
    # its depth climbs to (3097143); with both off the node is 36.3 mm off again.
    fig = make_figure("humanoid", "crouch")
    pts, _ = sample_cloud(fig, 20000, noise_mm=0.5, seed=seed)
    skel = run_extraction(pts).skeleton
    deg = skel.degrees()
    assert (deg == 1).sum() == 5 and (deg > 2).sum() == 2 and len(skel.edges) == len(skel.nodes) - 1
    pelvis = fig.joints[fig.joint_names.index("pelvis")]
    branch = skel.nodes[deg > 2]
    assert np.linalg.norm(branch - pelvis, axis=1).min() < 15.0, branch


def test_hand_on_hip_keeps_its_loop():
    fig = make_figure("humanoid", "hand_on_hip")
    pts, _ = sample_cloud(fig, 5000, seed=1)
    skel = run_extraction(pts).skeleton
    assert skel.cycle_count() == 1 == len(fig.extra_edges)
    assert len(skel.ends()) == 4
    _check(fig, skel, node_mean=0.005, node_p95=0.015, junction=0.07, end=0.03)


def test_noisy_hand_on_hip_ends_within_2_percent():
    # With noise (seed 6) the top of the head comes out as a small node of 16 points and a
    # radius of 4.2 mm; the end is placed with its neighbour's radius (11.7 mm), which the
    # head's cap needs (with its own, the end is 3.0 % of the height off; 0.3 %). At seed 1,
    # where the rule was found (2.7 %), the end is as good with either radius since the
    # cap's normal lines place it.
    skel, fig = figure_skeleton("humanoid", "hand_on_hip", seed=6, noise=0.003)
    assert skel.cycle_count() == 1 and len(skel.ends()) == 4
    _, ends, branches = _truth(fig)
    gap = np.linalg.norm(fig.joints[ends][:, None] - skel.nodes[skel.ends()][None], axis=2).min(1)
    assert (gap < 0.02 * fig.height_mm).all(), gap / fig.height_mm
    # the collapse fuses the hand's branch and the pelvis into one node of valence 4 (two
    # branch nodes without split_junctions); split_junctions gives the hip its own node
    assert len(skel.branch_nodes()) == len(branches) == 3
    hip = fig.joints[fig.joint_names.index("l_hip")]
    assert np.linalg.norm(skel.nodes[skel.branch_nodes()] - hip, axis=1).min() < 0.04 * fig.height_mm


def test_missing_patches_do_not_make_cycles(humanoid_rest):
    # With 10 % of the surface gone in patches, the chest ring around a hole contracts to a
    # loop; the cycle rule zips it closed (and without the rule the loop is there).
    fig = humanoid_rest
    pts, _ = sample_cloud(fig, 6000, missing_fraction=0.1, seed=1)
    skel = run_extraction(pts).skeleton
    assert skel.cycle_count() == 0 and len(skel.ends()) == 5
    raw = run_extraction(pts, simplification=SimplificationParams(cycle_factor=0.0)).skeleton
    assert raw.cycle_count() == 1
    segments, _, _ = _truth(fig)
    assert segment_distance(skel.nodes, segments).mean() < 0.006 * fig.height_mm


def test_quadruped_has_six_ends():
    fig = make_figure("quadruped", "rest")
    pts, _ = sample_cloud(fig, 5000, seed=1)
    skel = run_extraction(pts).skeleton
    assert len(skel.ends()) == 6 and len(skel.branch_nodes()) == 2 and skel.cycle_count() == 0
    _check(fig, skel, node_mean=0.01, node_p95=0.025, junction=0.1, end=0.04)


def test_foot_collapsed_into_one_end_node_ends_at_its_toes():
    # A hole on the instep of the T-posed humanoid's right foot: the foot, ankle to toes,
    # is one end node by the ankle, and its end has to move 2.7 radii to the toes (it was
    # 9 % of the height off when moves were limited to 2 radii).
    skel, fig = figure_skeleton("humanoid", "tpose", seed=1, missing=0.1)
    assert len(skel.ends()) == 5 and len(skel.branch_nodes()) == 2 and skel.cycle_count() == 0
    _, ends, _ = _truth(fig)
    gap = np.linalg.norm(fig.joints[ends][:, None] - skel.nodes[skel.ends()][None], axis=2).min(1)
    assert (gap < 0.02 * fig.height_mm).all(), gap / fig.height_mm


def _subdivided(nodes: np.ndarray, edges: np.ndarray, pieces: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The graph with edge i cut into pieces[i] edges by degree-2 nodes on the segment."""
    nodes, out = list(nodes), []
    for (a, b), k in zip(edges, pieces):
        chain = [a] + [len(nodes) + i for i in range(k - 1)] + [b]
        nodes += [nodes[a] + (nodes[b] - nodes[a]) * t for t in np.arange(1, k) / k]
        out += list(zip(chain[:-1], chain[1:]))
    return np.array(nodes), np.array(out)


def _rewired(fig, drop: list[tuple[str, str]], add: list[tuple[str, str]]) -> tuple[np.ndarray, np.ndarray]:
    """Nodes at the true joints and the truth's edges with the named joint pairs `drop`
    taken out and `add` put in; "chest_half" names one more node, 8 mm in front of the
    chest joint (a chest split in two)."""
    chest = fig.joints[fig.joint_names.index("chest")]
    nodes = np.vstack([fig.joints, chest + [0.0, -8.0, 0.0]])
    names = list(fig.joint_names) + ["chest_half"]
    edges = [tuple(e) for e in true_graph(fig)[0].tolist()]
    for a, b in drop:
        edges.remove((names.index(a), names.index(b)))
    return nodes, np.array(edges + [(names.index(a), names.index(b)) for a, b in add])


def test_key_chains_count_parallel_chains_loops_and_rings():
    # 0-1-2-0 is a loop on nothing but degree-2 nodes; 3's two chains to 5 run in parallel
    edges = np.array([[0, 1], [1, 2], [2, 0], [3, 4], [4, 5], [3, 6], [6, 5], [5, 7], [3, 8]])
    assert sorted(key_chains(edges, 10)) == [(RING, RING), (3, 5), (3, 5), (3, 8), (5, 7)]
    # a loop from a key node back to itself
    assert sorted(key_chains(np.array([[0, 1], [1, 2], [2, 0], [0, 3]]), 4)) == [(0, 0), (0, 3)]


@pytest.mark.parametrize("body,pose", [("humanoid", "rest"), ("humanoid", "hand_on_hip"),
                                       ("quadruped", "rest")])
def test_the_truths_own_graph_has_its_structure_at_any_chain_length(body, pose):
    fig = make_figure(body, pose)
    edges = true_graph(fig)[0]
    r = score(fig, fig.joints, edges)
    assert r["topology_ok"] == r["structure_ok"] == 1 and r["structure_diff"] == []
    pieces = [1 + (7 * i) % 5 for i in range(len(edges))]   # 1 to 5 edges per bone
    nodes, cut = _subdivided(fig.joints, edges, pieces)
    r = score(fig, nodes, cut)
    assert r["topology_ok"] == r["structure_ok"] == 1 and r["structure_diff"] == []


def test_a_limb_hanging_from_the_other_junction_has_the_counts_but_not_the_structure():
    # wave with 10 % missing, seed 90 (session 13): the left arm hung from the pelvis with
    # five ends and two branch nodes, as the truth has them
    fig = make_figure("humanoid", "wave")
    nodes, edges = _rewired(fig, drop=[("chest", "l_shoulder")], add=[("pelvis", "l_shoulder")])
    r = score(fig, nodes, edges)
    assert r["topology_ok"] == 1 and r["structure_ok"] == 0
    assert r["structure_diff"] == ["l_hand_end chain ends at pelvis, truth chest"]


def test_a_chest_split_in_two_fails_the_structure():
    # at rest the counts give it away already (three branch nodes)
    split = [("chest", "r_shoulder"), ("spine", "chest")]
    halves = [("chest", "chest_half"), ("chest_half", "r_shoulder"), ("chest_half", "spine")]
    fig = make_figure("humanoid", "rest")
    r = score(fig, *_rewired(fig, drop=split, add=halves))
    assert r["topology_ok"] == r["structure_ok"] == 0 and r["structure_diff"]
    # in hand on hip with the left hip fused into the pelvis as well, the counts are the
    # truth's (e4 b3 c1) and only the structure tells: the pelvis holds the hand's chain
    # and the left leg, one chest half stands for the hip
    fig = make_figure("humanoid", "hand_on_hip")
    fused = [("pelvis", "l_hip"), ("l_hip", "l_knee"), ("l_hand_end", "l_hip")]
    r = score(fig, *_rewired(fig, drop=split + fused,
                             add=halves + [("pelvis", "l_knee"), ("l_hand_end", "pelvis")]))
    assert (r["ends"], r["branch_nodes"], r["cycles"], r["topology_ok"]) == (4, 3, 1, 1)
    assert r["structure_ok"] == 0 and r["structure_diff"], r["structure_diff"]


def test_a_skeleton_without_edges_scores_as_wrong_everywhere():
    fig = make_figure("humanoid", "rest")
    r = score(fig, fig.joints[:3], np.empty((0, 2), np.int64))
    assert (r["topology_ok"], r["structure_ok"], r["ends"], r["branch_nodes"]) == (0, 0, 0, 0)
    assert r["node_err_mean_pct"] == r["node_err_p95_pct"] == r["end_err_pct"] == 100.0
