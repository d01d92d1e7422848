"""The end-to-end demo on the simulated rig: scan → skeleton → joints → animation.

For each pose of a procedural humanoid, a scan session drives the simulated rig (projector,
camera, turntable and arm over one ray-cast world, the coded marker field printed on the
table) through a plan of viewpoints; at each one the structured-light stack is captured,
decoded, triangulated and posed by the marker field, and the session merges the views (ICP
and pose graph, table removed, fused). The curve skeleton of each merged cloud is extracted,
the skeletons of all poses give the union skeleton and its joints, and a real BVH clip is
transferred onto the first pose's skeleton and written as BVH and as a skinned glTF binary
over a Poisson mesh of the first scan. Every figure is measured
against the simulator's ground truth and written to ``report.md``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

DEFAULT_BVH = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh" / "131_03.bvh"
TRUE_JOINTS = ["neck", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_hip", "r_hip",
               "l_knee", "r_knee"]


@dataclass
class DemoPlan:
    """What the demo does; the defaults take a few minutes on 2 cores."""

    poses: tuple[str, ...] = ("walk", "wave", "crouch")
    turntable_deg: tuple[float, ...] = tuple(float(a) for a in range(0, 360, 45))
    elevations_deg: tuple[float, ...] = (15.0, 45.0)
    resolution_scale: float = 0.5
    skeleton_points: int = 20000
    bvh: Path = DEFAULT_BVH
    seed: int = 0


def _scan_pose(pose: str, plan: DemoPlan, out: Path, say: Callable[[str], None]):
    """Scan one pose with a scan session on the simulated rig (marker field printed on the
    table, so views are posed by it); returns the figure and the merged cloud."""
    import open3d as o3d

    from reconstruction.patterns import PatternSet
    from reconstruction.session import ScanPlan, Viewpoint, run_scan
    from rig.config import HeadConfig, RigDescription, SimSceneConfig
    from sim.figures import make_figure

    fig = make_figure("humanoid", pose)
    out.mkdir(parents=True, exist_ok=True)
    fig.save(out / "truth")
    desc = RigDescription(head=HeadConfig(resolution_scale=plan.resolution_scale),
                          sim=SimSceneConfig(mesh=str(out / "truth" / "mesh.ply"), seed=plan.seed,
                                             print_markers=True))
    w, h = desc.head.geometry().projector.size
    patterns = PatternSet(width=w, height=h, period_px=max(4, int(round(16 * plan.resolution_scale / 2)) * 2))
    views = [Viewpoint(turntable_deg=t, elevation_deg=e) for e in plan.elevations_deg for t in plan.turntable_deg]
    last = [-1]

    def progress(ev) -> None:
        if ev.stage == "done" and ev.view != last[0]:
            last[0] = ev.view
            say(f"{pose}: view {ev.view + 1}/{ev.n_views} done")

    session = run_scan(out / "session", desc, ScanPlan(viewpoints=views, patterns=patterns), progress=progress)
    sources = [v["pose"]["source"] for v in session.views]
    pcd = o3d.io.read_point_cloud(str(out / "session" / "cloud.ply"))
    return fig, pcd, sources


def _surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def run_demo(out_dir: str | Path, plan: DemoPlan = DemoPlan(),
             say: Callable[[str], None] = print) -> dict:
    """Run the demo into `out_dir`; returns the figures also written to ``report.json``."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    from skeleton.extract import run_extraction
    from skeleton.joints import detect_joints
    from skeleton.preview import render_joints_preview, render_preview
    from skeleton.retarget import load_animation
    from skeleton.skinning import bone_weights
    from skeleton.transfer import transfer_animation
    from skeleton.gltf import write_glb
    from skeleton.union import union_skeleton

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(plan.seed)
    report: dict = {"plan": {"poses": list(plan.poses), "views_per_pose": len(plan.turntable_deg) * len(plan.elevations_deg),
                             "resolution_scale": plan.resolution_scale}, "poses": {}}
    skeletons, figures = [], []
    for pose in plan.poses:
        t0 = time.perf_counter()
        fig, pcd, sources = _scan_pose(pose, plan, out / pose, say)
        t_scan = time.perf_counter() - t0
        cloud = np.asarray(pcd.points)
        dist = _surface_distance(cloud, fig.vertices, fig.faces)
        truth_samples = fig.vertices[rng.choice(len(fig.vertices), min(20000, len(fig.vertices)), replace=False)]
        cover, _ = cKDTree(cloud).query(truth_samples)
        t0 = time.perf_counter()
        sub = cloud[rng.choice(len(cloud), min(plan.skeleton_points, len(cloud)), replace=False)]
        result = run_extraction(sub)
        t_skel = time.perf_counter() - t0
        skel = result.skeleton
        skel.save(out / pose / "skeleton.json")
        render_preview(sub, skel, out / pose / "skeleton.png")
        skeletons.append(skel)
        figures.append(fig)
        report["poses"][pose] = {
            "scan_seconds": round(t_scan, 1), "points": int(len(cloud)),
            "views_posed_by_markers": int(sum(src == "markers" for src in sources)), "views": len(sources),
            "cloud_to_surface_rms_mm": float(np.sqrt(np.mean(dist ** 2))),
            "cloud_to_surface_p99_mm": float(np.percentile(dist, 99)),
            "surface_within_0.5mm": float((cover < 0.5).mean()),
            "surface_within_1mm": float((cover < 1.0).mean()),
            "skeleton_seconds": round(t_skel, 1), "skeleton_nodes": int(len(skel.nodes)),
            "skeleton_ends": int(len(skel.ends())), "skeleton_cycles": int(skel.cycle_count()),
        }
        say(f"{pose}: {len(cloud)} points, skeleton with {len(skel.ends())} ends")

    union = union_skeleton([(s.nodes, s.edges) for s in skeletons])
    joints = detect_joints(union)
    joints.save(out / "joints.json")
    render_joints_preview(joints, out / "joints.png")
    ref = figures[union.reference]
    truth = np.array([ref.joints[ref.joint_names.index(n)] for n in TRUE_JOINTS])
    d = np.linalg.norm(truth[:, None] - joints.xyz()[None], axis=2) if len(joints.nodes) else np.full((len(truth), 1), np.inf)
    tol = 0.03 * ref.height_mm
    report["joints"] = {"detected": int(len(joints.nodes)),
                        "true_found_within_3pct": float((d.min(axis=1) < tol).mean()),
                        "false": int((d.min(axis=0) >= tol).sum()),
                        "distance_pct_of_height": {n: round(100 * float(x) / ref.height_mm, 1)
                                                   for n, x in zip(TRUE_JOINTS, d.min(axis=1))}}
    say(f"joints: {len(joints.nodes)} detected, {report['joints']['true_found_within_3pct']:.0%} of the true ones found")

    # Animation: a real BVH onto the first pose's skeleton, skinned over a Poisson mesh.
    t0 = time.perf_counter()
    anim = load_animation(plan.bvh)
    anim = anim.resample(np.arange(anim.times[0], min(anim.times[-1], 4.0), 1 / 30))
    first = skeletons[0]
    res = transfer_animation(anim, first.nodes, first.edges)
    res.save_bvh(out / "animation.bvh")
    pcd = o3d.io.read_point_cloud(str(out / plan.poses[0] / "session" / "cloud.ply"))
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=8)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, 0.02))
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    bones = np.flatnonzero(res.parents >= 0)
    idx, w = bone_weights(v, res.rest[res.parents[bones]], res.rest[bones])
    rig_joints, carrier = res.joint_rig()
    write_glb(out / "animated.glb", rig_joints, v, f, carrier[bones[idx]], w)
    report["transfer"] = {"bvh": plan.bvh.name, "frames": int(len(res.times)),
                          "driven_bones": int((res.source_joint >= 0).sum()),
                          "target_nodes": int(len(res.rest)), "mesh_triangles": int(len(f)),
                          "seconds": round(time.perf_counter() - t0, 1)}
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "report.md").write_text(_markdown(report))
    say(f"done: {out / 'report.md'}")
    return report


