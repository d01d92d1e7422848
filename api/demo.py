"""The end-to-end demo on the simulated rig, every stage through the scanrig service:
scan → skeleton → match → union and joints → animation transfer.

An embedded service (`api.embedded.EmbeddedService`: the REST API on a loopback port and its
Huey workers over SQLite, as ``scanrig serve`` runs them) drives an all-simulated rig
(projector, camera, turntable and arm over one ray-cast world, the coded marker field printed
on the table). The demo is only a client of it (`api.client.ScanrigClient`), as a lab UI is:

1. for each pose of a procedural humanoid, a scan session (``POST /sessions``) places the
   figure on the simulated turntable, captures the plan (default 12 × 2 viewpoints, HDR by
   projector weight maps), poses each view by the marker field and merges the views into a
   cloud artefact; a bar follows the session's server-sent events;
2. one skeleton job per cloud (``POST /jobs`` kind ``skeleton``), run by the workers side by
   side, a bar per job;
3. a match job between the first two skeletons, and a joints job over all of them (union
   skeleton, joints);
4. a real BVH clip from ``shared/data/bvh`` uploaded as an animation artefact and transferred
   onto the first pose's skeleton twice: as BVH, and as a skinned glTF binary over a mesh of
   the first pose's cloud.

Every result is downloaded into the output directory, drawn as a PNG, and measured against
the simulator's ground truth in ``report.md`` / ``report.json``::

    DIR/service/            the service's data dir (artefacts, job table, sessions)
    DIR/POSE/truth/         the figure's ground truth (mesh, skeleton, joints)
    DIR/POSE/cloud.ply      merged scan, and cloud.png
    DIR/POSE/skeleton.json  extracted skeleton, and skeleton.png over the cloud
    DIR/match.json, joints.json, joints.png, animation.bvh, animated.glb
    DIR/report.md, report.json
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

DEFAULT_BVH = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh" / "131_03.bvh"
TRUE_JOINTS = ["neck", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_hip", "r_hip",
               "l_knee", "r_knee"]


class DemoError(RuntimeError):
    """A stage of the demo failed; the message names the stage, the job or session, and why."""


@dataclass
class DemoPlan:
    """What the demo does; the defaults take a few minutes on 2 cores.

    Attributes
    ----------
    poses : procedural humanoid poses (`sim.figures`), one scan session each.
    scan_plan : viewpoint plan as ``scanrig scan --plan`` takes it (``"12x2"``).
    hdr : ``"weights"`` (projector weight maps), ``"exposures"`` or None.
    resolution_scale : camera and projector resolution, as a fraction of the full head's.
    skeleton_points : each cloud is subsampled to this many points for its skeleton job.
    bvh : the animation transferred onto the first pose's skeleton.
    seconds : length of the transferred clip, s.
    workers : job worker threads of the embedded service.
    seed : noise of the simulated camera and the subsampling.
    """

    poses: tuple[str, ...] = ("walk", "wave", "crouch")
    scan_plan: str = "12x2"
    hdr: str | None = "weights"
    resolution_scale: float = 0.5
    skeleton_points: int = 20000
    bvh: Path = DEFAULT_BVH
    seconds: float = 4.0
    workers: int = 2
    seed: int = 0
    body: str = field(default="humanoid", init=False)


# -- ground truth ---------------------------------------------------------------------------------

def _surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the mesh, mm."""
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _bone_distance(points: np.ndarray, joints: np.ndarray, bones: list[tuple[int, int]]) -> np.ndarray:
    """(N,) distance of each point to the nearest true bone segment, mm."""
    a, b = joints[[p for p, _ in bones]], joints[[c for _, c in bones]]
    ab = b - a
    t = np.clip(np.einsum("nbk,bk->nb", points[:, None] - a[None], ab) / np.maximum((ab ** 2).sum(1), 1e-12), 0, 1)
    return np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(axis=1)


def _cloud_figures(cloud: np.ndarray, fig, rng: np.random.Generator) -> dict[str, float]:
    from scipy.spatial import cKDTree

    dist = _surface_distance(cloud, fig.vertices, fig.faces)
    truth = fig.vertices[rng.choice(len(fig.vertices), min(20000, len(fig.vertices)), replace=False)]
    cover, _ = cKDTree(cloud).query(truth)
    return {"cloud_to_surface_rms_mm": float(np.sqrt(np.mean(dist ** 2))),
            "cloud_to_surface_p99_mm": float(np.percentile(dist, 99)),
            "surface_within_0.5mm": float((cover < 0.5).mean()),
            "surface_within_1mm": float((cover < 1.0).mean())}


