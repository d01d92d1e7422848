"""Self-penetration: an arm swung through the torso is detected and eased out."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.figures import make_figure
from skeleton.penetration import resolve_penetrations
from skeleton.skinning import bone_weights


@pytest.fixture(scope="module")
def figure():
    fig = make_figure("humanoid", "rest", resolution_mm=4)
    bones = np.flatnonzero(fig.parents >= 0)
    idx, w = bone_weights(fig.vertices, fig.rest_joints[fig.parents[bones]], fig.rest_joints[bones])
    return fig, bones[idx], w


def swing(fig, degrees):
    names = fig.joint_names
    rot = np.broadcast_to(np.eye(3), (2, len(names), 3, 3)).copy()
    R = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
    for n in ("l_elbow", "l_wrist", "l_hand_end"):
        rot[1, names.index(n)] = R
    return rot


def test_an_arm_through_the_torso_is_found_and_eased_out(figure):
    fig, b4, w = figure
    rot = swing(fig, 150)
    roots = np.repeat(fig.rest_joints[[fig.root]], 2, 0)
    out, report = resolve_penetrations(fig.vertices, fig.faces, b4, w, fig.rest_joints, fig.parents, rot, roots)
    assert report.before[0] == 0 and report.before[1] > 10
    assert report.after[1] < report.before[1]
    assert report.summary()["frames_with_penetration_after"] == 0
    upper_arm = fig.joint_names.index("l_elbow")
    assert upper_arm in report.eased[1]
    # The easing only took back part of the swing, toward the parent's rotation.
    angle = np.degrees(Rotation.from_matrix(out[1, upper_arm]).magnitude())
    assert 0 < angle < 150


def test_a_harmless_pose_is_left_alone(figure):
    fig, b4, w = figure
    rot = swing(fig, -40)  # outward, away from the body
    roots = np.repeat(fig.rest_joints[[fig.root]], 2, 0)
    out, report = resolve_penetrations(fig.vertices, fig.faces, b4, w, fig.rest_joints, fig.parents, rot, roots)
    assert report.before.sum() == 0 and np.allclose(out, rot)
