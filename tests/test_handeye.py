"""Hand-eye calibration: encoder poses corrected by what marker-posed views show."""
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reconstruction.handeye import HandEyeError, calibrate_hand_eye
from reconstruction.merge import _hand_eye_corrected
from reconstruction.view_pose import ViewPose
from rig.config import RigDescription
from rig.head import HeadGeometry

HEAD = HeadGeometry.default()


def rigid(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


# The turntable's zero 1.5° off the field's x axis with the centre 2 mm off, and the camera
# mounted 0.5° and 2 mm away from its nominal place.
Z = rigid([0.0, 0.0, np.radians(1.5)], [2.0, -1.0, 0.5])
X = rigid(np.radians([0.4, -0.3, 0.2]), [1.0, 0.5, -2.0])
VIEWS = [(tt, el) for el in (15.0, 45.0) for tt in range(0, 360, 60)]


def test_recovers_both_corrections_from_noisy_marker_poses():
    rng = np.random.default_rng(0)
    enc = [HEAD.world_from_camera(tt, el) for tt, el in VIEWS]
    # Marker poses as good as the field gives them: 0.002° and 0.02 mm.
    mk = [Z @ E @ X @ rigid(rng.normal(0, np.radians(0.002), 3), rng.normal(0, 0.02, 3)) for E in enc]
    he = calibrate_hand_eye(enc, mk)
    assert he.rms_rotation_deg < 0.01 and he.rms_translation_mm < 0.05
    # A view the field did not see: corrected to within 0.05 mm of the truth, where the nominal
    # encoder pose is millimetres off.
    T = HEAD.world_from_camera(123.0, 30.0)
    truth = Z @ T @ X
    assert np.linalg.norm(he.apply(T)[:3, 3] - truth[:3, 3]) < 0.05
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) > 5.0


def test_degenerate_view_sets_are_refused():
    enc = [HEAD.world_from_camera(tt, 30.0) for tt in (0, 60, 120, 180)]  # one rotation axis only
    with pytest.raises(HandEyeError, match="two axes"):
        calibrate_hand_eye(enc, [Z @ E @ X for E in enc])
    with pytest.raises(HandEyeError, match="at least 3"):
        calibrate_hand_eye(enc[:2], [Z @ E @ X for E in enc[:2]])


def test_a_session_merge_corrects_the_views_the_field_did_not_see():
    desc = RigDescription()
    done = [{"index": k, "positions_deg": {"turntable": tt, "elevation": el}} for k, (tt, el) in enumerate(VIEWS)]
    enc = [HEAD.world_from_camera(tt, el) for tt, el in VIEWS]
    poses = [ViewPose(Z @ E @ X, "markers") for E in enc[:-2]] + [ViewPose(E, "encoders") for E in enc[-2:]]
    session = SimpleNamespace(doc={"rig": desc.model_dump(mode="json")})
    out, record = _hand_eye_corrected(session, done, poses)
    assert record["used"] and record["n_views"] == len(VIEWS) - 2
    for k in (-2, -1):
        assert out[k].source == "encoders" and "hand-eye corrected" in out[k].note
        assert np.abs(out[k].world_from_camera - Z @ enc[k] @ X).max() < 1e-6
    assert all(out[k] is poses[k] for k in range(len(VIEWS) - 2))
