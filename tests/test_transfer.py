"""Animation transfer (section 6.2) and segment mapping (Algorithm 6) against ground truth:
two procedural humanoids of different proportions posed with the same joint angles."""
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.figures import make_figure
from skeleton.animation import Y_UP_TO_Z_UP, Animation
from skeleton.bvh import BvhError, read_bvh, write_bvh
from skeleton.segments import map_segments, subdivide
from skeleton.transfer import transfer_animation

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh"
POSES = ["rest", "walk", "wave", "crouch"]
OTHER = {"arm_length": 1.15, "leg_length": 0.9, "girth": 1.1}


def animation_of(figures, dt=0.5):
    f0 = figures[0]
    quats = np.stack([Rotation.from_matrix(f.global_rotations).as_quat() for f in figures])
    return Animation(f0.joint_names, f0.parents, f0.rest_joints, quats,
                     np.stack([f.joints[f.root] for f in figures]), np.arange(len(figures)) * dt)


@pytest.fixture(scope="module")
def pair():
    a = [make_figure("humanoid", p, resolution_mm=5) for p in POSES]
    b = [make_figure("humanoid", p, proportions=OTHER, resolution_mm=5) for p in POSES]
    return a, b


def test_map_segments_follows_the_thresholds_of_the_mapping_nodes():
    src = np.array([0.0, 0.5, 1.0])
    dst = np.array([0.0, 0.2, 0.4, 0.6, 1.0])
    assert map_segments(src, dst).tolist() == [0, 0, 1, 1]
    assert subdivide(np.array([0.0, 1.0]), np.array([0.0, 0.3, 0.31, 1.0]), 0.02).tolist() == [0.0, 0.3, 0.31, 1.0]
    assert subdivide(np.array([0.0, 0.3, 1.0]), np.array([0.0, 0.31, 1.0]), 0.02).tolist() == [0.0, 0.3, 1.0]


def test_transfer_between_proportions_matches_ground_truth(pair):
    a, b = pair
    res = transfer_animation(animation_of(a), b[0].rest_joints, np.array(b[0].bones))
    J, H = len(b[0].joint_names), b[0].height_mm
    ends = [i for i, n in enumerate(b[0].joint_names) if n.endswith("_end")]
    for f, truth in enumerate(b):
        errs = []
        for v in range(J):
            u = b[0].parents[v]
            if u >= 0 and res.parents[v] == u:
                errs.append(Rotation.from_matrix(res.rotations[f, v].T @ truth.global_rotations[u]).magnitude())
        assert np.degrees(np.mean(errs)) < 3.0, POSES[f]
        end_err = np.linalg.norm(res.positions[f, ends] - truth.joints[ends], axis=1)
        assert end_err.max() < 0.03 * H, (POSES[f], end_err.round(1))


def test_a_real_bvh_drives_the_matching_limbs_of_a_scanned_skeleton():
    fig = make_figure("humanoid", "rest", resolution_mm=5)
    anim = Animation.from_bvh(read_bvh(DATA / "131_01.bvh"))
    res = transfer_animation(anim, fig.rest_joints, np.array(fig.bones))
    driver = {n: anim.names[res.source_joint[i]] for i, n in enumerate(fig.joint_names)
              if res.source_joint[i] >= 0}
    assert driver["l_elbow"] == "LeftShoulder" and driver["r_elbow"] == "RightShoulder"
    assert driver["l_knee"] == "LeftHip" and driver["r_ankle"] == "RightKnee"
    assert res.positions.shape == (anim.n_frames, len(res.rest), 3)
    # Bone lengths are the target's own in every frame.
    v = np.arange(len(res.rest))[res.parents >= 0]
    rest_len = np.linalg.norm(res.rest[v] - res.rest[res.parents[v]], axis=1)
    anim_len = np.linalg.norm(res.positions[:, v] - res.positions[:, res.parents[v]], axis=2)
    assert np.allclose(anim_len, rest_len, atol=1e-6)


def test_bvh_round_trip_and_exported_motion_reproduces_the_transfer(tmp_path, pair):
    m = read_bvh(DATA / "131_03.bvh")
    write_bvh(m, tmp_path / "copy.bvh")
    again = read_bvh(tmp_path / "copy.bvh")
    assert again.names == m.names and np.allclose(again.frames, m.frames, atol=1e-5)

    a, b = pair
    res = transfer_animation(animation_of(a), b[0].rest_joints, np.array(b[0].bones))
    res.save_bvh(tmp_path / "out.bvh")
    P, _ = read_bvh(tmp_path / "out.bvh").global_transforms()
    P = P @ Y_UP_TO_Z_UP.T
    for f in range(len(a)):
        d = np.min(np.linalg.norm(res.positions[f][:, None] - P[f][None], axis=2), axis=1)
        assert d.max() < 1e-3


@pytest.mark.parametrize("text, where", [
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n}\nMOTION\nFrames: 0\nFrame Time: 0.1\n", ":4:"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 2 Xrotation\n}\n", ":5:"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n1\n", "2 frames announced"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\nnan\n", "NaN"),
])
def test_malformed_bvh_names_the_problem(tmp_path, text, where):
    p = tmp_path / "bad.bvh"
    p.write_text(text)
    with pytest.raises(BvhError, match=where):
        read_bvh(p)


def test_a_target_with_a_zero_length_bone_is_refused_naming_it(pair):
    """Such a bone has no direction: without the check every rotation became NaN, silently."""
    from skeleton.errors import SkeletonError
    a, b = pair
    nodes, bones = b[0].rest_joints, np.array(b[0].bones)
    parent, child = bones[5]
    nodes = np.vstack([nodes, nodes[parent]])
    bones = np.vstack([np.delete(bones, 5, 0), [[parent, len(nodes) - 1], [len(nodes) - 1, child]]])
    with pytest.raises(SkeletonError, match=rf"nodes {parent}–{len(nodes) - 1}\) has length 0 mm"):
        transfer_animation(animation_of(a), nodes, bones)
    with pytest.raises(SkeletonError, match="node 3 is not finite"):
        transfer_animation(animation_of(a), np.where(np.arange(len(nodes))[:, None] == 3, np.nan, nodes), bones)
