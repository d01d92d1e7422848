"""Benchmark of the marker-field pose (reconstruction.markers) in the simulator, full resolution.

Scene: the procedural humanoid standing on the standard field (rig.markers), seen by the
standard head (1920×1080 camera) from random views (turntable uniform in [0°, 360°),
elevation uniform in [15°, 70°]), lit by the projector's full white, with sensor noise. Each
view's pose is estimated from that one frame and compared with the simulator's true
world_from_camera.

Peer: the encoder pose, ``HeadGeometry.world_from_camera`` at the commanded positions
perturbed by an encoder / positioning error of `--encoder-sigma-deg` (default 0.05° rms per
axis, a micro-stepped turntable and a 0.01°-resolution arm drive with a little backlash), i.e.
what the scan would use without the field. (A perfectly known head geometry is assumed for the
peer, which flatters it: a real head's mounting error adds to it.)

Figures, one JSON object per line: rotation and translation (camera centre) errors, median,
95th percentile and maximum; views within the issue's tolerance (0.05°, 0.1 mm); wrong
identities accepted (any accepted marker whose true
image lies more than 1 px from where it was measured); views without a pose; markers per
view (and identities read but rejected by the pose); and the calibration of the reported
uncertainty (median of |error| / |reported sd|, about 0.9 when it is right).

With ``--area-pixels`` every frame is rendered at twice the resolution and averaged 2×2, so
pixels integrate light over their area as a real sensor does (the simulator samples one point
per pixel, whose aliasing of the dots' edges dominates the error otherwise).

With ``--no-edges`` the pose rests on the dot centres alone (no refinement on the edges).

Run: ``.venv/bin/python bench/bench_markers.py [--views 100] [--scale 1] [--seed 0] [--area-pixels]
[--no-edges]``.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import cv2
import numpy as np

from reconstruction.markers import MarkerError, estimate_pose
from rig.head import HeadGeometry
from rig.markers import standard_field
from sim.render import RenderSettings, cast_view, render
from sim.scene import Scene


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    d = A[:3, :3] @ B[:3, :3].T
    return math.degrees(math.acos(float(np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0))))


def frame(scene: Scene, head: HeadGeometry, tt: float, el: float, rng: np.random.Generator,
          area_pixels: bool) -> tuple[np.ndarray, np.ndarray]:
    """The white frame at (tt, el) for `head`'s camera, and the true world_from_camera."""
    h = head.scaled(2.0) if area_pixels else head
    view = cast_view(scene, h, tt, el)
    w, hh = h.projector.size
    img = render(view, np.full((hh, w), 255, np.uint8), RenderSettings(), rng)
    if area_pixels:
        # scaled(2) keeps OpenCV's pixel-centre convention, so a 2x2 mean is the 1x pixel.
        img = cv2.resize(img.astype(np.float32), head.camera.size, interpolation=cv2.INTER_AREA)
    return img, view.world_from_camera


