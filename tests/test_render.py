"""The ray-cast renderer against closed-form geometry and the documented photometric model."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import open3d as o3d
import pytest

from rig.head import HeadGeometry, PinholeModel
from sim.render import OBJECT, TABLE, RenderSettings, cast_view, render, working_distance_mm
from sim.scene import Scene, TableTexture

HEAD = HeadGeometry.default().scaled(0.25)       # camera 480×270, projector 320×200
CENTRE = np.array([0.0, 0.0, HEAD.centre_height_mm])  # where the head looks
QUIET = RenderSettings(noise=False, bit_depth=16)


def quad(centre, normal, half_mm=400.0):
    """Two triangles spanning a square of side 2·half_mm in the plane (centre, normal)."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(n, [0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = np.asarray(centre, float)
    v = np.array([c - half_mm * a - half_mm * b, c + half_mm * a - half_mm * b,
                  c + half_mm * a + half_mm * b, c - half_mm * a + half_mm * b])
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def pixel_rays(camera: PinholeModel) -> np.ndarray:
    """(H, W, 3) camera-frame rays with z = 1 of an undistorted camera, closed form."""
    ys, xs = np.mgrid[0:camera.height, 0:camera.width].astype(float)
    return np.stack([(xs - camera.cx) / camera.fx, (ys - camera.cy) / camera.fy, np.ones_like(xs)], -1)


def plane_hits_camera(head, tt, el, centre_w, normal_w):
    """Analytic camera-frame intersections (H, W, 3) of every pixel ray with a world plane."""
    cam_from_world = np.linalg.inv(head.world_from_camera(tt, el))
    n_c = cam_from_world[:3, :3] @ normal_w
    p_c = cam_from_world[:3, :3] @ centre_w + cam_from_world[:3, 3]
    rays = pixel_rays(head.camera)
    s = (n_c @ p_c) / (rays @ n_c)
    return rays * s[..., None], n_c, p_c


def project_pinhole(model: PinholeModel, X: np.ndarray) -> np.ndarray:
    return np.stack([model.fx * X[..., 0] / X[..., 2] + model.cx, model.fy * X[..., 1] / X[..., 2] + model.cy], -1)


def test_plane_ground_truth_proj_uv_is_the_plane_homography():
    tt, el = 30.0, 20.0
    cam_centre = HEAD.world_from_camera(tt, el)[:3, 3]
    normal = (cam_centre - CENTRE) / np.linalg.norm(cam_centre - CENTRE) + np.array([0.2, -0.3, 0.1])
    normal /= np.linalg.norm(normal)
    v, f = quad(CENTRE, normal)
    view = cast_view(Scene.from_arrays(v, f, table_radius_mm=None), HEAD, tt, el)

    # H = K_p (R + t nᵀ / d) K_c⁻¹ for the plane nᵀX = d in the camera frame.
    _, n_c, p_c = plane_hits_camera(HEAD, tt, el, CENTRE, normal)
    R, t = HEAD.proj_from_cam[:3, :3], HEAD.proj_from_cam[:3, 3]
    H = HEAD.projector.K @ (R + np.outer(t, n_c) / (n_c @ p_c)) @ np.linalg.inv(HEAD.camera.K)
    ys, xs = np.mgrid[0:HEAD.camera.height, 0:HEAD.camera.width].astype(float)
    q = np.stack([xs, ys, np.ones_like(xs)], -1) @ H.T
    uv = q[..., :2] / q[..., 2:]

    assert view.hit.all()
    inside = (uv[..., 0] > 0) & (uv[..., 0] < HEAD.projector.width - 1) \
        & (uv[..., 1] > 0) & (uv[..., 1] < HEAD.projector.height - 1)
    assert inside.sum() > 0.3 * inside.size
    assert np.array_equal(view.mask[inside], np.ones(inside.sum(), bool))
    err = np.abs(view.proj_uv[view.mask] - uv[view.mask])
    assert err.max() < 2e-3, err.max()           # float32 ray casting at ~500 mm
    outside = (uv[..., 0] < -1) | (uv[..., 0] > HEAD.projector.width) | (uv[..., 1] < -1)
    assert not view.mask[outside].any()


def icosphere(radius, centre, subdivisions):
    m = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(subdivisions)
    v = np.asarray(m.vertices)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    return radius * v + centre, np.asarray(m.triangles, np.int32)


