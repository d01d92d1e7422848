"""HDR and single-view benchmark: acquisition through a simulated rig at full resolution.

Head: the simulator's default (camera 1920x1080, projector 1280x800, 500 mm radius, 150 mm
baseline), default sensor noise unless stated. Everything goes through
`reconstruction.acquisition.acquire_view` on a `rig.rig.Rig` built from
``RigDescription``, so latency checks, storage and decoding are all in the loop.

1. HDR scene: a plane of eight albedo stripes 0.05 ... 1 turned 20° from the camera, the
   camera exposed (50 ms) so albedo 0.05 reaches about a fifth of full scale and albedo
   above about 0.3 saturates. Without HDR, with projector weight maps (the paper's method),
   and with multi-exposure fusion (50, 12.5, 3.125 ms; "longest" and "weighted" fusion, the
   conventional peer): decoded fraction of lit plane pixels, depth error against the
   renderer's hit points along each camera ray, frames captured, wall time.
2. Single view of the procedural humanoid (299 mm tall, at ~500 mm), turntable 0°,
   elevation 15°: RMS and maximum distance of the triangulated points (figure and table) to
   the true surfaces, and the fraction of camera pixels seeing lit surface that give a
   point; without noise and with the default noise; without HDR at the default 10 ms and at
   25 ms, and with weight maps at 25 ms (the exposure weight maps make possible).

Prints one JSON object per line. Run: ``.venv/bin/python bench/bench_hdr.py [--scale S]``
(S < 1 for a quick run at reduced resolution).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from reconstruction.acquisition import acquire_view, decode_view, reconstruct_view
from reconstruction.patterns import PatternSet
from reconstruction.triangulate import to_world
from rig.config import HeadConfig, RigDescription, SimCameraConfig, SimSceneConfig
from rig.rig import Rig
from sim.render import OBJECT
from sim.targets import stripe_plane
from report import emit  # noqa: E402  (bench/ is on sys.path when run as a script)



def depth_scores(stack, world, lit: np.ndarray) -> dict:
    """Decoded fraction of `lit`, point fraction, and error of the points against the
    renderer's camera-frame hit points of the same pixels."""
    view = world.view()
    corr = decode_view(stack)
    cloud = reconstruct_view(stack, world.head, normals_knn=None)
    on = lit[cloud.pixels[:, 1], cloud.pixels[:, 0]]
    truth = view.points_camera[cloud.pixels[on, 1], cloud.pixels[on, 0]]
    d = np.linalg.norm(cloud.points[on] - truth, axis=1)
    return {"decoded": float((corr.mask & lit).sum() / lit.sum()),
            "points": float(on.sum() / lit.sum()),
            "rms": float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan"),
            "p99": float(np.percentile(d, 99)) if d.size else float("nan"),
            "max": float(d.max()) if d.size else float("nan")}


def hdr_scene(scale: float, work: Path) -> None:
    ply = work / "stripes.ply"
    stripe_plane(ply)
    desc = RigDescription(head=HeadConfig(resolution_scale=scale),
                          camera=SimCameraConfig(driver="sim", exposure_ms=50.0),
                          sim=SimSceneConfig(mesh=str(ply)))
    with Rig.from_description(desc) as rig:
        world = rig.camera.world
        w, h = rig.projector.resolution
        ps = PatternSet(width=w, height=h)
        n = ps.layout().n_frames
        view = world.view()
        lit = view.mask & (view.surface == OBJECT)
        runs = {}
        for label, kw in (("plain", {}), ("weights", {"hdr": "weights"}),
                          ("exposures_longest", {"hdr": "exposures", "fusion": "longest"}),
                          ("exposures_weighted", {"hdr": "exposures", "fusion": "weighted"})):
            t = time.perf_counter()
            stack = acquire_view(rig, ps, work / label, **kw)
            elapsed = time.perf_counter() - t
            s = depth_scores(stack, world, lit)
            hdr = stack.meta.get("hdr") or {}
            s["frames"] = int(hdr.get("frames_total", stack.meta["frames_captured"]))
            s["time"] = elapsed
            runs[label] = s
    peer = "multi-exposure fusion (longest unsaturated, 3 exposures)"
    ex = runs["exposures_longest"]
    res = f"{w}x{h} projector, {lit.sum()} lit plane pixels, albedo 0.05..1, 50 ms"
    for label, s in runs.items():
        emit(f"hdr_decoded_fraction_{label}", round(s["decoded"], 4), "fraction of lit plane pixels",
             peer, round(ex["decoded"], 4), res)
        emit(f"hdr_point_fraction_{label}", round(s["points"], 4), "fraction of lit plane pixels",
             peer, round(ex["points"], 4))
        emit(f"hdr_depth_rms_{label}", round(s["rms"], 4), "mm", peer, round(ex["rms"], 4),
             "point vs renderer hit point of the same pixel")
        emit(f"hdr_depth_p99_{label}", round(s["p99"], 4), "mm", peer, round(ex["p99"], 4))
        emit(f"hdr_depth_max_{label}", round(s["max"], 4), "mm", peer, round(ex["max"], 4))
        emit(f"hdr_frames_{label}", s["frames"], "frames", peer, ex["frames"],
             f"stack of {n} frames")
        emit(f"hdr_acquire_time_{label}", round(s["time"], 2), "s", peer, round(ex["time"], 2),
             "simulated capture (rendering), checks, PNG storage and decoding")


