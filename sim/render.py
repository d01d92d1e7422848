"""Ray-cast renderer of what the camera sees while the projector shows an image.

Two stages, because the geometry of a viewpoint does not depend on the pattern:

1. `cast_view` casts every camera pixel once into the scene (object and table in one open3d
   `RaycastingScene`), finds where each hit point lands in the projector image, whether the
   projector sees it (shadow rays towards the projector centre) and how strongly it is lit
   (cos θ / d²). The result, `ViewGeometry`, is also the ground truth for the decoders
   (`proj_uv`, `mask`, `points_world`, `points_camera`).
2. `render` turns one projector image into one camera frame: bilinear sampling of the pattern
   at each pixel's projector (u, v), Lambertian reflection, exposure and gain, shot and read
   noise, quantisation with saturation. It costs a few image-sized array operations.

Photometric model (defaults in `RenderSettings`)
------------------------------------------------
Relative irradiance at a surface point, 1.0 for full white at the working distance facing the
projector::

    E = ambient + projector_gain * R(p) * cos θ * (d0 / d)²      (inside the projector frustum,
                                                                   not shadowed; else ambient)
    R(p) = black_level + (1 - black_level) * p ** gamma        (projector response, p in [0, 1])

with θ the angle between the surface normal and the direction to the projector, d the distance
to the projector centre and d0 the head's working distance (projector centre to the point the
head looks at). A pixel collects ``electrons = electrons_per_ms * exposure_ms * albedo * E``
(the camera sees a Lambertian surface at the same radiance from any distance), clipped at
`full_well_e`, plus shot noise (Poisson, or its Gaussian approximation) and Gaussian read noise
of `read_noise_e`; the ADC maps ``full_well_e / gain`` electrons to full scale ``2**bits - 1``.

Defaults: electrons_per_ms = 800, full_well_e = 10 000, read_noise_e = 5, ambient = 0,
black_level = 0.005, gamma = 1 (linear, so reconstruction can estimate and correct a real
response), gain = 1: albedo 1 under full white at the working distance, facing the projector,
exposed 10 ms reaches 8000 e⁻ = 80 % of full scale; 12.5 ms saturates.

Sampling: `cv2.remap` interpolates bilinearly with weights quantised to 1/32 pixel, so a
rendered pattern is sampled within 1/64 projector pixel of the exact `proj_uv` (which is kept
in float64 as the ground truth). The sensor read-out runs in four row bands on a thread pool,
each with its own child generator spawned from the caller's, so frames depend only on the seed.

References
----------
OpenCV pinhole and distortion model (`cv2.projectPoints`, `cv2.undistortPoints`).
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Literal

import cv2
import numpy as np

from rig.head import HeadGeometry, PinholeModel
from sim.scene import Scene

#: Surface codes in `ViewGeometry.surface`.
NOTHING, OBJECT, TABLE = 0, 1, 2

# Shadow rays start this far off the surface (mm): well above float32 rounding of world
# coordinates (~3e-5 mm at 500 mm), far below anything a decoder could resolve.
_SHADOW_OFFSET_MM = 1e-2


@dataclass(frozen=True, eq=False)
class ViewGeometry:
    """Per-pixel geometry of one viewpoint: the ground truth a decoder should recover.

    Arrays are (H, W) in camera pixels (row = y, column = x) unless stated.

    Attributes
    ----------
    turntable_deg, elevation_deg : float
        Axis positions the view was cast for (degrees).
    camera, projector : PinholeModel
    world_from_camera, world_from_projector : (4, 4) float64
    hit : bool
        The camera ray hits a surface.
    surface : uint8
        NOTHING (0), OBJECT (1) or TABLE (2).
    mask : bool
        Hit and lit by the projector: inside its image, facing it and not shadowed. Where a
        decoder should find a correspondence.
    points_world : (H, W, 3) float64
        Hit points, world frame, mm; NaN where not hit.
    normals_world : (H, W, 3) float32
        Unit surface normals (of the hit triangle) facing the camera; NaN where not hit.
    depth : float64
        Camera-frame z of the hit point (mm); NaN where not hit.
    albedo : float32
        Surface albedo at the hit point; 0 where not hit.
    proj_uv : (H, W, 2) float64
        Projector pixel (u, v) of the hit point, OpenCV convention (projector distortion
        applied); NaN where not hit or behind the projector. Valid ground truth where `mask`.
    irradiance : float32
        cos θ (d0 / d)² of the projector ray where `mask`, else 0.
    """

    turntable_deg: float
    elevation_deg: float
    camera: PinholeModel
    projector: PinholeModel
    world_from_camera: np.ndarray = field(repr=False)
    world_from_projector: np.ndarray = field(repr=False)
    hit: np.ndarray = field(repr=False)
    surface: np.ndarray = field(repr=False)
    mask: np.ndarray = field(repr=False)
    points_world: np.ndarray = field(repr=False)
    normals_world: np.ndarray = field(repr=False)
    depth: np.ndarray = field(repr=False)
    albedo: np.ndarray = field(repr=False)
    proj_uv: np.ndarray = field(repr=False)
    irradiance: np.ndarray = field(repr=False)
    # Render-time inputs prepared once: remap maps and albedo × irradiance.
    _map_u: np.ndarray = field(repr=False)
    _map_v: np.ndarray = field(repr=False)
    _lit_albedo: np.ndarray = field(repr=False)

    @cached_property
    def points_camera(self) -> np.ndarray:
        """(H, W, 3) float64 hit points in the camera frame (mm); NaN where not hit."""
        return _transform(self.points_world, np.linalg.inv(self.world_from_camera))


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply the affine part of `T` (3×3 or 3×4/4×4) to (..., 3) points, keeping their dtype.

    cv2.transform rather than `@`: numpy's matmul over millions of 3-vectors goes through BLAS
    and was 50x slower here on a loaded two-core machine."""
    M = np.asarray(T, points.dtype)[:3]
    return cv2.transform(points.reshape(-1, 1, 3), M).reshape(points.shape)