def test_sphere_depth_matches_the_analytic_ray_sphere_intersection():
    head = HeadGeometry.default(radius_mm=200.0).scaled(0.25)
    r, c = 10.0, np.array([0.0, 0.0, head.centre_height_mm])
    v, f = icosphere(r, c, 7)
    # The facets stay this close to the true sphere (deepest at the triangle centroids).
    facet_gap = r - np.linalg.norm(v[f].mean(axis=1) - c, axis=1).max()
    assert facet_gap < 2e-4
    tt, el = 15.0, 35.0
    view = cast_view(Scene.from_arrays(v, f, table_radius_mm=None), head, tt, el)

    W_c = head.world_from_camera(tt, el)
    o = W_c[:3, 3]
    d = pixel_rays(head.camera) @ W_c[:3, :3].T              # z_cam = 1, so t is the depth
    oc = o - c
    a, b, cc = np.einsum("...i,...i", d, d), 2 * d @ oc, oc @ oc - r * r
    disc = b * b - 4 * a * cc
    t = (-b - np.sqrt(np.where(disc > 0, disc, np.nan))) / (2 * a)
    hit_pt = o + t[..., None] * d
    cos_inc = np.abs(np.einsum("...i,...i", (hit_pt - c) / r, d / np.sqrt(a)[..., None]))
    well_inside = np.isfinite(t) & (cos_inc > 0.3)   # facet gap / cos stays under 7e-4 mm
    assert well_inside.sum() > 500
    assert view.hit[well_inside].all()
    assert not view.hit[disc <= 0].any()        # the facets lie inside the sphere
    err = np.abs(view.depth[well_inside] - t[well_inside])
    assert err.max() < 1e-3, err.max()
    assert np.allclose(view.points_camera[..., 2][view.hit], view.depth[view.hit], atol=1e-9)
    # Normals face the camera and agree with the sphere's.
    n = view.normals_world[well_inside]
    assert np.all(np.einsum("ij,ij->i", n, (hit_pt[well_inside] - c) / r) > 0.999)


def test_distorted_camera_rays_reproject_to_their_own_pixels_and_projector_distortion_is_applied():
    dist_c = (-0.25, 0.08, 1e-3, -5e-4, 0.0)
    dist_p = (0.1, 0.0, 0.0, 0.0, 0.0)
    head = dataclasses.replace(HEAD, camera=dataclasses.replace(HEAD.camera, dist=dist_c),
                               projector=dataclasses.replace(HEAD.projector, dist=dist_p))
    v, f = quad(CENTRE, [1.0, 0.0, 0.0])
    view = cast_view(Scene.from_arrays(v, f, table_radius_mm=None), head, 0.0, 0.0)
    assert view.hit.all()
    q, _ = cv2.projectPoints(view.points_camera.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                             head.camera.K, np.array(dist_c))
    ys, xs = np.mgrid[0:head.camera.height, 0:head.camera.width].astype(float)
    reproj_err = np.abs(q.reshape(xs.shape + (2,)) - np.stack([xs, ys], -1))
    assert reproj_err.max() < 1e-3
    # Projector: radial k1 by its closed form on the ideal normalised coordinates.
    X_p = view.points_camera @ head.proj_from_cam[:3, :3].T + head.proj_from_cam[:3, 3]
    a, b = X_p[..., 0] / X_p[..., 2], X_p[..., 1] / X_p[..., 2]
    k = 1 + dist_p[0] * (a * a + b * b)
    uv = np.stack([head.projector.fx * a * k + head.projector.cx, head.projector.fy * b * k + head.projector.cy], -1)
    assert view.mask.sum() > 1000
    assert np.abs(view.proj_uv[view.mask] - uv[view.mask]).max() < 2e-3
    # ... and the distortion moved points by whole pixels at the corners, so it was really applied.
    assert np.abs(project_pinhole(head.projector, X_p)[view.mask] - uv[view.mask]).max() > 3.0


def box(lo, hi):
    m = o3d.geometry.TriangleMesh.create_box(*(np.asarray(hi) - np.asarray(lo)))
    m.translate(lo)
    return np.asarray(m.vertices), np.asarray(m.triangles, np.int32)