def _skeleton_figures(skel, fig) -> dict[str, Any]:
    err = 100.0 * _bone_distance(skel.nodes, fig.joints, fig.bones) / fig.height_mm
    return {"skeleton_nodes": int(len(skel.nodes)), "skeleton_ends": int(len(skel.ends())),
            "skeleton_cycles": int(skel.cycle_count()),
            "node_to_bone_mean_pct": round(float(err.mean()), 3),
            "node_to_bone_p95_pct": round(float(np.percentile(err, 95)), 3)}


def _joint_figures(doc: dict, fig, height_mm: float) -> dict[str, Any]:
    """Detected joints (in the union's reference pose, which is `fig`'s) against the true ones,
    within 3 % of `height_mm`, the figure's rest-pose height (as bench/bench_joints.py
    measures: a crouch's own height would make the tolerance a pose's accident)."""
    xyz = np.array([j["xyz"] for j in doc["joints"]], np.float64).reshape(-1, 3)
    truth = np.array([fig.joints[fig.joint_names.index(n)] for n in TRUE_JOINTS])
    tol = 0.03 * height_mm
    d = (np.linalg.norm(truth[:, None] - xyz[None], axis=2) if len(xyz)
         else np.full((len(truth), 1), np.inf))
    d_any = (np.linalg.norm(fig.joints[:, None] - xyz[None], axis=2).min(axis=0) if len(xyz)
             else np.zeros(0))
    return {"detected": int(len(xyz)), "true_found_within_3pct": float((d.min(axis=1) < tol).mean()),
            "false": int((d.min(axis=0) >= tol).sum()) if len(xyz) else 0,
            "away_from_any_figure_joint": int((d_any >= tol).sum()),
            "distance_pct_of_height": {n: round(100 * float(x) / height_mm, 1)
                                       for n, x in zip(TRUE_JOINTS, d.min(axis=1))}}


# -- previews ---------------------------------------------------------------------------------------

def _joints_preview(doc: dict, path: Path) -> None:
    """The union skeleton's shared nodes with the joints as red discs."""
    from skeleton.model import Skeleton
    from skeleton.preview import render_preview

    union = doc["union_skeleton"]
    keep = np.array([n["shared"] for n in union["nodes"]])
    index = np.cumsum(keep) - 1
    nodes = np.array([n["xyz"] for n, k in zip(union["nodes"], keep) if k], np.float64)
    edges = np.array([(index[a], index[b]) for a, b in union["edges"] if keep[a] and keep[b]], np.int64)
    skel = Skeleton(nodes=nodes, edges=edges.reshape(-1, 2), root=int(index[union["root"]]) if keep[union["root"]] else 0)
    render_preview(nodes, skel, path, highlight=np.array([j["xyz"] for j in doc["joints"]]).reshape(-1, 3))


# -- the demo ---------------------------------------------------------------------------------------

def _rig_description(plan: DemoPlan):
    from rig.config import HeadConfig, RigDescription, SimSceneConfig
    return RigDescription(head=HeadConfig(resolution_scale=plan.resolution_scale),
                          sim=SimSceneConfig(seed=plan.seed, print_markers=True))


