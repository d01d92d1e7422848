"""Skinning-weight transfer by Skeleton Texture Mapping against the ground truth of two
procedural humanoids of different proportions."""
import cv2
import numpy as np
import open3d as o3d
import pytest

from sim.figures import make_figure
from skeleton.animation import Animation
from skeleton.skinning import bone_weights
from skeleton.stm import parameterise, transfer_skin_weights, visible_from_skeleton

OTHER = {"arm_length": 1.15, "leg_length": 0.9, "girth": 1.1}


def rest_animation(fig):
    J = len(fig.joint_names)
    return Animation(fig.joint_names, fig.parents, fig.rest_joints, np.tile([0, 0, 0, 1.0], (1, J, 1)),
                     fig.rest_joints[[fig.root]], np.zeros(1))


def as_joint_weights(tree_parents, n_joints, bones, weights, n_vertices):
    """Target-bone weights as weights of the figure's joints: a bone is the joint at its
    root-side end; bones inserted by subdivision belong to the original joint above them."""
    def carrier(v):
        u = tree_parents[v]
        while u >= n_joints:
            u = tree_parents[u]
        return u
    car = np.array([carrier(v) if tree_parents[v] >= 0 else 0 for v in range(len(tree_parents))])
    dense = np.zeros((n_vertices, n_joints))
    for c in range(bones.shape[1]):
        np.add.at(dense, (np.arange(n_vertices), car[bones[:, c]]), weights[:, c])
    return dense


@pytest.fixture(scope="module")
def pair():
    return (make_figure("humanoid", "rest", resolution_mm=3),
            make_figure("humanoid", "rest", proportions=OTHER, resolution_mm=3))


def test_weights_transfer_between_proportions_within_0_1(pair, tmp_path):
    a, b = pair
    wt = transfer_skin_weights(a.vertices, a.faces, a.weights.astype(float), rest_animation(a),
                               b.vertices, b.faces, b.rest_joints, np.array(b.bones), target_root=b.root)
    J, V = len(b.joint_names), len(b.vertices)
    res = wt.transfer
    got = as_joint_weights(res.parents, J, wt.bones, wt.weights, V)
    assert np.allclose(got.sum(1), 1.0)
    error = 0.5 * np.abs(got - b.weights).sum(1)   # per vertex, in [0, 1]
    assert error.mean() < 0.1
    assert wt.reliable.mean() > 0.99
    # The texture does what nearest-bone weights cannot: it carries the source's blending.
    bones = np.flatnonzero(res.parents >= 0)
    idx, w = bone_weights(b.vertices, res.rest[res.parents[bones]], res.rest[bones])
    naive = 0.5 * np.abs(as_joint_weights(res.parents, J, bones[idx], w, V) - b.weights).sum(1)
    assert error.mean() < 0.5 * naive.mean()
    # The textures are written as images a person can look at.
    wt.texture.save_png(tmp_path / "stm_i.png", tmp_path / "stm_w.png")
    img = cv2.imread(str(tmp_path / "stm_w.png"), cv2.IMREAD_UNCHANGED)
    assert img.ndim == 3 and img.shape[2] == 4 and img.max() > 200


def test_points_the_skeleton_cannot_see_are_unreliable():
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=10.0, resolution=40)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    heads, tails = np.array([[20.0, -5.0, 0.0]]), np.array([[20.0, 5.0, 0.0]])
    _, _, _, closest = parameterise(v, heads, tails)
    ok = visible_from_skeleton(v, closest, v, f)
    assert ok[v[:, 0] > 9.0].all()          # the side facing the bone
    assert not ok[v[:, 0] < -1.0].any()     # the far side is behind the near one


def test_theta_goes_around_the_bone():
    heads, tails = np.array([[0.0, 0.0, 0.0]]), np.array([[10.0, 0.0, 0.0]])
    pts = np.array([[5.0, 0.0, 3.0], [5.0, 3.0, 0.0], [5.0, 0.0, -3.0], [5.0, -3.0, 0.0]])
    seg, t, theta, closest = parameterise(pts, heads, tails)
    assert np.allclose(t, 0.5) and np.allclose(closest, [[5, 0, 0]] * 4)
    assert np.allclose(np.diff(np.unwrap(theta)) % (2 * np.pi), np.pi / 2) or \
        np.allclose(np.diff(np.unwrap(theta)) % (2 * np.pi), 3 * np.pi / 2)