def segment_hits_box(p, q, lo, hi):
    """Vectorised slab test: does the segment p → q (N, 3) cross the box [lo, hi]?"""
    d = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - p) / d, (hi - p) / d
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    return (tmax >= np.maximum(tmin, 0.0)) & (tmin <= 1.0)


def test_box_on_the_table_casts_its_shadow_where_geometry_says():
    lo, hi = np.array([-30.0, -30.0, 0.0]), np.array([30.0, 30.0, 100.0])
    v, f = box(lo, hi)
    tt, el = 0.0, 30.0
    view = cast_view(Scene.from_arrays(v, f, table_radius_mm=250.0), HEAD, tt, el)
    table = view.surface == TABLE
    P = view.points_world[table]
    assert np.allclose(P[:, 2], 0.0, atol=1e-3) and (np.hypot(P[:, 0], P[:, 1]) <= 250.0).all()
    C_p = view.world_from_projector[:3, 3]
    uv = view.proj_uv[table]
    in_frustum = (uv[:, 0] > 0) & (uv[:, 0] < HEAD.projector.width - 1) & (uv[:, 1] > 0) \
        & (uv[:, 1] < HEAD.projector.height - 1)
    Q = np.broadcast_to(C_p, P.shape)
    eps = np.array([0.1, 0.1, 0.1])
    surely_shadowed = segment_hits_box(P, Q, lo + eps, hi - eps)
    surely_lit = ~segment_hits_box(P, Q, lo - eps, hi + eps)
    lit = view.mask[table]
    assert (surely_shadowed & in_frustum).sum() > 300          # a real shadow is in view
    assert not lit[surely_shadowed].any()
    assert lit[surely_lit & in_frustum].all()
    assert (~surely_shadowed & ~surely_lit).sum() < 0.01 * len(P)
    # Box faces turned away from the projector are not lit either.
    obj = view.surface == OBJECT
    n = view.normals_world[obj]
    facing = np.einsum("ij,ij->i", n, C_p - view.points_world[obj]) > 0
    assert not view.mask[obj][~facing].any()


def test_albedo_is_interpolated_with_barycentric_coordinates():
    v, f = quad(CENTRE, [1.0, 0.0, 0.0], half_mm=300.0)
    albedo = 0.2 + 0.6 * (v[:, 1] - v[:, 1].min()) / np.ptp(v[:, 1])   # linear in y: exact
    view = cast_view(Scene.from_arrays(v, f, albedo, table_radius_mm=None), HEAD, 0.0, 0.0)
    y = view.points_world[..., 1][view.hit]
    expected = 0.2 + 0.6 * (y - v[:, 1].min()) / np.ptp(v[:, 1])
    assert np.abs(view.albedo[view.hit] - expected).max() < 1e-5


def test_table_texture_is_averaged_over_each_pixel():
    # A ramp in x printed over [-100, 100] mm: albedo = 0.1 + 0.8 (x + 100) / 200, bilinear-exact.
    # A pixel's average of a linear ramp is the ramp at the pixel's centre hit; pixels whose
    # footprint (about 1.3 x 2.6 mm here) reaches an edge of the print blend in the outside.
    cols = 400
    x_centres = -100 + (np.arange(cols) + 0.5) * 200 / cols
    ramp = np.tile(0.1 + 0.8 * (x_centres + 100) / 200, (50, 1))
    tex = TableTexture(ramp, (-100.0, 100.0, -120.0, 120.0), outside=0.3)
    view = cast_view(Scene.from_arrays(np.zeros((0, 3)), np.zeros((0, 3), np.int32), table_radius_mm=150.0,
                                       table_texture=tex), HEAD, 0.0, 60.0)
    table = view.surface == TABLE
    x = view.points_world[..., 0][table]
    y = view.points_world[..., 1][table]
    # Rows are 4.8 mm tall: bilinear sampling meets the outside within half a row of the edge,
    # and a pixel's sub-samples reach up to half its footprint further.
    inner = (np.abs(x) < 98.5) & (np.abs(y) < 116.0)
    outer = (np.abs(x) > 101.5) | (np.abs(y) > 124.0)
    assert inner.sum() > 1000 and outer.sum() > 100
    # cv2.remap quantises bilinear weights to 1/32 texel: 0.8 / 400 / 32 = 6e-5 albedo.
    assert np.abs(view.albedo[table][inner] - (0.1 + 0.8 * (x[inner] + 100) / 200)).max() < 1e-4
    assert np.allclose(view.albedo[table][outer], 0.3)
    # Across the print's edge at x = 100 mm the pixels take values between the two sides.
    edge = (np.abs(x - 100.0) < 0.3) & (np.abs(y) < 100)
    assert edge.any() and np.all((view.albedo[table][edge] > 0.3 + 1e-3) & (view.albedo[table][edge] < 0.9 - 1e-3))