def humanoid_view(scale: float, work: Path) -> None:
    # Weight maps let the exposure rise: grazing and dark surfaces get 2.5x the signal while
    # the surfaces facing the projector are weighted down below saturation.
    runs = (("plain_10ms", 10.0, None), ("plain_25ms", 25.0, None), ("weights_25ms", 25.0, "weights"))
    for noise in (False, True):
        tag = "noise" if noise else "noiseless"
        for label, exposure, hdr in runs:
            desc = RigDescription(head=HeadConfig(resolution_scale=scale),
                                  camera=SimCameraConfig(driver="sim", exposure_ms=exposure),
                                  sim=SimSceneConfig(figure="humanoid:rest", noise=noise))
            with Rig.from_description(desc) as rig:
                rig.move_to(turntable_deg=0.0, elevation_deg=15.0)
                world = rig.camera.world
                w, h = rig.projector.resolution
                ps = PatternSet(width=w, height=h)
                view = world.view()
                rs, _, _ = world.scene.raycaster()
                stack = acquire_view(rig, ps, work / f"humanoid_{tag}_{label}", hdr=hdr)
            cloud = reconstruct_view(stack, world.head, normals_knn=None)
            pts = to_world(cloud, view.world_from_camera).points
            d = rs.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
            on_fig = view.surface[cloud.pixels[:, 1], cloud.pixels[:, 0]] == OBJECT
            lit = view.mask
            got = np.zeros(lit.shape, bool)
            got[cloud.pixels[:, 1], cloud.pixels[:, 0]] = True
            lit_fig = lit & (view.surface == OBJECT)
            target_rms = 0.1 if noise else 0.05
            frames = (stack.meta.get("hdr") or {}).get("frames_total", stack.meta["frames_captured"])
            note = (f"humanoid 299 mm at ~500 mm, {w}x{h} projector, elevation 15 deg, "
                    f"{'default sensor noise' if noise else 'no sensor noise'}, {exposure:g} ms, "
                    f"{'weight maps' if hdr else 'no HDR'}, {frames} frames")
            name = f"{tag}_{label}"
            emit(f"single_view_rms_{name}", round(float(np.sqrt(np.mean(d ** 2))), 4), "mm",
                 "target", target_rms, note + "; figure and table points to the true surfaces")
            emit(f"single_view_rms_figure_{name}", round(float(np.sqrt(np.mean(d[on_fig] ** 2))), 4),
                 "mm", "target", target_rms, "figure points only")
            emit(f"single_view_max_{name}", round(float(d.max()), 4), "mm", "target", 0.5)
            emit(f"single_view_over_0.5mm_{name}", int((d > 0.5).sum()), "points", note=f"of {len(d)}")
            emit(f"single_view_point_fraction_{name}", round(float(got[lit].mean()), 4),
                 "fraction of lit camera pixels", "target", 0.98, "figure and table")
            emit(f"single_view_point_fraction_figure_{name}", round(float(got[lit_fig].mean()), 4),
                 "fraction of lit figure pixels", "target", 0.98)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="head resolution scale")
    ap.add_argument("--only", choices=("hdr", "humanoid"), default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_hdr_") as tmp:
        work = Path(tmp)
        if args.only in (None, "hdr"):
            hdr_scene(args.scale, work)
        if args.only in (None, "humanoid"):
            humanoid_view(args.scale, work)


if __name__ == "__main__":
    main()
