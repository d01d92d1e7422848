"""The coded circle marker field: its description, print and files (rig.markers), and the
camera pose found from it in simulated frames (reconstruction.markers) against the
simulator's true pose."""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest

from reconstruction.markers import MarkerError, _projected_bias, detect_markers, estimate_pose
from rig.config import RigDescription
from rig.errors import ConfigError
from rig.markers import (MarkerField, MarkerFieldError, make_field, necklace_codebook, standard_field,
                         write_field_svg)
from sim.devices import SimWorld
from sim.render import render

SCALE = 0.5                                   # half the camera's resolution: fast, still legible
VIEWS = [(10.0, 25.0), (100.0, 45.0), (215.0, 65.0), (300.0, 35.0)]


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    d = A[:3, :3] @ B[:3, :3].T
    return math.degrees(math.acos(np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0)))


@pytest.fixture(scope="module")
def world() -> SimWorld:
    desc = RigDescription.from_toml(
        f'[sim]\nfigure = "humanoid"\nprint_markers = true\nseed = 3\n[head]\nresolution_scale = {SCALE}\n')
    return SimWorld.from_description(desc)


def white_frame(world: SimWorld, tt: float, el: float) -> tuple[np.ndarray, np.ndarray]:
    """The frame under full white at (tt, el) and the true world_from_camera."""
    view = world.view(tt, el)
    w, h = world.head.projector.size
    return render(view, np.full((h, w), 255, np.uint8), world.settings, world.rng), view.world_from_camera


@pytest.fixture(scope="module")
def frames(world: SimWorld) -> list[tuple[np.ndarray, np.ndarray]]:
    return [white_frame(world, tt, el) for tt, el in VIEWS]


# -- the field ------------------------------------------------------------------------------


def test_standard_field_codes_are_distinct_under_rotation_and_fill_the_annulus():
    f = standard_field()
    assert len(f) >= 100
    assert f.min_cyclic_distance() >= 3
    r = np.hypot(*f.centres_mm.T)
    assert r.min() - f.ring_outer_mm >= f.free_radius_mm
    assert r.max() + f.ring_outer_mm <= f.table_radius_mm == 200.0   # the simulator's table
    # Every rotation of every code looks up its own marker, nothing else does.
    lut = f.code_lookup
    for i in (0, 57, len(f) - 1):
        c = int(f.codes[i])
        rots = [((c << k) | (c >> (f.bits - k))) & 0xFFFF for k in range(f.bits)]
        assert set(lut[rots]) == {i}
    assert (lut >= 0).sum() == f.bits * len(f)


def test_codebook_has_its_distance():
    book = np.array(necklace_codebook(12, 3))
    field = MarkerField(np.array([[120.0, 0.0], [-120.0, 0.0], [0.0, 120.0], [0.0, -120.0],
                                  [150.0, 60.0]])[: min(5, len(book))], book[:5], bits=12)
    assert field.min_cyclic_distance() >= 3


def test_centres_are_their_float16_coordinates_and_json_round_trips(tmp_path):
    f = standard_field()
    f16 = f.coordinates_f16()
    assert np.array_equal(f16.view(np.float16).astype(np.float64), f.centres_mm)
    path = f.save(tmp_path / "field.json")
    g = MarkerField.load(path)
    assert np.array_equal(g.centres_mm, f.centres_mm) and np.array_equal(g.codes, f.codes)
    assert (g.bits, g.dot_radius_mm, g.ring_outer_mm) == (f.bits, f.dot_radius_mm, f.ring_outer_mm)
    data = f.to_json()
    assert data["markers"][3]["xy_f16"] == [f"{v:04x}" for v in f16[3]]


def test_a_tampered_field_file_names_the_marker(tmp_path):
    data = standard_field().to_json()
    data["markers"][7]["xy"][0] += 0.01
    with pytest.raises(MarkerFieldError, match="marker 7: xy_f16"):
        MarkerField.from_json(data, "f.json")
    data = standard_field().to_json()
    data["markers"][9]["code"] = data["markers"][2]["code"]
    with pytest.raises(MarkerFieldError, match="up to rotation"):
        MarkerField.from_json(data)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(MarkerFieldError, match="not valid JSON"):
        MarkerField.load(tmp_path / "bad.json")


