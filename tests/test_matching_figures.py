"""Matching on the procedural figures: a ground-truth skeleton in one pose against a skeleton
extracted from a noisy cloud of another pose; every limb must map onto the same limb."""
import numpy as np
import pytest

from sim.figures import make_figure, sample_cloud
from skeleton.extract import extract_skeleton
from skeleton.matching import match_skeletons

ENDS = ["head_end", "l_hand_end", "r_hand_end", "l_foot_end", "r_foot_end"]


@pytest.mark.parametrize("pose_a, pose_b", [("rest", "walk"), ("tpose", "wave"), ("walk", "crouch"),
                                            ("wave", "rest")])
def test_limbs_map_onto_the_same_limbs(pose_a, pose_b):
    a = make_figure("humanoid", pose_a, resolution_mm=3)
    b = make_figure("humanoid", pose_b, resolution_mm=3)
    pts, _ = sample_cloud(b, 20000, noise_mm=0.5, seed=3)
    extracted = extract_skeleton(pts)
    m = match_skeletons(a.joints, np.array(a.bones), extracted.nodes, extracted.edges)
    pairs = dict(m.node_pairs())
    ends_b = np.flatnonzero(extracted.degrees() == 1)
    for name in ENDS:
        i = a.joint_names.index(name)
        assert i in pairs, f"{name} unmatched"
        truth = b.joints[b.joint_names.index(name)]
        nearest = ends_b[np.argmin(np.linalg.norm(extracted.nodes[ends_b] - truth, axis=1))]
        assert pairs[i] == nearest, f"{pose_a}->{pose_b}: {name} mapped to the wrong limb"