def stats(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, float)
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=100)
    ap.add_argument("--scale", type=float, default=1.0, help="camera resolution factor")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--encoder-sigma-deg", type=float, default=0.05)
    ap.add_argument("--area-pixels", action="store_true", help="render at 2x and average 2x2")
    ap.add_argument("--no-edges", action="store_true", help="pose from the dot centres alone (no edge refinement)")
    args = ap.parse_args()

    from sim.figures import make_figure

    field = standard_field()
    fig = make_figure("humanoid", "rest")
    scene = Scene.from_arrays(fig.vertices, fig.faces, fig.albedo, table_texture=field.albedo)
    head = HeadGeometry.default()
    if args.scale != 1.0:
        head = head.scaled(args.scale)
    rng = np.random.default_rng(args.seed)
    rot, trans, rot_peer, trans_peer, n_markers, z_rot, z_trans, t_pose = [], [], [], [], [], [], [], []
    wrong = failed = rejected = 0
    for _ in range(args.views):
        tt, el = float(rng.uniform(0.0, 360.0)), float(rng.uniform(15.0, 70.0))
        img, truth = frame(scene, head, tt, el, rng, args.area_pixels)
        e_tt, e_el = rng.normal(0.0, args.encoder_sigma_deg, 2)
        peer = head.world_from_camera(tt + e_tt, el + e_el)
        rot_peer.append(rotation_error_deg(peer, truth))
        trans_peer.append(float(np.linalg.norm(peer[:3, 3] - truth[:3, 3])))
        t0 = time.perf_counter()
        try:
            pose = estimate_pose(img, head.camera, field, edges=not args.no_edges)
        except MarkerError:
            failed += 1
            continue
        t_pose.append(time.perf_counter() - t0)
        rot.append(rotation_error_deg(pose.world_from_camera, truth))
        trans.append(float(np.linalg.norm(pose.world_from_camera[:3, 3] - truth[:3, 3])))
        n_markers.append(pose.n_markers)
        z_trans.append(trans[-1] / float(np.linalg.norm(pose.translation_std_mm)))
        z_rot.append(rot[-1] / float(np.linalg.norm(pose.rotation_std_deg)))
        C = np.linalg.inv(truth)
        rv, _ = cv2.Rodrigues(C[:3, :3])
        proj, _ = cv2.projectPoints(field.points_world()[pose.ids], rv, C[:3, 3], head.camera.K,
                                    np.asarray(head.camera.dist, float))
        wrong += int((np.hypot(*(proj.reshape(-1, 2) - pose.centres_px).T) > 1.0).sum())
        rejected += len(pose.rejected_ids)

    peer_name = f"encoder pose (HeadGeometry.world_from_camera, {args.encoder_sigma_deg:g} deg rms per axis)"
    mode = (f"{head.camera.width}x{head.camera.height}" + (", area pixels" if args.area_pixels else "")
            + (", dot centres only" if args.no_edges else ", dots and edges"))
    r, t, rp, tp = stats(rot), stats(trans), stats(rot_peer), stats(trans_peer)
    for k in ("median", "p95", "max"):
        print(json.dumps({"figure": f"rotation_error_{k}", "value": r[k], "unit": "deg", "peer": peer_name,
                          "peer_value": rp[k], "ratio": r[k] / rp[k], "views": len(rot), "camera": mode}))
    for k in ("median", "p95", "max"):
        print(json.dumps({"figure": f"translation_error_{k}", "value": t[k], "unit": "mm", "peer": peer_name,
                          "peer_value": tp[k], "ratio": t[k] / tp[k], "views": len(trans), "camera": mode}))
    print(json.dumps({"figure": "views_within_issue_tolerance", "value": int(np.sum((np.array(rot) < 0.05)
                                                                                 & (np.array(trans) < 0.1))),
                      "unit": "views", "peer": peer_name,
                      "peer_value": int(np.sum((np.array(rot_peer) < 0.05) & (np.array(trans_peer) < 0.1))),
                      "ratio": None, "of": args.views, "tolerance": "rotation < 0.05 deg and translation < 0.1 mm",
                      "camera": mode}))
    print(json.dumps({"figure": "wrong_identities_accepted", "value": wrong, "unit": "markers", "peer": None,
                      "peer_value": None, "ratio": None, "markers_accepted": int(np.sum(n_markers)),
                      "identities_rejected": rejected, "camera": mode}))
    print(json.dumps({"figure": "views_without_pose", "value": failed, "unit": "views", "peer": peer_name,
                      "peer_value": 0, "ratio": None, "views": args.views, "camera": mode}))
    print(json.dumps({"figure": "markers_per_view_median", "value": float(np.median(n_markers)), "unit": "markers",
                      "peer": None, "peer_value": None, "ratio": None, "min": int(np.min(n_markers)),
                      "camera": mode}))
    print(json.dumps({"figure": "error_over_reported_sd_median", "value": float(np.median(z_trans)), "unit": "1",
                      "peer": None, "peer_value": None, "ratio": None,
                      "rotation": float(np.median(z_rot)), "note": "about 0.9 when the reported sd is right (norm of a 3-D normal / its rms)",
                      "camera": mode}))
    print(json.dumps({"figure": "estimate_pose_s_median", "value": float(np.median(t_pose)), "unit": "s",
                      "peer": None, "peer_value": None, "ratio": None, "camera": mode}))


if __name__ == "__main__":
    main()