@lru_cache(maxsize=4)
def _pixel_rays_camera(camera: PinholeModel) -> tuple[np.ndarray, np.ndarray]:
    """(H*W, 3) camera-frame ray directions with z = 1 through every pixel centre, row-major,
    in float64 and float32; cached per camera model (read-only).

    With lens distortion the ray of pixel (x, y) is the undistorted direction of that
    distorted pixel, so the rendered image comes out distorted like a real one."""
    ys, xs = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    if any(camera.dist):
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
        # Iterative undistortion; more iterations than the default 5 keep strong distortion exact.
        norm = cv2.undistortPoints(pts, camera.K, np.asarray(camera.dist, np.float64), None, None, None,
                                       (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
        xn, yn = norm[:, 0, 0], norm[:, 0, 1]
    else:
        xn, yn = ((xs - camera.cx) / camera.fx).ravel(), ((ys - camera.cy) / camera.fy).ravel()
    rays = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
    rays32 = rays.astype(np.float32)
    rays.flags.writeable = rays32.flags.writeable = False
    return rays, rays32


#: Sub-pixel sample offsets (pixels) over which a printed table texture is averaged.
_TEXTURE_SAMPLES = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


def _table_albedo_over_pixels(scene: Scene, camera: PinholeModel, world_from_camera: np.ndarray,
                              pixels: np.ndarray, centre_hits: np.ndarray) -> np.ndarray:
    """Table albedo seen by the given camera pixels (flat row-major indices).

    A sensor pixel integrates the light over its area. On a plain table one sample per pixel is
    exact; a printed texture (the marker field) is averaged over a 2×2 grid of sub-pixel rays
    met analytically with the table plane z = 0, so its edges are not stair-stepped (which would
    bias sub-pixel edge fits). Occlusion changes inside a pixel are not modelled."""
    if scene.table_texture is None:
        return scene.table_albedo_at(centre_hits[:, 0], centre_hits[:, 1])
    ys, xs = np.divmod(pixels, camera.width)
    R, origin = world_from_camera[:3, :3], world_from_camera[:3, 3]
    total = np.zeros(len(pixels), np.float64)
    for dx, dy in _TEXTURE_SAMPLES:
        px = np.stack([xs + dx, ys + dy], axis=1).astype(np.float64)
        if any(camera.dist):
            n = cv2.undistortPoints(px.reshape(-1, 1, 2), camera.K, np.asarray(camera.dist, np.float64), None, None,
                                    None, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))[:, 0]
        else:
            n = np.stack([(px[:, 0] - camera.cx) / camera.fx, (px[:, 1] - camera.cy) / camera.fy], axis=1)
        d = _transform(np.column_stack([n, np.ones(len(n))]), R)
        t = -origin[2] / d[:, 2]
        total += scene.table_albedo_at(origin[0] + t * d[:, 0], origin[1] + t * d[:, 1])
    return (total / len(_TEXTURE_SAMPLES)).astype(np.float32)


def working_distance_mm(head: HeadGeometry) -> float:
    """Distance from the projector centre to the point the head looks at (mm); the distance
    at which the projector's irradiance is normalised to 1."""
    cam_from_proj = np.linalg.inv(head.proj_from_cam)
    centre_cam = np.array([0.0, 0.0, head.radius_mm])  # the camera looks at the sphere centre
    return float(np.linalg.norm(centre_cam - cam_from_proj[:3, 3]))


def cast_view(scene: Scene, head: HeadGeometry, turntable_deg: float, elevation_deg: float) -> ViewGeometry:
    """Cast all camera pixels of one viewpoint into `scene` and light them from the projector.

    Parameters
    ----------
    scene : Scene
    head : HeadGeometry
        Camera (with its distortion), projector and mounting.
    turntable_deg, elevation_deg : float
        Axis positions in degrees.

    Returns
    -------
    ViewGeometry
        Per-pixel ground truth; cast once per viewpoint and reused for every pattern.
    """
    import open3d as o3d

    cam, proj = head.camera, head.projector
    W_c = head.world_from_camera(turntable_deg, elevation_deg)
    W_p = head.world_from_projector(turntable_deg, elevation_deg)
    dirs_cam, dirs_cam32 = _pixel_rays_camera(cam)      # z_cam = 1, so t_hit is the depth
    R = W_c[:3, :3]
    origin = W_c[:3, 3]
    h, w = cam.height, cam.width
    n = h * w
    rays = np.empty((n, 6), np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = _transform(dirs_cam32, R)

    rs, obj_id, _ = scene.raycaster()
    res = rs.cast_rays(o3d.core.Tensor(rays))
    t = res["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    idx = np.flatnonzero(hit)
    geom = res["geometry_ids"].numpy()[idx]
    prim = res["primitive_ids"].numpy()[idx]
    uvb = res["primitive_uvs"].numpy()[idx].astype(np.float64)
    nrm = res["primitive_normals"].numpy()[idx].astype(np.float64)

    d = _transform(dirs_cam[idx], R)                    # float64 again for the hit points
    pts = origin + t[idx, None] * d
    # Normals of the hit triangle, turned to face the camera.
    nrm *= np.where(np.einsum("ij,ij->i", nrm, d) > 0.0, -1.0, 1.0)[:, None]

    surface = np.full(n, NOTHING, np.uint8)
    albedo = np.zeros(n, np.float32)
    on_obj = geom == obj_id if obj_id is not None else np.zeros(len(idx), bool)
    on_table = ~on_obj
    surface[idx[on_obj]] = OBJECT
    surface[idx[on_table]] = TABLE
    if on_obj.any():
        tri = scene.faces[prim[on_obj]]
        a = scene.albedo[tri]                                       # (k, 3) at the corners
        bu, bv = uvb[on_obj, 0], uvb[on_obj, 1]
        albedo[idx[on_obj]] = (1.0 - bu - bv) * a[:, 0] + bu * a[:, 1] + bv * a[:, 2]
    if on_table.any():
        albedo[idx[on_table]] = _table_albedo_over_pixels(scene, cam, W_c, idx[on_table], pts[on_table])

    # Into the projector.
    P_w = np.linalg.inv(W_p)
    pts_p = _transform(pts, P_w)
    in_front = pts_p[:, 2] > 0.0
    uv = np.full((len(idx), 2), np.nan)
    if in_front.any():
        if any(proj.dist):
            q, _ = cv2.projectPoints(pts_p[in_front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                     proj.K, np.asarray(proj.dist, np.float64))
            uv[in_front] = q.reshape(-1, 2)
        else:
            zp = pts_p[in_front, 2]
            uv[in_front, 0] = proj.fx * pts_p[in_front, 0] / zp + proj.cx
            uv[in_front, 1] = proj.fy * pts_p[in_front, 1] / zp + proj.cy
    inside = in_front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= proj.width - 0.5) \
        & (uv[:, 1] >= -0.5) & (uv[:, 1] <= proj.height - 0.5)

    to_proj = W_p[:3, 3] - pts
    dist_p = np.linalg.norm(to_proj, axis=1)
    cos_p = np.einsum("ij,ij->i", nrm, to_proj) / dist_p
    candidate = inside & (cos_p > 0.0)
    lit = np.zeros(len(idx), bool)
    if candidate.any():
        c = np.flatnonzero(candidate)
        start = pts[c] + _SHADOW_OFFSET_MM * nrm[c]
        srays = np.empty((len(c), 6), np.float32)
        srays[:, :3] = start
        srays[:, 3:] = W_p[:3, 3] - start                          # t in (0, 1) reaches the projector
        occluded = rs.test_occlusions(o3d.core.Tensor(srays), tnear=0.0, tfar=1.0).numpy()
        lit[c] = ~occluded.astype(bool)

    d0 = working_distance_mm(head)
    irr = np.zeros(n, np.float32)
    irr[idx[lit]] = cos_p[lit] * (d0 / dist_p[lit]) ** 2
    mask = np.zeros(n, bool)
    mask[idx[lit]] = True

    points_world = np.full((n, 3), np.nan)
    points_world[idx] = pts
    normals = np.full((n, 3), np.nan, np.float32)
    normals[idx] = nrm
    depth = np.full(n, np.nan)
    depth[idx] = t[idx]
    proj_uv = np.full((n, 2), np.nan)
    proj_uv[idx] = uv
    # Pixels the projector does not light sample far outside its image (border value 0).
    map_u = np.full(n, -1e4, np.float32)
    map_v = np.full(n, -1e4, np.float32)
    map_u[idx[lit]] = uv[lit, 0]
    map_v[idx[lit]] = uv[lit, 1]

    shape = (h, w)
    return ViewGeometry(
        turntable_deg=float(turntable_deg), elevation_deg=float(elevation_deg), camera=cam, projector=proj,
        world_from_camera=W_c, world_from_projector=W_p,
        hit=hit.reshape(shape), surface=surface.reshape(shape), mask=mask.reshape(shape),
        points_world=points_world.reshape(h, w, 3), normals_world=normals.reshape(h, w, 3),
        depth=depth.reshape(shape), albedo=albedo.reshape(shape), proj_uv=proj_uv.reshape(h, w, 2),
        irradiance=irr.reshape(shape), _map_u=map_u.reshape(shape), _map_v=map_v.reshape(shape),
        _lit_albedo=(albedo * irr).reshape(shape))


@dataclass(frozen=True)
class RenderSettings:
    """Camera exposure, sensor and projector photometry (see the module docstring).

    Attributes
    ----------
    exposure_ms : float
        Exposure time (ms), > 0.
    gain : float
        Analogue gain, linear (1 = full well maps to full scale), > 0.
    bit_depth : {8, 10, 12, 16}
        ADC bits; 8 gives uint8 frames, more gives uint16 holding values up to 2**bits - 1.
    ambient : float
        Ambient irradiance relative to the projector's full white at the working distance.
    projector_gain : float
        Projector brightness relative to the default.
    black_level : float
        Fraction of full white the projector emits for a black pixel, in [0, 1).
    gamma : float
        Projector response exponent (1 = linear).
    electrons_per_ms : float
        Electrons per ms collected at albedo 1 and relative irradiance 1.
    full_well_e : float
        Pixel capacity (electrons).
    read_noise_e : float
        Read noise, rms electrons.
    noise : bool
        Shot and read noise on; off gives the noiseless expectation (still quantised).
    shot_noise : {"gaussian", "poisson"}
        Poisson is exact; its Gaussian approximation (default) is several times faster.
    defocus_sigma_px : float
        Gaussian blur of the camera image (pixels); 0 for none.
    """

    exposure_ms: float = 10.0
    gain: float = 1.0
    bit_depth: Literal[8, 10, 12, 16] = 8
    ambient: float = 0.0
    projector_gain: float = 1.0
    black_level: float = 0.005
    gamma: float = 1.0
    electrons_per_ms: float = 800.0
    full_well_e: float = 10_000.0
    read_noise_e: float = 5.0
    noise: bool = True
    shot_noise: Literal["gaussian", "poisson"] = "gaussian"
    defocus_sigma_px: float = 0.0

    def __post_init__(self) -> None:
        positive = {"exposure_ms": self.exposure_ms, "gain": self.gain, "gamma": self.gamma,
                    "electrons_per_ms": self.electrons_per_ms, "full_well_e": self.full_well_e}
        for k, v in positive.items():
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RenderSettings: {k} = {v} must be a finite number > 0")
        nonneg = {"ambient": self.ambient, "projector_gain": self.projector_gain,
                  "read_noise_e": self.read_noise_e, "defocus_sigma_px": self.defocus_sigma_px}
        for k, v in nonneg.items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"RenderSettings: {k} = {v} must be a finite number >= 0")
        if not 0.0 <= self.black_level < 1.0:
            raise ValueError(f"RenderSettings: black_level = {self.black_level} must lie in [0, 1)")
        if self.bit_depth not in (8, 10, 12, 16):
            raise ValueError(f"RenderSettings: bit_depth = {self.bit_depth} must be 8, 10, 12 or 16")
        if self.shot_noise not in ("gaussian", "poisson"):
            raise ValueError(f"RenderSettings: shot_noise = {self.shot_noise!r} must be 'gaussian' or 'poisson'")

    @property
    def max_dn(self) -> int:
        """Full-scale digital value, 2**bit_depth - 1."""
        return (1 << self.bit_depth) - 1

    @property
    def dn_per_electron(self) -> float:
        return self.gain * self.max_dn / self.full_well_e


def projector_radiance(pattern: np.ndarray, settings: RenderSettings, size: tuple[int, int]) -> np.ndarray:
    """The projector's emitted image R(p) as float32 (H_p, W_p), from a grey or RGB pattern.

    RGB becomes grey by the Rec. 601 luma weights (a monochrome camera's view of a colour
    image); uint8 is read as p = value / 255, floats must lie in [0, 1]."""
    pattern = np.asarray(pattern)
    w, h = size
    if pattern.shape[:2] != (h, w) or pattern.ndim not in (2, 3) or (pattern.ndim == 3 and pattern.shape[2] != 3):
        raise ValueError(f"render: pattern of shape {pattern.shape} must be ({h}, {w}) or ({h}, {w}, 3) "
                         "for this projector")
    if pattern.dtype == np.uint8:
        grey = cv2.cvtColor(pattern, cv2.COLOR_RGB2GRAY) if pattern.ndim == 3 else pattern
        levels = np.arange(256, dtype=np.float64) / 255.0
        lut = (settings.black_level + (1.0 - settings.black_level) * levels ** settings.gamma).astype(np.float32)
        return lut[grey]
    if not np.issubdtype(pattern.dtype, np.floating):
        raise ValueError(f"render: pattern dtype {pattern.dtype} is neither uint8 nor float")
    p = pattern.astype(np.float32)
    if pattern.ndim == 3:
        p = cv2.cvtColor(p, cv2.COLOR_RGB2GRAY)
    if not (np.all(np.isfinite(p)) and p.min() >= 0.0 and p.max() <= 1.0):
        raise ValueError("render: float pattern values must lie in [0, 1]")
    if settings.gamma != 1.0:
        p = p ** np.float32(settings.gamma)
    return np.float32(settings.black_level) + np.float32(1.0 - settings.black_level) * p


def expected_electrons(view: ViewGeometry, pattern: np.ndarray, settings: RenderSettings) -> np.ndarray:
    """Noiseless electrons per pixel, (H, W) float32, before the full-well clip."""
    emitted = projector_radiance(pattern, settings, view.projector.size)
    sampled = cv2.remap(emitted, view._map_u, view._map_v, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    k = np.float32(settings.electrons_per_ms * settings.exposure_ms)
    e = sampled
    e *= view._lit_albedo
    e *= k * np.float32(settings.projector_gain)
    if settings.ambient:
        e += view.albedo * (k * np.float32(settings.ambient))
    if settings.defocus_sigma_px > 0:
        e = cv2.GaussianBlur(e, (0, 0), settings.defocus_sigma_px)
    return e


def render(view: ViewGeometry, pattern: np.ndarray, settings: RenderSettings = RenderSettings(),
           rng: np.random.Generator | None = None) -> np.ndarray:
    """The camera frame seen while the projector shows `pattern`.

    Parameters
    ----------
    view : ViewGeometry
        From `cast_view`.
    pattern : (H_p, W_p) or (H_p, W_p, 3) ndarray
        Projector image, uint8 or float in [0, 1], at the projector's resolution.
    settings : RenderSettings
    rng : numpy Generator
        Source of noise; required when `settings.noise`.

    Returns
    -------
    (H, W) ndarray
        uint8 for 8 bits, else uint16 with values in [0, 2**bit_depth - 1].
    """
    e = expected_electrons(view, pattern, settings)
    if settings.noise and rng is None:
        raise ValueError("render: settings.noise is on but no random generator was given")
    out = np.empty(e.shape, np.uint8 if settings.bit_depth == 8 else np.uint16)
    bands = np.linspace(0, e.shape[0], _BANDS + 1).astype(int)
    # One child generator per band: frames depend on the seed only, not on the thread count.
    gens = rng.spawn(_BANDS) if settings.noise else [None] * _BANDS
    jobs = [(e[a:b], out[a:b], g, settings) for a, b, g in zip(bands[:-1], bands[1:], gens)]
    list(_band_pool().map(_expose_band, *zip(*jobs)))
    return out


# Row bands of the sensor read-out, exposed in parallel (numpy releases the GIL on big arrays).
_BANDS = 4
_POOL: ThreadPoolExecutor | None = None


def _band_pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=min(_BANDS, os.cpu_count() or 1), thread_name_prefix="sim-render")
    return _POOL


def _expose_band(e: np.ndarray, out: np.ndarray, rng: np.random.Generator | None, settings: RenderSettings) -> None:
    """Full well, noise, gain and ADC for one band of rows: float32 electrons `e` (modified) to
    digital numbers in `out`."""
    full = np.float32(settings.full_well_e)
    np.minimum(e, full, out=e)
    if rng is not None:
        if settings.shot_noise == "poisson":
            e[...] = rng.poisson(e)
            if settings.read_noise_e:
                e += rng.standard_normal(e.shape, dtype=np.float32) * np.float32(settings.read_noise_e)
        else:
            # Shot and read noise in one Gaussian draw: variance e + read².
            sd = np.sqrt(e + np.float32(settings.read_noise_e ** 2))
            sd *= rng.standard_normal(e.shape, dtype=np.float32)
            e += sd
        # A full pixel stays full whatever the noise says.
        np.minimum(e, full, out=e)
    e *= np.float32(settings.dn_per_electron)
    np.clip(e, 0.0, settings.max_dn, out=e)
    e += np.float32(0.5)          # e >= 0 now, so truncation after +0.5 rounds to nearest
    out[...] = e