def facing_projector_plane():
    """A white plane through the look-at point, perpendicular to the projector's axis."""
    axis = HEAD.world_from_projector(0.0, 0.0)[:3, 2]
    v, f = quad(CENTRE, -axis)
    return Scene.from_arrays(v, f, 1.0, table_radius_mm=None), -axis


def expected_level(settings, normal_w, pattern_level=1.0):
    """Closed-form DN per camera pixel on the facing plane (module docstring of sim.render)."""
    X_c, _, _ = plane_hits_camera(HEAD, 0.0, 0.0, CENTRE, normal_w)
    W_c = HEAD.world_from_camera(0.0, 0.0)
    X_w = X_c @ W_c[:3, :3].T + W_c[:3, 3]
    C_p = HEAD.world_from_projector(0.0, 0.0)[:3, 3]
    to_p = C_p - X_w
    dist = np.linalg.norm(to_p, axis=-1)
    cos = to_p @ normal_w / dist
    d0 = np.linalg.norm(C_p - CENTRE)
    resp = settings.black_level + (1 - settings.black_level) * pattern_level ** settings.gamma
    E = settings.ambient + settings.projector_gain * resp * cos * (d0 / dist) ** 2
    e = np.minimum(settings.electrons_per_ms * settings.exposure_ms * E, settings.full_well_e)
    return np.minimum(e * settings.dn_per_electron, settings.max_dn)


@pytest.fixture(scope="module")
def facing():
    scene, normal = facing_projector_plane()
    view = cast_view(scene, HEAD, 0.0, 0.0)
    X_c, _, _ = plane_hits_camera(HEAD, 0.0, 0.0, CENTRE, normal)
    uv = project_pinhole(HEAD.projector, X_c @ HEAD.proj_from_cam[:3, :3].T + HEAD.proj_from_cam[:3, 3])
    # Away from the projector image's border, where bilinear sampling meets the dark outside.
    inner = (uv[..., 0] > 1) & (uv[..., 0] < HEAD.projector.width - 2) & (uv[..., 1] > 1) \
        & (uv[..., 1] < HEAD.projector.height - 2)
    return view, normal, inner, uv


def white():
    return np.full(HEAD.projector.size[::-1], 255, np.uint8)


def test_full_white_at_working_distance_reaches_80_percent_of_full_scale(facing):
    view, normal, inner, uv = facing
    assert working_distance_mm(HEAD) == pytest.approx(np.hypot(HEAD.radius_mm, 150.0))
    img = render(view, white(), QUIET)
    assert img.dtype == np.uint16
    # The pixel seeing the projector's principal point: cos θ = 1, d = d0.
    at = np.unravel_index(np.argmin(np.hypot(uv[..., 0] - HEAD.projector.cx, uv[..., 1] - HEAD.projector.cy)), uv.shape[:2])
    assert img[at] == pytest.approx(0.8 * 65535, abs=100)  # the pixel is within 0.5 px of it
    expected = expected_level(QUIET, normal)
    assert inner.sum() > 0.3 * inner.size
    assert np.abs(img[inner] - expected[inner]).max() <= 1.0


def test_exposure_and_gain_scale_linearly_until_saturation(facing):
    view, normal, inner, _ = facing
    a = render(view, white(), dataclasses.replace(QUIET, exposure_ms=2.5)).astype(float)
    b = render(view, white(), dataclasses.replace(QUIET, exposure_ms=5.0)).astype(float)
    g = render(view, white(), dataclasses.replace(QUIET, exposure_ms=2.5, gain=2.0)).astype(float)
    assert np.abs(2 * a[inner] - b[inner]).max() <= 2.0
    assert np.abs(g[inner] - b[inner]).max() <= 1.0
    over = dataclasses.replace(QUIET, exposure_ms=20.0)
    c = render(view, white(), over)
    full = expected_level(over, normal)
    assert (c[inner & (full >= over.max_dn)] == over.max_dn).all()
    assert ((full >= over.max_dn) & inner).sum() > 0.5 * inner.sum()