def _markdown(r: dict) -> str:
    lines = ["# scanrig demo report", "",
             f"Simulated rig, {r['plan']['views_per_pose']} views per pose, camera and projector at "
             f"{r['plan']['resolution_scale']}× their full resolution. Views posed by the marker field "
             "(encoders where it is not seen), merged by ICP and a pose graph. All figures against the "
             "simulator's ground truth.",
             "", "| pose | points | views posed by markers | cloud→surface RMS (mm) | p99 (mm) | surface within 0.5 / 1 mm of a point | skeleton ends | cycles | scan (s) | skeleton (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for pose, p in r["poses"].items():
        lines.append(f"| {pose} | {p['points']} | {p['views_posed_by_markers']}/{p['views']} | {p['cloud_to_surface_rms_mm']:.3f} | {p['cloud_to_surface_p99_mm']:.3f} | "
                     f"{p['surface_within_0.5mm']:.1%} / {p['surface_within_1mm']:.1%} | {p['skeleton_ends']} | {p['skeleton_cycles']} | "
                     f"{p['scan_seconds']} | {p['skeleton_seconds']} |")
    j = r["joints"]
    lines += ["", "## Joints", "",
              f"{j['detected']} detected; {j['true_found_within_3pct']:.0%} of the 9 true joints within 3 % of the height; "
              f"{j['false']} false.", "", "| joint | distance to nearest detection (% of height) |", "|---|---|"]
    lines += [f"| {n} | {v} |" for n, v in j["distance_pct_of_height"].items()]
    t = r["transfer"]
    lines += ["", "## Animation", "",
              f"{t['bvh']}: {t['frames']} frames onto a {t['target_nodes']}-node skeleton ({t['driven_bones']} bones driven), "
              f"skinned over a Poisson mesh of {t['mesh_triangles']} triangles: `animation.bvh`, `animated.glb` ({t['seconds']} s).", ""]
    return "\n".join(lines)
