"""Head geometry: the arm's sphere, the turntable's rotation and OpenCV camera frames."""
import numpy as np
import pytest

from rig.head import HeadGeometry


@pytest.fixture
def head():
    return HeadGeometry.default()


@pytest.mark.parametrize("tt, el", [(0, 0), (0, 30), (90, 45), (-170, 80)])
def test_camera_sits_on_the_sphere_and_looks_at_its_centre(head, tt, el):
    T = head.world_from_camera(tt, el)
    centre = np.array([0, 0, head.centre_height_mm])
    eye, forward = T[:3, 3], T[:3, 2]
    assert np.linalg.norm(eye - centre) == pytest.approx(head.radius_mm)
    assert np.allclose(forward, (centre - eye) / head.radius_mm)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(T[:3, :3]) == pytest.approx(1)
    # Elevation is the angle above the table plane; image "down" points downward in the world.
    assert np.degrees(np.arcsin((eye[2] - centre[2]) / head.radius_mm)) == pytest.approx(el)
    assert T[2, 1] <= 1e-12


def test_turning_the_table_moves_the_head_the_other_way_in_the_table_frame(head):
    eye = head.world_from_camera(90, 0)[:3, 3]
    # At 0° the head is on +x; the table turned +90° puts the head at azimuth -90° (on -y).
    assert np.allclose(eye, [0, -head.radius_mm, head.centre_height_mm])


def test_projector_is_mounted_at_the_baseline_and_aims_at_the_centre(head):
    Tc, Tp = head.world_from_camera(30, 20), head.world_from_projector(30, 20)
    assert np.linalg.norm(Tp[:3, 3] - Tc[:3, 3]) == pytest.approx(150.0)
    centre = np.array([0, 0, head.centre_height_mm])
    d = centre - Tp[:3, 3]
    assert np.allclose(Tp[:3, 2], d / np.linalg.norm(d))


def test_scaling_keeps_the_field_of_view(head):
    s = head.scaled(0.25)
    assert s.camera.size == (480, 270)
    # The same ray leaves the image corner at both scales.
    for m0, m1 in ((head.camera, s.camera), (head.projector, s.projector)):
        r0 = np.linalg.solve(m0.K, [-0.5, -0.5, 1.0])
        r1 = np.linalg.solve(m1.K, [-0.5, -0.5, 1.0])
        assert np.allclose(r0, r1)
