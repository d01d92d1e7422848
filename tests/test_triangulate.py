"""Triangulation against closed-form geometry: planes and spheres seen by the default head."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from reconstruction.decode import Correspondence
from reconstruction.errors import TriangulationError
from reconstruction.triangulate import to_world, triangulate, triangulate_points
from rig.head import HeadGeometry

CAM_DIST = (-0.12, 0.08, 0.0007, -0.0005, -0.01)
PROJ_DIST = (0.05, -0.03, -0.0004, 0.0006, 0.0)


def head(scale: float = 0.25, cam_dist=CAM_DIST, proj_dist=PROJ_DIST) -> HeadGeometry:
    h = HeadGeometry.default().scaled(scale)
    return replace(h, camera=replace(h.camera, dist=cam_dist), projector=replace(h.projector, dist=proj_dist))


def project(points_cam: np.ndarray, model, T: np.ndarray | None = None) -> np.ndarray:
    """OpenCV projection (with distortion) of camera-frame points by `model` at pose T."""
    T = np.eye(4) if T is None else T
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    px, _ = cv2.projectPoints(points_cam.reshape(-1, 1, 3), rvec, T[:3, 3], model.K,
                              np.asarray(model.dist, np.float64))
    return px.reshape(-1, 2)


def plane_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """Points on a tilted plane through (0, 0, 500) mm, camera frame."""
    normal = np.array([0.3, -0.2, -1.0])
    normal /= np.linalg.norm(normal)
    e1 = np.cross(normal, [0, 1, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    st = rng.uniform(-90, 90, (n, 2))
    return np.array([0, 0, 500.0]) + st[:, :1] * e1 + st[:, 1:] * e2


def test_plane_points_are_recovered_exactly_with_distortion():
    h = head()
    X = plane_points(5000, np.random.default_rng(0))
    cam_px = project(X, h.camera)
    proj_px = project(X, h.projector, h.proj_from_cam)
    points, reproj = triangulate_points(cam_px, proj_px, h.camera, h.projector, h.proj_from_cam)
    assert np.abs(points - X).max() < 1e-6
    assert reproj.max() < 1e-6


def test_depth_is_the_reprojection_optimum_along_the_ray():
    """With noisy (u, v), the point is the one on the camera ray whose projection is nearest
    to (u, v) in projector pixels (brute-force 1-D minimisation agrees)."""
    h = head(proj_dist=(0.0,) * 5)
    rng = np.random.default_rng(1)
    X = plane_points(40, rng)
    cam_px = project(X, h.camera)
    proj_px = project(X, h.projector, h.proj_from_cam) + rng.normal(0, 0.3, (40, 2))
    points, reproj = triangulate_points(cam_px, proj_px, h.camera, h.projector, h.proj_from_cam)
    for i in range(40):
        ray = points[i] / points[i, 2]

        def cost(z: float) -> float:
            return float(np.sum((project(z * ray, h.projector, h.proj_from_cam)[0] - proj_px[i]) ** 2))

        best = minimize_scalar(cost, bounds=(300, 700), method="bounded", options={"xatol": 1e-9})
        assert abs(best.x - points[i, 2]) < 1e-5
        assert abs(np.sqrt(best.fun) - reproj[i]) < 1e-6
    assert 0.05 < np.median(reproj) < 0.5  # only the across-line part of the noise remains


@pytest.fixture(scope="module")
def sphere_view():
    """Camera without distortion (exact pixel rays), projector with distortion: a sphere of
    radius 80 mm centred 500 mm in front of the camera, decoded perfectly."""
    h = head(scale=0.25, cam_dist=(0.0,) * 5)
    cam = h.camera
    centre, radius = np.array([10.0, -5.0, 500.0]), 80.0
    ys, xs = np.mgrid[:cam.height, :cam.width]
    d = np.stack([(xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy, np.ones(xs.shape)], -1)
    # |s d - c|^2 = r^2 -> nearest root.
    a = np.einsum("...i,...i", d, d)
    b = -2 * d @ centre
    c = centre @ centre - radius ** 2
    disc = b * b - 4 * a * c
    hit = disc > 0
    s = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0))) / (2 * a), np.nan)
    X = s[..., None] * d
    uv = np.full(X.shape[:2] + (2,), np.nan)
    uv[hit] = project(X[hit], h.projector, h.proj_from_cam)
    inside = hit & (uv[..., 0] >= 0) & (uv[..., 0] < h.projector.width - 1) \
        & (uv[..., 1] >= 0) & (uv[..., 1] < h.projector.height - 1)
    quality = np.where(inside, 50.0 + xs % 7, 0.0).astype(np.float32)
    corr = Correspondence(np.where(inside, uv[..., 0], np.nan), np.where(inside, uv[..., 1], np.nan),
                          inside, quality, h.projector.size)
    return h, corr, centre, radius


def test_sphere_points_normals_and_world_frame(sphere_view):
    h, corr, centre, radius = sphere_view
    white = (np.arange(corr.shape[0] * corr.shape[1]) % 256).astype(np.uint8).reshape(corr.shape)
    cloud = triangulate(corr, h.camera, h.projector, h.proj_from_cam, white=white)
    assert len(cloud) == corr.mask.sum() > 5000
    dist = np.linalg.norm(cloud.points - centre, axis=1) - radius
    # Correspondence stores float32 (u, v): ~2e-5 px resolution, ~3e-5 mm in depth.
    assert np.abs(dist).max() < 1e-4
    true_n = (cloud.points - centre) / radius
    cos = np.einsum("ij,ij->i", cloud.normals, true_n)
    assert np.all(np.einsum("ij,ij->i", cloud.normals, -cloud.points) > 0)  # facing the camera
    assert np.percentile(np.degrees(np.arccos(np.clip(cos, -1, 1))), 95) < 2.0
    x, y = cloud.pixels[:, 0], cloud.pixels[:, 1]
    assert np.allclose(cloud.colours[:, 0], white[y, x] / 255.0)
    assert np.array_equal(cloud.quality, corr.quality[y, x])

    W = h.world_from_camera(30.0, 20.0)
    world = to_world(cloud, W)
    assert world.frame == "world"
    centre_w = W[:3, :3] @ centre + W[:3, 3]
    assert np.abs(np.linalg.norm(world.points - centre_w, axis=1) - radius).max() < 1e-4
    assert np.allclose(world.sensor_mm, W[:3, 3])
    assert np.all(np.einsum("ij,ij->i", world.normals, world.sensor_mm - world.points) > 0)
    with pytest.raises(TriangulationError, match="camera-frame"):
        to_world(world, W)


def test_rejects_by_reprojection_error_and_quality(sphere_view):
    h, corr, centre, radius = sphere_view
    v = corr.v.copy()
    ys, xs = np.nonzero(corr.mask)
    bad = np.zeros(corr.shape, bool)
    bad[ys[::50], xs[::50]] = True
    # The baseline is horizontal, so epipolar lines run along u: a 3-pixel v offset is
    # almost entirely across the line.
    v[bad] += 3.0
    corrupted = Correspondence(corr.u, v, corr.mask, corr.quality, corr.proj_size)
    cloud = triangulate(corrupted, h.camera, h.projector, h.proj_from_cam, normals_knn=None)
    kept = np.zeros(corr.shape, bool)
    kept[cloud.pixels[:, 1], cloud.pixels[:, 0]] = True
    assert not (kept & bad).any()
    assert (kept == (corr.mask & ~bad)).all()
    assert cloud.reproj_px.max() < 1e-4 and not cloud.normals.any()

    strict = triangulate(corr, h.camera, h.projector, h.proj_from_cam, min_quality=53.0, normals_knn=None)
    assert (strict.quality >= 53.0).all() and len(strict) < 0.6 * corr.mask.sum()


def test_bad_inputs_are_named(sphere_view, tmp_path):
    h, corr, _, _ = sphere_view
    with pytest.raises(TriangulationError, match="camera model"):
        triangulate(corr, h.scaled(0.5).camera, h.projector, h.proj_from_cam)
    with pytest.raises(TriangulationError, match="projector"):
        triangulate(corr, h.camera, h.scaled(2).projector, h.proj_from_cam)
    with pytest.raises(TriangulationError, match="rigid"):
        triangulate_points(np.zeros((3, 2)), np.zeros((3, 2)), h.camera, h.projector, 2 * np.eye(4))
    with pytest.raises(TriangulationError, match="white frame"):
        triangulate(corr, h.camera, h.projector, h.proj_from_cam, white=np.zeros((3, 3), np.uint8))


@pytest.mark.parametrize("noise, distorted, bound_mm", [(False, False, 0.05), (True, False, 0.1),
                                                       (False, True, 0.05)])
def test_rendered_sphere_surface_distance(noise, distorted, bound_mm):
    """Render -> decode -> triangulate a 70 mm sphere on the table ~495 mm away, and measure
    the distance of every point to the true mesh. Half-resolution head (camera 960x540,
    projector 640x400) with an 8-pixel period: the same angular period as the full-resolution
    default (16 px), so the same depth accuracy in mm. `distorted` gives both lenses
    distortion, which the renderer applies and triangulation must undo."""
    o3d = pytest.importorskip("open3d")
    from reconstruction.decode import decode
    from reconstruction.patterns import PatternSet, generate
    from sim.render import RenderSettings, cast_view, render
    from sim.scene import Scene

    h = head(0.5) if distorted else HeadGeometry.default().scaled(0.5)
    mesh = o3d.geometry.TriangleMesh.create_sphere(70.0, resolution=120)
    mesh.translate([0.0, 0.0, 100.0])
    scene = Scene.from_open3d(mesh, constant_albedo=0.7)
    view = cast_view(scene, h, 20.0, 15.0)
    ps = PatternSet(width=h.projector.width, height=h.projector.height, period_px=8)
    frames, _ = generate(ps)
    rng = np.random.default_rng(6)
    stack = np.stack([render(view, f, RenderSettings(noise=noise), rng) for f in frames])
    corr = decode(stack, ps)
    cloud = triangulate(corr, h.camera, h.projector, h.proj_from_cam, white=stack[0], normals_knn=None)
    assert len(cloud) > 0.97 * view.mask.sum()
    world = to_world(cloud, view.world_from_camera)
    rs, _, _ = scene.raycaster()
    dist = rs.compute_distance(o3d.core.Tensor(world.points.astype(np.float32))).numpy()
    rms = float(np.sqrt(np.mean(dist ** 2)))
    assert rms < bound_mm, rms
    assert np.percentile(dist, 99.5) < 6 * bound_mm