def test_invalid_geometry_is_refused():
    f = standard_field()
    with pytest.raises(MarkerFieldError, match="overlap"):
        MarkerField(np.array([[120.0, 0.0], [130.0, 0.0], [0.0, 120.0], [0.0, -120.0]]), f.codes[:4])
    with pytest.raises(MarkerFieldError, match="free zone"):
        MarkerField(np.array([[50.0, 0.0], [-120.0, 0.0], [0.0, 120.0], [0.0, -120.0]]), f.codes[:4])
    with pytest.raises(MarkerFieldError, match="float16"):
        MarkerField(np.array([[120.01, 0.0], [-120.0, 0.0], [0.0, 120.0], [0.0, -120.0]]), f.codes[:4])
    with pytest.raises(MarkerFieldError, match="own rotations"):
        MarkerField(np.array([[120.0, 0.0], [-120.0, 0.0], [0.0, 120.0], [0.0, -120.0]]),
                    np.array([0x0101, 7, 11, 13]))
    with pytest.raises(MarkerFieldError, match="only"):
        make_field(pitch_mm=22.0)


def test_albedo_is_the_printed_pattern():
    f = standard_field()
    c = f.centres_mm
    assert np.all(f.albedo(c[:, 0], c[:, 1]) < 0.1)                          # dots
    gap = 0.5 * (f.dot_radius_mm + f.ring_inner_mm)
    assert np.all(f.albedo(c[:, 0] + gap, c[:, 1]) > 0.7)                    # white gap
    k = np.arange(f.bits)
    mid = 0.5 * (f.ring_inner_mm + f.ring_outer_mm)
    a = (k + 0.5) * 2.0 * np.pi / f.bits
    x = c[:, None, 0] + mid * np.cos(a)[None]
    y = c[:, None, 1] + mid * np.sin(a)[None]
    bits = (f.codes[:, None] >> k[None]) & 1
    assert np.array_equal(f.albedo(x, y) < 0.5, bits == 1)
    assert f.albedo(np.array([0.0, 195.0]), np.array([0.0, 195.0])).min() > 0.7   # free centre, outside


def test_svg_is_at_true_scale_and_holds_every_marker(tmp_path):
    f = standard_field()
    path = write_field_svg(tmp_path / "field.svg")
    root = ET.parse(path).getroot()
    ns = "{http://www.w3.org/2000/svg}"
    size = 2 * f.table_radius_mm + 2
    assert root.get("width") == f"{size:g}mm" and root.get("height") == f"{size:g}mm"
    assert [float(v) for v in root.get("viewBox").split()] == [-size / 2, -size / 2, size, size]
    paths = {p.get("id"): p for p in root.iter(f"{ns}path") if p.get("id")}
    assert len(paths) == len(f)
    p = paths["m42"]
    assert int(p.get("data-code")) == int(f.codes[42])
    first = p.get("d").split()
    # The dot's outline starts at (cx + r, cy) in mm: 1 user unit = 1 mm.
    assert float(first[1]) == pytest.approx(f.centres_mm[42, 0] + f.dot_radius_mm, abs=1e-3)
    assert float(first[2]) == pytest.approx(f.centres_mm[42, 1], abs=1e-3)
    # One black path per run of ones in the code, plus the dot.
    runs = sum(1 for k in range(f.bits) if (f.codes[42] >> k) & 1 and not (f.codes[42] >> ((k - 1) % f.bits)) & 1)
    assert p.get("d").count("M ") == 1 + runs


def test_rig_description_carries_the_field(tmp_path):
    assert RigDescription().markers.field() is standard_field()
    custom = make_field(pitch_mm=30.0)
    path = custom.save(tmp_path / "f.json")
    desc = RigDescription.from_toml(f'[markers]\nfile = "{path}"\n')
    assert len(desc.markers.field()) == len(custom) != len(standard_field())
    with pytest.raises(ConfigError, match="absent.json"):
        RigDescription.from_toml(f'[markers]\nfile = "{tmp_path / "absent.json"}"\n').markers.field()


# -- detection and pose ------------------------------------------------------------------