@pytest.mark.parametrize("bits, dtype", [(8, np.uint8), (10, np.uint16), (12, np.uint16), (16, np.uint16)])
def test_bit_depth_sets_dtype_and_saturation_value(facing, bits, dtype):
    view, normal, inner, _ = facing
    s = RenderSettings(bit_depth=bits, exposure_ms=50.0, noise=False)
    img = render(view, white(), s)
    assert img.dtype == dtype
    assert img.max() == 2 ** bits - 1
    assert (img[inner] == 2 ** bits - 1).all()
    normal_exposure = render(view, white(), dataclasses.replace(s, exposure_ms=10.0))
    assert np.abs(normal_exposure[inner] - expected_level(dataclasses.replace(s, exposure_ms=10.0), normal)[inner]).max() <= 0.5 + 1e-3 * 2 ** bits / 256


@pytest.mark.parametrize("shot", ["gaussian", "poisson"])
def test_noise_has_the_model_standard_deviation(facing, shot):
    view, normal, inner, _ = facing
    s = RenderSettings(bit_depth=12, exposure_ms=5.0, shot_noise=shot, read_noise_e=20.0)
    clean = render(view, white(), dataclasses.replace(s, noise=False)).astype(float)
    noisy = render(view, white(), s, np.random.default_rng(7)).astype(float)
    k = s.dn_per_electron
    e = clean / k
    sd = np.sqrt((e + s.read_noise_e ** 2) * k * k + 1 / 12 + 1 / 12)  # two roundings
    z = (noisy - clean)[inner] / sd[inner]
    assert len(z) > 20000
    assert abs(z.mean()) < 0.03
    assert z.std() == pytest.approx(1.0, abs=0.03)
    assert s.noise and not np.array_equal(noisy, render(view, white(), s, np.random.default_rng(8)))


def test_black_level_ambient_and_gamma(facing):
    view, normal, inner, _ = facing
    s = dataclasses.replace(QUIET, ambient=0.05, black_level=0.02, gamma=2.2)
    black = render(view, np.zeros_like(white()), s)
    assert np.abs(black[inner] - expected_level(s, normal, 0.0)[inner]).max() <= 1.0
    half = render(view, np.full_like(white(), 128), s)
    assert np.abs(half[inner] - expected_level(s, normal, 128 / 255)[inner]).max() <= 1.5
    # Ambient light reaches pixels the projector does not.
    outside_frustum = view.hit & ~view.mask
    assert outside_frustum.any()
    assert np.allclose(render(view, white(), s)[outside_frustum],
                       np.rint(0.05 * s.electrons_per_ms * s.exposure_ms * s.dn_per_electron), atol=1)


def test_pattern_is_sampled_bilinearly_at_the_ground_truth_projector_pixel(facing):
    view, _, inner, _ = facing
    w, h = HEAD.projector.size
    ramp = np.tile(np.arange(w, dtype=np.float32) / (w - 1), (h, 1))   # p = u / (W - 1)
    s = dataclasses.replace(QUIET, black_level=0.0)
    ratio = render(view, ramp, s).astype(float)[inner] / render(view, white(), s).astype(float)[inner]
    assert np.abs(ratio - view.proj_uv[..., 0][inner] / (w - 1)).max() < 2e-3


def test_defocus_blurs_but_keeps_the_light():
    scene, _ = facing_projector_plane()
    view = cast_view(scene, HEAD, 0.0, 0.0)
    stripes = np.zeros(HEAD.projector.size[::-1], np.uint8)
    stripes[:, ::8] = 255
    sharp = render(view, stripes, dataclasses.replace(QUIET, black_level=0.0)).astype(float)
    soft = render(view, stripes, dataclasses.replace(QUIET, black_level=0.0, defocus_sigma_px=2.0)).astype(float)
    assert soft.sum() == pytest.approx(sharp.sum(), rel=0.01)
    assert np.abs(np.diff(soft, axis=1)).max() < 0.5 * np.abs(np.diff(sharp, axis=1)).max()