def run_demo(out_dir: str | Path, plan: DemoPlan = DemoPlan(),
             say: Callable[[str], None] = print) -> dict:
    """Run the demo into `out_dir` through an embedded service; returns the figures also
    written to ``report.json``.

    Raises
    ------
    DemoError
        A session or job did not succeed (the message says which and why); what was done
        so far stays in `out_dir`.
    """
    import open3d as o3d

    from api.client import ScanrigClient
    from api.embedded import EmbeddedService
    from api.progress import follow_jobs, follow_session
    from api.rig_control import RigControl
    from api.settings import Settings
    from reconstruction.cloud_preview import save_preview
    from rig.rig import Rig
    from sim.figures import make_figure
    from skeleton.model import Skeleton
    from skeleton.preview import render_preview

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(plan.seed)
    t_start = time.perf_counter()
    report: dict[str, Any] = {"plan": {"poses": list(plan.poses), "scan_plan": plan.scan_plan, "hdr": plan.hdr,
                                       "resolution_scale": plan.resolution_scale,
                                       "skeleton_points": plan.skeleton_points}, "poses": {}}
    settings = Settings(data_dir=out / "service", workers=plan.workers)
    rig = RigControl(Rig.from_description(_rig_description(plan)), settings.rig_stop_timeout_s)
    figures = {pose: make_figure(plan.body, pose) for pose in plan.poses}
    with EmbeddedService(settings, rig) as url, ScanrigClient(url, client_name="demo", timeout_s=120) as c:
        say(f"scanrig service at {url} (data in {settings.data_dir})")

        # 1. One scan session per pose; the rig serves one session at a time.
        cloud_ids: dict[str, str] = {}
        points: dict[str, np.ndarray] = {}  # the merged clouds, world frame, mm
        # The phase period scales with the projector (16 px at full resolution), even, >= 4.
        period_px = max(4, int(round(8 * plan.resolution_scale)) * 2)
        for pose in plan.poses:
            figures[pose].save(out / pose / "truth")
            t0 = time.perf_counter()
            s = c.create_session(plan=plan.scan_plan, hdr=plan.hdr, figure=f"{plan.body}:{pose}",
                                 sim_figure={"body": plan.body, "pose": pose, "seed": plan.seed},
                                 patterns={"period_px": period_px})
            final = follow_session(c, s["id"], f"scan {pose}")
            if final["state"] != "done" or not final.get("cloud"):
                raise DemoError(f"scan session {s['id']} ({pose}) ended {final['state']}: {final.get('reason')}")
            cloud_ids[pose] = final["cloud"]
            c.download(final["cloud"], out / pose / "cloud.ply")
            pcd = o3d.io.read_point_cloud(str(out / pose / "cloud.ply"))
            cloud = points[pose] = np.asarray(pcd.points)
            save_preview(out / pose / "cloud.png", cloud, np.asarray(pcd.normals))
            sources = [v.get("pose_source") for v in final["views"]]
            report["poses"][pose] = {"session": s["id"], "scan_seconds": round(time.perf_counter() - t0, 1),
                                     "points": int(len(cloud)), "views": len(sources),
                                     "views_posed_by_markers": int(sum(src == "markers" for src in sources)),
                                     **_cloud_figures(cloud, figures[pose], rng)}

        # 2. Skeleton jobs, side by side on the workers.
        t0 = time.perf_counter()
        jobs = {f"skeleton {pose}": c.submit("skeleton", cloud=cloud_ids[pose], max_points=plan.skeleton_points,
                                             seed=plan.seed)["id"] for pose in plan.poses}
        done = follow_jobs(c, jobs)
        skeleton_ids = {pose: done[f"skeleton {pose}"]["result"] for pose in plan.poses}
        for pose in plan.poses:
            path = c.download(skeleton_ids[pose], out / pose / "skeleton.json")
            skel = Skeleton.from_json(json.loads(path.read_text()), source=str(path))
            render_preview(points[pose], skel, out / pose / "skeleton.png")
            report["poses"][pose].update(_skeleton_figures(skel, figures[pose]))
        report["skeleton_jobs_seconds"] = round(time.perf_counter() - t0, 1)

        # 3. Match (first two poses) and joints (all poses).
        t0 = time.perf_counter()
        ids = [skeleton_ids[p] for p in plan.poses]
        jobs = {"match": c.submit("match", skeleton_a=ids[0], skeleton_b=ids[1])["id"],
                "joints": c.submit("joints", skeletons=ids)["id"]}
        done = follow_jobs(c, jobs)
        match = json.loads(c.download(done["match"]["result"], out / "match.json").read_text())
        joints = json.loads(c.download(done["joints"]["result"], out / "joints.json").read_text())
        _joints_preview(joints, out / "joints.png")
        # The union is embedded in its reference pose (the skeleton with the fewest nodes).
        ref_id = c.artefact(done["joints"]["result"])["meta"]["reference_skeleton"]
        reference = next(p for p in plan.poses if skeleton_ids[p] == ref_id)
        report["match"] = {"poses": list(plan.poses[:2]), "error": round(match["error"], 2),
                           "geometry_mm": round(match["geometry_mm"], 1), "node_pairs": len(match["node_pairs"]),
                           "branch_pairs": len(match["branch_pairs"]), "unmatched": len(match["unmatched_a"])}
        rest_height = make_figure(plan.body, "rest").height_mm
        report["joints"] = {"reference_pose": reference, **_joint_figures(joints, figures[reference], rest_height)}
        report["match_joints_seconds"] = round(time.perf_counter() - t0, 1)

        # 4. A real BVH onto the first pose's skeleton: as BVH, and skinned over its scan as .glb.
        t0 = time.perf_counter()
        anim = c.upload_animation(plan.bvh)
        target = dict(animation=anim["id"], target=skeleton_ids[plan.poses[0]], max_seconds=plan.seconds,
                      fps=30.0)
        jobs = {"transfer bvh": c.submit("transfer", format="bvh", **target)["id"],
                "transfer glb": c.submit("transfer", format="glb", cloud=cloud_ids[plan.poses[0]], **target)["id"]}
        done = follow_jobs(c, jobs)
        c.download(done["transfer bvh"]["result"], out / "animation.bvh")
        c.download(done["transfer glb"]["result"], out / "animated.glb")
        meta = c.artefact(done["transfer glb"]["result"])["meta"]
        report["transfer"] = {"bvh": plan.bvh.name, "seconds": round(time.perf_counter() - t0, 1),
                              **{k: meta[k] for k in ("frames", "fps", "driven_bones", "target_nodes",
                                                      "vertices", "triangles")}}
    report["seconds"] = round(time.perf_counter() - t_start, 1)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "report.md").write_text(_markdown(report))
    say(f"done in {report['seconds']} s: {out / 'report.md'}")
    return report