def test_projected_centre_bias_matches_the_conic_centre():
    """Closed form: the image of the circle is the conic H^-T Q H^-1 (H = K [r1 r2 t]); its
    centre minus the image of the circle's centre is the bias the pose corrects; and it is
    the centre of the projected outline."""
    cam = RigDescription().head.geometry().camera
    rvec = np.array([2.2, 0.3, -0.2])
    tvec = np.array([10.0, 40.0, 520.0])
    R, _ = cv2.Rodrigues(rvec)
    centres = np.array([[150.0, 20.0, 0.0], [-120.0, 90.0, 0.0], [30.0, -170.0, 0.0]])
    r = 4.0
    got = _projected_bias(centres, rvec, tvec, cam, r)
    H = cam.K @ np.column_stack([R[:, 0], R[:, 1], tvec])
    Hi = np.linalg.inv(H)
    for c, g in zip(centres, got):
        Q = np.array([[1, 0, -c[0]], [0, 1, -c[1]], [-c[0], -c[1], c[0] ** 2 + c[1] ** 2 - r * r]])
        C = Hi.T @ Q @ Hi
        centre = np.linalg.solve(C[:2, :2], -C[:2, 2])
        p = H @ np.array([c[0], c[1], 1.0])
        assert np.allclose(g, centre - p[:2] / p[2], atol=1e-9)
        assert np.linalg.norm(g) > 0.01            # big enough to matter at 0.05 px
        t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
        rim = c + r * np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])
        px, _ = cv2.projectPoints(rim, rvec, tvec, cam.K, np.zeros(5))
        (ex, ey), _, _ = cv2.fitEllipse(px.reshape(-1, 2).astype(np.float32))
        assert np.allclose([ex, ey], centre, atol=2e-3)   # fitEllipse works in float32


def test_pose_matches_the_simulator_within_tolerance(world, frames):
    cam = world.head.camera
    field = standard_field()
    rot, trans = [], []
    for (img, truth), (tt, el) in zip(frames, VIEWS):
        pose = estimate_pose(img, cam, field)
        assert pose.n_markers >= 25, (tt, el)
        assert pose.rms_px < 0.2
        rot.append(rotation_error_deg(pose.world_from_camera, truth))
        trans.append(float(np.linalg.norm(pose.world_from_camera[:3, 3] - truth[:3, 3])))
        # The reported uncertainty is the right size: errors within 4 sigma, sigma not tiny.
        sd = float(np.linalg.norm(pose.translation_std_mm))
        assert trans[-1] < 4.0 * sd and sd < 0.5, (tt, el, trans[-1], sd)
        assert rot[-1] < 4.0 * float(np.linalg.norm(pose.rotation_std_deg)) + 1e-3
        # Every accepted identity is the marker really there.
        C = np.linalg.inv(truth)
        rv, _ = cv2.Rodrigues(C[:3, :3])
        proj, _ = cv2.projectPoints(field.points_world()[pose.ids], rv, C[:3, 3], cam.K, np.zeros(5))
        assert np.max(np.hypot(*(proj.reshape(-1, 2) - pose.centres_px).T)) < 0.5
    # Half resolution: ~0.1 px per centre; the full-resolution figures are in
    # bench/bench_markers.py (0.05° and 0.1 mm).
    assert max(rot) < 0.04 and max(trans) < 0.35, (rot, trans)
    assert np.median(trans) < 0.15


def test_edges_refine_the_pose_of_the_dot_centres(world, frames):
    cam = world.head.camera
    dots, rims = [], []
    for img, truth in frames:
        dots.append(np.linalg.norm(estimate_pose(img, cam, edges=False).world_from_camera[:3, 3] - truth[:3, 3]))
        rims.append(np.linalg.norm(estimate_pose(img, cam).world_from_camera[:3, 3] - truth[:3, 3]))
    assert sum(rims) < 0.8 * sum(dots), (rims, dots)