def test_bad_inputs_are_named():
    scene, _ = facing_projector_plane()
    view = cast_view(scene, HEAD, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"pattern of shape \(10, 10\)"):
        render(view, np.zeros((10, 10), np.uint8), QUIET)
    with pytest.raises(ValueError, match="no random generator"):
        render(view, white(), RenderSettings())
    with pytest.raises(ValueError, match="exposure_ms"):
        RenderSettings(exposure_ms=0.0)
    with pytest.raises(ValueError, match="bit_depth"):
        RenderSettings(bit_depth=11)
    with pytest.raises(ValueError, match="albedo"):
        Scene.from_arrays(*quad(CENTRE, [1, 0, 0]), albedo=1.5)
    with pytest.raises(ValueError, match="faces index"):
        Scene.from_arrays(np.zeros((3, 3)), np.array([[0, 1, 3]]))


def test_the_projects_decoder_recovers_the_ground_truth_from_rendered_frames():
    """Rendered Gray + phase frames, decoded by reconstruction.decode, give back proj_uv."""
    from reconstruction.decode import decode
    from reconstruction.patterns import PatternSet, generate

    v, f = icosphere(60.0, CENTRE - np.array([0.0, 0.0, 40.0]), 4)
    view = cast_view(Scene.from_arrays(v, f, 0.7, table_radius_mm=200.0), HEAD, 30.0, 25.0)
    w, h = HEAD.projector.size
    ps = PatternSet(width=w, height=h, period_px=16)
    frames, _ = generate(ps)
    rng = np.random.default_rng(5)
    stack = np.stack([render(view, p, RenderSettings(), rng) for p in frames])
    corr = decode(stack, ps)
    assert not (corr.mask & ~view.mask).any()          # nothing decoded where no light falls
    assert corr.mask.sum() > 0.9 * view.mask.sum()
    err = np.hypot(corr.u - view.proj_uv[..., 0], corr.v - view.proj_uv[..., 1])[corr.mask]
    assert np.median(err) < 0.1 and np.percentile(err, 99) < 0.5


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_scene_from_mesh_file_takes_grey_albedo_from_vertex_colours(tmp_path, suffix):
    m = o3d.geometry.TriangleMesh.create_box(10.0, 20.0, 30.0)
    colours = np.random.default_rng(0).random((len(m.vertices), 3))
    m.vertex_colors = o3d.utility.Vector3dVector(colours)
    path = tmp_path / f"box{suffix}"
    assert o3d.io.write_triangle_mesh(str(path), m)
    scene = Scene.from_mesh_file(path, table_radius_mm=120.0)
    assert scene.faces.shape == (12, 3) and scene.table_radius_mm == 120.0
    # Vertices may be reordered by the writer: compare albedo per position.
    order = np.lexsort(np.asarray(m.vertices).T)
    got = np.lexsort(scene.vertices.T)
    assert np.allclose(scene.albedo[got], colours[order].mean(axis=1), atol=1 / 255)
    plain = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    assert np.all(Scene.from_open3d(plain, constant_albedo=0.4).albedo == 0.4)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Scene.from_mesh_file(tmp_path / "missing.ply")


def test_table_disc_triangulation_covers_the_circle_within_its_chord_error():
    scene = Scene.from_arrays(np.zeros((0, 3)), np.zeros((0, 3), np.int32), table_radius_mm=300.0)
    v, f = scene.table_mesh(max_chord_error_mm=1e-3)
    assert np.all(v[:, 2] == 0) and np.hypot(v[:, 0], v[:, 1]).max() <= 300.0 + 1e-9
    area = 0.5 * np.abs(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2]).sum()
    # The polygon misses at most a sagitta-wide strip along the rim: 2πr · 1e-3 mm.
    assert 0 <= np.pi * 300.0 ** 2 - area <= 2 * np.pi * 300.0 * 1e-3
    # No fan: no vertex is shared by more than a handful of triangles.
    assert np.bincount(f.ravel()).max() < 20


def test_an_rgb_pattern_is_seen_through_luma_weights(facing):
    view, normal, inner, _ = facing
    s = dataclasses.replace(QUIET, black_level=0.0)
    red = np.zeros(HEAD.projector.size[::-1] + (3,), np.uint8)
    red[..., 0] = 255
    level = render(view, red, s).astype(float)[inner] / render(view, white(), s).astype(float)[inner]
    assert np.abs(level - 0.299).max() < 3e-3        # cv2's 8-bit luma rounds 0.299 * 255 to 76
