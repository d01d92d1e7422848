"""Benchmark of a whole scan session on the simulator (issue 5): capture + merge of the
300 mm humanoid with a 12 x 2 plan and HDR weight maps, against the ground-truth mesh.

Figures (one JSON object a line):

- ``coverage_visible_0.5mm``: fraction of the true surface that some viewpoint of the plan
  can see (camera and projector both have a line of sight, ray cast on the true mesh, within
  their images, at less than 85° incidence) lying within 0.5 mm of the merged cloud
  (target >= 0.95);
- ``cloud_to_surface_rms_mm``, ``cloud_to_surface_p99_mm``: distance of the merged points to
  the true surface (targets < 0.15, < 0.5);
- ``time_*_s``: each stage (capture of every view, merge stages), and the whole session
  (target < 180 s on 2 cores).

The peer is the previous merge (the demo's first version, `_clean` below: encoder poses, table cut at z = 1.5 mm,
1 mm voxels, statistical outliers), on the same captured views; ``ratio`` is value / peer.
``--markers`` prints the marker field on the simulated table, so views take their poses from
it (the peer keeps the encoders). ``--perturb DEG,MM`` also merges with every view's encoder pose off by a random rotation and
translation of those sizes (what a real rig's encoders and hand-eye calibration leave), where
ICP has something to correct.

Run: ``.venv/bin/python bench/bench_scan.py [--scale 0.5] [--plan 12x2] [--no-hdr]``.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reconstruction.merge import MergeOptions, merge_session, merge_views  # noqa: E402
from reconstruction.partial_cloud import load_partial  # noqa: E402
from reconstruction.session import ScanPlan, ScanSession, run_scan  # noqa: E402
from reconstruction.view_pose import ViewPose  # noqa: E402
from rig.config import HeadConfig, RigDescription, SimSceneConfig  # noqa: E402



def _clean(points: np.ndarray, normals: np.ndarray, voxel_mm: float = 1.0):
    """The previous version's merge (the peer): views placed by the encoders, the table cut at
    z = 1.5 mm, 1 mm voxels, statistical outliers dropped."""
    import open3d as o3d
    keep = points[:, 2] > 1.5
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[keep]))
    pcd.normals = o3d.utility.Vector3dVector(normals[keep])
    pcd = pcd.voxel_down_sample(voxel_mm)
    pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.5)
    return pcd


def emit(figure: str, value, unit: str, peer: str | None = None, peer_value=None, note: str = "") -> None:
    ratio = (round(value / peer_value, 4) if isinstance(value, (int, float)) and isinstance(peer_value, (int, float))
             and peer_value else None)
    print(json.dumps({"figure": figure, "value": value, "unit": unit, "peer": peer,
                      "peer_value": peer_value, "ratio": ratio, "note": note}), flush=True)


def raycaster(vertices: np.ndarray, faces: np.ndarray):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene


def visible_from_plan(samples: np.ndarray, normals: np.ndarray, scene, head, plan: ScanPlan,
                      max_incidence_deg: float = 85.0) -> np.ndarray:
    """(N,) bool: some viewpoint's camera and projector both see each sample (ray cast)."""
    import open3d as o3d

    seen = np.zeros(len(samples), bool)
    cos_max = np.cos(np.radians(max_incidence_deg))
    for vp in plan.viewpoints:
        ok = np.ones(len(samples), bool)
        for T, model in ((head.world_from_camera(vp.turntable_deg, vp.elevation_deg), head.camera),
                         (head.world_from_projector(vp.turntable_deg, vp.elevation_deg), head.projector)):
            centre = T[:3, 3]
            ray = samples - centre
            dist = np.linalg.norm(ray, axis=1)
            ray /= dist[:, None]
            facing = -np.einsum("ij,ij->i", ray, normals) > cos_max
            local = (samples - centre) @ T[:3, :3]
            z = local[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = model.fx * local[:, 0] / z + model.cx
                v = model.fy * local[:, 1] / z + model.cy
            inside = (z > 0) & (u >= 0) & (u < model.width) & (v >= 0) & (v < model.height)
            rays = np.concatenate([np.repeat(centre[None], len(samples), 0), ray], axis=1).astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            ok &= facing & inside & (hit > dist - 0.3)
        seen |= ok
    return seen


def measure(points: np.ndarray, scene, samples: np.ndarray, visible: np.ndarray) -> dict[str, float]:
    import open3d as o3d
    from scipy.spatial import cKDTree

    d = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    near, _ = cKDTree(points).query(samples[visible], distance_upper_bound=5.0)
    return {"rms": float(np.sqrt(np.mean(d ** 2))), "p99": float(np.percentile(d, 99)),
            "coverage": float((near < 0.5).mean()), "coverage_1mm": float((near < 1.0).mean()),
            "points": int(len(points))}


def perturbed(poses: list[ViewPose], deg: float, mm: float, seed: int = 1) -> list[ViewPose]:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = []
    for p in poses:
        axis = rng.normal(size=3)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
        t = rng.normal(size=3)
        T[:3, 3] = mm * t / np.linalg.norm(t)
        out.append(ViewPose(T @ p.world_from_camera, "encoders"))
    return out


def main() -> None:
    import open3d as o3d

    from sim.figures import make_figure

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=0.5, help="camera/projector resolution scale")
    ap.add_argument("--plan", default="12x2")
    ap.add_argument("--no-hdr", action="store_true")
    ap.add_argument("--perturb", default="0.2,1.0", help="DEG,MM of the perturbed-encoder run ('' for none)")
    ap.add_argument("--work", default=None, help="keep the session here (default: a temp dir)")
    ap.add_argument("--markers", action="store_true",
                    help="print the marker field on the simulated table: poses from the field")
    ap.add_argument("--samples", type=int, default=100000)
    ap.add_argument("--reuse", action="store_true",
                    help="merge the session already captured in --work (capture time from its records)")
    args = ap.parse_args()

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_scan_"))
    reuse = args.reuse and (work / "session" / "session.json").is_file()
    if (work / "session").exists() and not reuse:
        shutil.rmtree(work / "session")
    fig = make_figure("humanoid", "rest")
    fig.save(work / "truth")
    desc = RigDescription(head=HeadConfig(resolution_scale=args.scale),
                          sim=SimSceneConfig(mesh=str(work / "truth" / "mesh.ply"), print_markers=args.markers))
    head = desc.head.geometry()
    plan = ScanPlan.parse(args.plan, hdr=None if args.no_hdr else "weights")
    note = (f"humanoid {fig.height_mm:.0f} mm, plan {args.plan} ({len(plan.viewpoints)} views), "
            f"hdr={plan.hdr}, {head.camera.width}x{head.camera.height} camera (scale {args.scale})")

    t0 = time.perf_counter()
    if reuse:
        session = ScanSession.load(work / "session")
        plan = session.plan
        t_capture = sum(sum(v["timings_s"].values()) for v in session.views)
    else:
        session = run_scan(work / "session", desc, plan, merge=False)
        t_capture = time.perf_counter() - t0
    views = session.views
    per_view = {k: sum(v["timings_s"][k] for v in views) for k in views[0]["timings_s"]}
    t0 = time.perf_counter()
    result = merge_session(session)
    t_merge = time.perf_counter() - t0

    # The peer: encoder poses, the demo's clean-up, on the same views.
    t0 = time.perf_counter()
    clouds = [load_partial(session.directory / v["cloud"]) for v in views]
    poses = [session.pose(v["index"]) for v in views]
    world = [c.transformed(p.world_from_camera, "world") for c, p in zip(clouds, poses)]
    peer_pcd = _clean(np.concatenate([w.points for w in world]), np.concatenate([w.normals for w in world]))
    t_peer = time.perf_counter() - t0

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(fig.vertices), o3d.utility.Vector3iVector(fig.faces))
    mesh.compute_triangle_normals()
    sampled = mesh.sample_points_uniformly(args.samples, use_triangle_normal=True)
    samples, snormals = np.asarray(sampled.points), np.asarray(sampled.normals)
    scene = raycaster(fig.vertices, fig.faces)
    visible = visible_from_plan(samples, snormals, scene, head, plan)
    ours = measure(result.cloud.points, scene, samples, visible)
    peer = measure(np.asarray(peer_pcd.points), scene, samples, visible)
    pname = "encoder-only merge (api.demo._clean)"
    sources = [v["pose"]["source"] for v in views]
    emit("views_posed_by_markers", sources.count("markers"), "views", note=f"of {len(views)}; others by encoders")

    emit("visible_surface_fraction", round(float(visible.mean()), 4), "fraction of the true surface",
         note=note + "; seen by camera and projector of some viewpoint")
    emit("coverage_visible_0.5mm", round(ours["coverage"], 4), "fraction of visible true surface",
         pname, round(peer["coverage"], 4), note + "; target >= 0.95")
    emit("coverage_visible_1mm", round(ours["coverage_1mm"], 4), "fraction of visible true surface",
         pname, round(peer["coverage_1mm"], 4))
    emit("cloud_to_surface_rms_mm", round(ours["rms"], 4), "mm", pname, round(peer["rms"], 4), "target < 0.15")
    emit("cloud_to_surface_p99_mm", round(ours["p99"], 4), "mm", pname, round(peer["p99"], 4), "target < 0.5")
    emit("merged_points", ours["points"], "points", pname, peer["points"])
    for k, v in per_view.items():
        emit(f"time_views_{k}_s", round(v, 2), "s", note=f"sum over {len(views)} views")
    emit("time_capture_s", round(t_capture, 2), "s", note="session: move, capture, decode, triangulate, write")
    for k, v in result.timings_s.items():
        emit(f"time_merge_{k}_s", round(v, 2), "s")
    emit("time_merge_s", round(t_merge, 2), "s", pname, round(t_peer, 2))
    emit("time_session_s", round(t_capture + t_merge, 2), "s", note="capture + merge; target < 180 on 2 cores")
    kept = sum(p.get("kept", True) for p in result.pairs)
    emit("icp_pairs", len(result.pairs), "pairs", note=f"{kept} kept by the pose graph")
    emit("icp_max_correction", [max(c["rotation_deg"] for c in result.corrections),
                                max(c["translation_mm"] for c in result.corrections)], "deg, mm",
         note="exact encoders in the simulator: corrections should be small")

    if args.perturb:
        deg, mm = (float(x) for x in args.perturb.split(","))
        bad = perturbed(poses, deg, mm)
        t0 = time.perf_counter()
        with_icp = merge_views(clouds, bad, MergeOptions())
        t_icp = time.perf_counter() - t0
        no_icp = merge_views(clouds, bad, MergeOptions(icp=False))
        a = measure(with_icp.cloud.points, scene, samples, visible)
        b = measure(no_icp.cloud.points, scene, samples, visible)
        tag = f"encoders off by {deg:g} deg, {mm:g} mm"
        emit("perturbed_rms_mm", round(a["rms"], 4), "mm", "same merge without ICP", round(b["rms"], 4), tag)
        emit("perturbed_p99_mm", round(a["p99"], 4), "mm", "same merge without ICP", round(b["p99"], 4), tag)
        emit("perturbed_coverage_visible_0.5mm", round(a["coverage"], 4), "fraction", "same merge without ICP",
             round(b["coverage"], 4), tag)
        emit("perturbed_time_merge_s", round(t_icp, 2), "s", note=tag)
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