def test_wrong_identities_are_rejected_by_the_pose(world, frames):
    img, truth = frames[1]
    cam = world.head.camera
    f = standard_field()
    seen = estimate_pose(img, cam, f).ids
    # A field whose description swaps the codes of six visible markers: those six are read
    # under the other marker's identity, which no pose of the rest explains.
    swapped = seen[:6]
    codes = f.codes.copy()
    codes[swapped] = codes[np.roll(swapped, 1)]
    wrong = MarkerField(f.centres_mm, codes, f.bits, f.dot_radius_mm, f.ring_inner_mm, f.ring_outer_mm,
                        f.table_radius_mm, f.free_radius_mm)
    det = detect_markers(img, cam, wrong)
    assert np.isin(swapped, det.ids).sum() >= 5          # read, under the wrong identity
    pose = estimate_pose(img, cam, wrong)
    assert not np.isin(swapped, pose.ids).any()
    assert np.isin(swapped, pose.rejected_ids).sum() >= 5
    assert rotation_error_deg(pose.world_from_camera, truth) < 0.05
    assert np.linalg.norm(pose.world_from_camera[:3, 3] - truth[:3, 3]) < 0.5


def test_too_few_markers_raise_a_clear_error(world, frames):
    cam = world.head.camera
    with pytest.raises(MarkerError, match="only 0 markers identified"):
        estimate_pose(np.zeros((cam.height, cam.width), np.uint8), cam)
    img, _ = frames[0]
    with pytest.raises(MarkerError, match="need at least 500"):
        estimate_pose(img, cam, min_markers=500)
    with pytest.raises(MarkerError, match="does not match the camera"):
        estimate_pose(img[:-2], cam)
    # A table with nothing printed on it.
    plain = SimWorld.from_description(RigDescription.from_toml(f"[head]\nresolution_scale = {SCALE}\n"))
    blank, _ = white_frame(plain, *VIEWS[0])
    with pytest.raises(MarkerError, match="markers identified"):
        estimate_pose(blank, plain.head.camera)


def test_pose_from_a_capture_stack_uses_white_minus_black(world, frames):
    from reconstruction.markers import pose_from_stack
    from reconstruction.patterns import PatternSet
    from reconstruction.stack import CaptureStack

    img, truth = frames[2]
    w, h = world.head.projector.size
    patterns = PatternSet(width=w, height=h)
    layout = patterns.layout()
    stack_frames = np.zeros((layout.n_frames, *img.shape), np.uint8)
    # Ambient light on everything: the black frame sees it too, and it cancels.
    stack_frames[:] = 40
    stack_frames[layout.white] = np.clip(img.astype(int) + 40, 0, 255)
    pose = pose_from_stack(CaptureStack(stack_frames, patterns), world.head.camera)
    assert np.linalg.norm(pose.world_from_camera[:3, 3] - truth[:3, 3]) < 0.35
    with pytest.raises(MarkerError, match="no white frame"):
        pose_from_stack(CaptureStack(stack_frames[:1], patterns), world.head.camera)


def test_pose_through_a_distorting_lens():
    """Lens distortion enters the identity check, the centre bias and the edge pairing."""
    import dataclasses

    from rig.head import PinholeModel
    from sim.render import RenderSettings, cast_view
    from sim.scene import Scene

    head = RigDescription().head.geometry().scaled(SCALE)
    c = head.camera
    cam = PinholeModel(c.width, c.height, c.fx, c.fy, c.cx, c.cy, (-0.12, 0.06, 0.0005, -0.0003, 0.0))
    head = dataclasses.replace(head, camera=cam)
    field = standard_field()
    scene = Scene.from_arrays(np.zeros((0, 3)), np.zeros((0, 3), np.int32), table_texture=field.albedo)
    view = cast_view(scene, head, 140.0, 40.0)
    w, h = head.projector.size
    img = render(view, np.full((h, w), 255, np.uint8), RenderSettings(), np.random.default_rng(2))
    pose = estimate_pose(img, cam, field)
    truth = view.world_from_camera
    assert rotation_error_deg(pose.world_from_camera, truth) < 0.04
    assert np.linalg.norm(pose.world_from_camera[:3, 3] - truth[:3, 3]) < 0.35
    # Ignoring the distortion is visibly worse: the model matters.
    flat = estimate_pose(img, dataclasses.replace(cam, dist=(0.0,) * 5), field, ransac_px=50.0)
    assert np.linalg.norm(flat.world_from_camera[:3, 3] - truth[:3, 3]) > 3 * np.linalg.norm(
        pose.world_from_camera[:3, 3] - truth[:3, 3])
