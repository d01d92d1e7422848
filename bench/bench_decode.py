"""Decoding benchmark: our vectorised decoders against OpenCV's single-camera Gray-code path.

Scene: a 70 mm sphere (albedo 0.7) on the turntable, rendered by the ray-cast simulator for
the full-resolution default head (camera 1920x1080, projector 1280x800, ~495 mm away), with
the simulator's default sensor noise. Ground truth: the renderer's per-pixel projector (u, v).

Peer: OpenCV's ``structured_light.GrayCodePattern.getProjPixel`` called per camera pixel in a
Python loop (its ``decode`` is a stereo API and crashed with one camera, see PEERS.md), plus
OpenCV's shadow rule ``|white - black| > black_thresh``. The loop is timed on a random subset
of pixels and extrapolated linearly to the full frame (stated in each figure's note).

Prints one JSON object per line. Run: ``.venv/bin/python bench/bench_decode.py [--subset N]``.
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
import open3d as o3d

from reconstruction.decode import Correspondence, decode, decode_opencv_graycode
from reconstruction.patterns import PatternSet, generate, generate_opencv_graycode
from reconstruction.triangulate import to_world, triangulate
from rig.head import HeadGeometry
from sim.render import RenderSettings, cast_view, render
from sim.scene import Scene
from report import emit  # noqa: E402  (bench/ is on sys.path when run as a script)


def best_time(fn, repeats: int = 3):
    """(smallest wall time in s, last result) over `repeats` runs."""
    best, out = np.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def rms_px(u: np.ndarray, v: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((u - truth[:, 0]) ** 2 + (v - truth[:, 1]) ** 2)))


def surface_rms_mm(corr: Correspondence, head: HeadGeometry, view, scene: Scene) -> float:
    """RMS distance (mm) of the triangulated cloud to the scene's true surfaces."""
    cloud = triangulate(corr, head.camera, head.projector, head.proj_from_cam, normals_knn=None)
    world = to_world(cloud, view.world_from_camera)
    rs, _, _ = scene.raycaster()
    d = rs.compute_distance(o3d.core.Tensor(world.points.astype(np.float32))).numpy()
    return round(float(np.sqrt(np.mean(d ** 2))), 4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subset", type=int, default=40_000, help="pixels for the OpenCV loop")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    head = HeadGeometry.default()
    mesh = o3d.geometry.TriangleMesh.create_sphere(70.0, resolution=160)
    mesh.translate([0.0, 0.0, 100.0])
    scene = Scene.from_open3d(mesh, constant_albedo=0.7)
    view = cast_view(scene, head, 20.0, 15.0)
    pw, ph = head.projector.size
    settings = RenderSettings()
    lit = view.mask
    truth = view.proj_uv

    # -- OpenCV layout: ours vs OpenCV's per-pixel path -------------------------------------
    frames, _ = generate_opencv_graycode(pw, ph)
    stack = np.stack([render(view, f, settings, rng) for f in frames])
    t_ours, corr = best_time(lambda: decode_opencv_graycode(stack, pw, ph))

    gc = cv2.structured_light.GrayCodePattern.create(pw, ph)
    images = list(stack[:-2])
    white, black = stack[-2].astype(np.int32), stack[-1].astype(np.int32)
    h, w = lit.shape
    pick = rng.choice(h * w, size=min(args.subset, h * w), replace=False)
    ys, xs = np.divmod(pick, w)
    ocv_ok = np.zeros(len(pick), bool)
    ocv_uv = np.zeros((len(pick), 2))
    t = time.perf_counter()
    for i, (x, y) in enumerate(zip(xs.tolist(), ys.tolist())):
        error, pix = gc.getProjPixel(images, x, y)
        if not error and abs(white[y, x] - black[y, x]) > 40:
            ocv_ok[i] = True
            ocv_uv[i] = pix
    t_loop = time.perf_counter() - t
    t_ocv = t_loop * (h * w) / len(pick)
    note = (f"OpenCV getProjPixel loop timed on {len(pick)} random pixels ({t_loop:.2f} s) and "
            f"extrapolated to {w}x{h}")
    emit("decode_time_opencv_layout_1920x1080", round(t_ours, 4), "s",
         "opencv GrayCodePattern.getProjPixel per pixel", round(t_ocv, 2), note)
    same = (corr.mask[ys, xs] == ocv_ok) & (~ocv_ok | ((corr.u[ys, xs] == ocv_uv[:, 0])
                                                      & (corr.v[ys, xs] == ocv_uv[:, 1])))
    emit("agreement_with_opencv_opencv_layout", round(float(same.mean()), 6), "fraction of pixels",
         note=f"identical mask and (u, v) on the {len(pick)}-pixel subset")
    emit("decoded_fraction_of_lit_opencv_layout", round(float(corr.mask[lit].mean()), 4), "fraction",
         "opencv getProjPixel", round(float(ocv_ok[lit[ys, xs]].mean()), 4),
         note="peer on the subset")
    m = corr.mask & lit
    sub = ocv_ok & lit[ys, xs]
    emit("error_rms_opencv_layout", round(rms_px(corr.u[m], corr.v[m], truth[m]), 4), "projector px",
         "opencv getProjPixel", round(rms_px(ocv_uv[sub, 0], ocv_uv[sub, 1], truth[ys[sub], xs[sub]]), 4),
         note="whole-pixel decoding: ~0.41 px rms from rounding alone")

    # -- the scanrig set (Gray + 4-step phase + complementary bit) --------------------------
    ps = PatternSet(width=pw, height=ph)
    frames, _ = generate(ps)
    stack = np.stack([render(view, f, settings, rng) for f in frames])
    t_scan, corr = best_time(lambda: decode(stack, ps))
    emit("decode_time_scanrig_1920x1080", round(t_scan, 4), "s",
         "opencv GrayCodePattern.getProjPixel per pixel (its own stack)", round(t_ocv, 2),
         f"{len(frames)} frames; peer extrapolated as above")
    emit("decoded_fraction_of_lit_scanrig", round(float(corr.mask[lit].mean()), 4), "fraction",
         "opencv getProjPixel", round(float(ocv_ok[lit[ys, xs]].mean()), 4))
    m = corr.mask & lit
    e = np.hypot(corr.u[m] - truth[m][:, 0], corr.v[m] - truth[m][:, 1])
    emit("error_rms_scanrig", round(float(np.sqrt(np.mean(e ** 2))), 4), "projector px",
         "opencv getProjPixel", round(rms_px(ocv_uv[sub, 0], ocv_uv[sub, 1], truth[ys[sub], xs[sub]]), 4))
    emit("error_p99_scanrig", round(float(np.percentile(e, 99)), 4), "projector px")
    emit("surface_rms_mm_scanrig", surface_rms_mm(corr, head, view, scene), "mm",
         note="triangulated points' distance to the true mesh, ~495 mm away")
    emit("decoded_outside_lit_scanrig", int((corr.mask & ~lit).sum()), "pixels",
         note="decoded where the projector does not reach (false positives)")
    settings_quiet = RenderSettings(noise=False)
    stack = np.stack([render(view, f, settings_quiet, None) for f in frames])
    corr = decode(stack, ps)
    m = corr.mask & lit
    emit("error_rms_scanrig_noiseless", round(rms_px(corr.u[m], corr.v[m], truth[m]), 4), "projector px",
         note="8-bit quantised, no sensor noise")
    emit("surface_rms_mm_scanrig_noiseless", surface_rms_mm(corr, head, view, scene), "mm",
         note="8-bit quantised, no sensor noise")


if __name__ == "__main__":
    main()