def _markdown(r: dict) -> str:
    p = r["plan"]
    lines = ["# scanrig demo report", "",
             f"Simulated rig driven through the embedded scanrig service: plan {p['scan_plan']} per pose, "
             f"HDR {p['hdr'] or 'off'}, camera and projector at {p['resolution_scale']}× their full resolution. "
             "Views posed by the marker field (encoders where it is not seen), merged by ICP and a pose graph; "
             f"skeletons from {p['skeleton_points']} points of each cloud. All figures against the simulator's "
             f"ground truth. Whole run {r['seconds']} s.",
             "", "## Scans and skeletons", "",
             "| pose | points | views posed by markers | cloud→surface RMS (mm) | p99 (mm) | surface within 0.5 / 1 mm "
             "| skeleton ends | cycles | node→bone mean / p95 (% height) | scan (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for pose, q in r["poses"].items():
        lines.append(f"| {pose} | {q['points']} | {q['views_posed_by_markers']}/{q['views']} | "
                     f"{q['cloud_to_surface_rms_mm']:.3f} | {q['cloud_to_surface_p99_mm']:.3f} | "
                     f"{q['surface_within_0.5mm']:.1%} / {q['surface_within_1mm']:.1%} | {q['skeleton_ends']} | "
                     f"{q['skeleton_cycles']} | {q['node_to_bone_mean_pct']} / {q['node_to_bone_p95_pct']} | "
                     f"{q['scan_seconds']} |")
    lines += ["", f"Skeleton jobs: {r['skeleton_jobs_seconds']} s for all poses.", ""]
    m, j = r["match"], r["joints"]
    lines += ["## Matching and joints", "",
              f"Match {m['poses'][0]} → {m['poses'][1]} (Algorithm 1): {m['node_pairs']} key nodes (branch nodes and ends) and "
              f"{m['branch_pairs']} topological branches paired, {m['unmatched']} left unmatched; error "
              f"{m['error']} % (Algorithm 4), matched key nodes {m['geometry_mm']} mm apart on average after centring.", "",
              f"{j['detected']} joints detected on the union skeleton (reference pose {j['reference_pose']}); "
              f"{j['true_found_within_3pct']:.0%} of the 9 true joints within 3 % of the rest-pose height; {j['false']} "
              f"detections away from those 9, {j['away_from_any_figure_joint']} away from any joint of the figure "
              f"({r['match_joints_seconds']} s).", "",
              "| joint | distance to nearest detection (% of rest-pose height) |", "|---|---|"]
    lines += [f"| {n} | {v} |" for n, v in j["distance_pct_of_height"].items()]
    t = r["transfer"]
    lines += ["", "## Animation", "",
              f"{t['bvh']} ({t['frames']} frames at {t['fps']:.0f} fps) onto the {r['plan']['poses'][0]} skeleton "
              f"({t['target_nodes']} nodes, {t['driven_bones']} bones driven), skinned over a Poisson mesh of its "
              f"scan ({t['vertices']} vertices, {t['triangles']} triangles): `animation.bvh`, `animated.glb` "
              f"({t['seconds']} s).", ""]
    return "\n".join(lines)
