"""The `scanrig` command line.

Every stage can be run alone from here. Heavy imports happen inside each command so that
`scanrig --help` and the rig commands start fast. Errors print one line and exit non-zero.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Callable

EXIT_FAILURE = 1


# -- rig ------------------------------------------------------------------------------------

def _open_rig(config: str):
    from rig.config import RigDescription
    from rig.rig import Rig
    return Rig.from_description(RigDescription.load(config))


def cmd_rig(args: argparse.Namespace) -> int:
    from dataclasses import asdict
    with _open_rig(args.config) as rig:
        if args.action == "status":
            out = {name: asdict(s) for name, s in rig.status().items()}
        elif args.action == "home":
            out = rig.home()
        else:
            if args.turntable is None and args.elevation is None:
                raise ValueError("rig move needs --turntable DEG and/or --elevation DEG")
            out = rig.move_to(args.turntable, args.elevation)
    print(json.dumps(out, default=str))
    return 0


# -- sim ------------------------------------------------------------------------------------

def cmd_sim_figure(args: argparse.Namespace) -> int:
    from sim.figures import list_bodies, make_figure
    if args.list:
        print(json.dumps(list_bodies()))
        return 0
    if not args.out:
        raise ValueError("sim figure needs --out DIR (or --list)")
    fig = make_figure(args.body, args.pose)
    fig.save(Path(args.out))
    print(json.dumps({"out": args.out, "vertices": len(fig.vertices), "faces": len(fig.faces),
                      "joints": len(fig.joint_names), "height_mm": round(fig.height_mm, 2)}))
    return 0


def cmd_sim_render(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np
    from rig.config import HeadConfig
    from sim.render import RenderSettings, cast_view, render
    from sim.scene import Scene

    head = HeadConfig(resolution_scale=args.scale).geometry()
    scene = Scene.from_mesh_file(args.mesh)
    view = cast_view(scene, head, args.turntable, args.elevation)
    if args.pattern:
        pattern = cv2.imread(args.pattern, cv2.IMREAD_GRAYSCALE)
        if pattern is None:
            raise ValueError(f"--pattern {args.pattern}: not a readable image")
        w, h = head.projector.size
        if pattern.shape != (h, w):
            pattern = cv2.resize(pattern, (w, h), interpolation=cv2.INTER_NEAREST)
    else:
        pattern = np.full(head.projector.size[::-1], 255, np.uint8)
    settings = RenderSettings(exposure_ms=args.exposure, noise=not args.no_noise)
    image = render(view, pattern, settings, np.random.default_rng(args.seed))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(args.out, image):
        raise OSError(f"cannot write {args.out}")
    print(json.dumps({"out": args.out, "size": list(image.shape[::-1]),
                      "object_pixels": int(view.mask.sum())}))
    return 0



# -- reconstruction -------------------------------------------------------------------------

def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 1024x768") from None
    return w, h


def cmd_decode(args: argparse.Namespace) -> int:
    from reconstruction.acquisition import decode_view
    from reconstruction.calibration import load_view
    from reconstruction.decode import save_previews
    from reconstruction.stack import load_stack

    stack_dir = Path(args.stack)
    if (stack_dir / "stack.json").exists():
        stack = load_stack(stack_dir)
        if args.layout and args.layout != stack.layout_name:
            raise ValueError(f"{stack_dir}: the stack says layout {stack.layout_name!r}, "
                             f"--layout says {args.layout!r}")
        corr = decode_view(stack)
    elif args.layout == "opencv-graycode":
        if not args.projector:
            raise ValueError("an OpenCV Gray-code folder needs --projector WIDTHxHEIGHT")
        corr = load_view(stack_dir, "opencv-graycode", _size(args.projector)).correspondence
    else:
        raise ValueError(f"{stack_dir}: no stack.json; for a folder of OpenCV Gray-code PNGs "
                         f"give --layout opencv-graycode --projector WxH")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    corr.save(out / "correspondence.npz")
    save_previews(corr, out)
    print(json.dumps({"out": str(out), "decoded_fraction": float(corr.mask.mean()),
                      "decoded_pixels": int(corr.mask.sum())}))
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from reconstruction.calibration import calibrate_from_dirs
    calib = calibrate_from_dirs(args.captures, args.layout, _size(args.projector), args.board)
    calib.save(args.out)
    summary = calib.summary()
    print(json.dumps({"out": args.out, **{k: summary[k] for k in ("camera_rms", "projector_rms", "stereo_rms")}}))
    return 0


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from reconstruction.acquisition import reconstruct_view
    from reconstruction.calibration import Calibration
    from reconstruction.stack import load_stack
    stack = load_stack(args.stack)
    calib = Calibration.load(args.calib)
    cloud = reconstruct_view(stack, calib, max_reproj_px=args.max_reproj_px)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    cloud.save_ply(args.out)
    print(json.dumps({"out": args.out, "points": int(len(cloud.points))}))
    return 0


def _scan_description(args: argparse.Namespace):
    from rig.config import HeadConfig, RigDescription, SimSceneConfig
    if args.rig != "sim":
        if args.mesh or args.figure:
            raise ValueError("--mesh / --figure put an object on a simulated rig: use --rig sim")
        return RigDescription.load(args.rig)
    if bool(args.mesh) == bool(args.figure):
        raise ValueError("a simulated scan needs exactly one of --mesh PATH or --figure BODY:POSE")
    return RigDescription(head=HeadConfig(resolution_scale=args.scale),
                          sim=SimSceneConfig(mesh=args.mesh, figure=args.figure, print_markers=args.markers))


def cmd_scan(args: argparse.Namespace) -> int:
    from reconstruction.session import ScanPlan, progress_bar, resume_scan, run_scan
    progress, close = progress_bar()
    try:
        if args.what:
            if args.what[0] != "resume" or len(args.what) != 2:
                raise ValueError("usage: scanrig scan resume DIR, or scanrig scan --rig ... --out DIR")
            out = args.what[1]
            session = resume_scan(out, progress=progress)
        else:
            if not args.out:
                raise ValueError("scanrig scan needs --out DIR")
            out = args.out
            plan = ScanPlan.parse(args.plan, hdr="weights" if args.hdr else None)
            session = run_scan(out, _scan_description(args), plan, progress=progress)
    finally:
        close()
    print(json.dumps({"out": str(out), "state": session.state,
                      "views_done": len(session.views) - len(session.missing()),
                      "cloud": str(Path(out) / "cloud.ply")}))
    return 0


def cmd_markers(args: argparse.Namespace) -> int:
    from rig.markers import standard_field, write_field_svg
    field = standard_field()
    write_field_svg(args.out, field)
    print(json.dumps({"out": args.out, "circles": len(field.codes)}))
    return 0


# -- skeletons ------------------------------------------------------------------------------

def _read_cloud(path: str):
    import numpy as np
    import open3d as o3d
    if not Path(path).is_file():
        raise ValueError(f"{path}: no such file")
    pcd = o3d.io.read_point_cloud(path)
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise ValueError(f"{path}: no points read (not a point-cloud PLY?)")
    return pts


def _skeleton_of(path: str, k: int | None = None):
    """A skeleton from a skeleton JSON, or extracted from a point-cloud PLY."""
    from skeleton.extract import extract_skeleton
    from skeleton.model import Skeleton
    if path.lower().endswith(".json"):
        return Skeleton.load(path)
    return extract_skeleton(_read_cloud(path), k)


def cmd_skeleton(args: argparse.Namespace) -> int:
    from skeleton.extract import run_extraction
    from skeleton.preview import render_preview
    pts = _read_cloud(args.cloud)
    result = run_extraction(pts, args.k, components=args.components, fill_holes=args.fill_holes)
    skel = result.skeleton
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    skel.save(args.out)
    if args.preview:
        render_preview(pts, skel, args.preview)
    print(json.dumps({"out": args.out, "nodes": len(skel.nodes), "ends": len(skel.ends()),
                      "branch_nodes": len(skel.branch_nodes()), "cycles": skel.cycle_count(),
                      "filled": result.filled, "seconds": round(result.timings["total"], 2)}))
    return 0


def cmd_match(args: argparse.Namespace) -> int:
    from skeleton.matching import match_skeletons
    from skeleton.model import Skeleton
    a, b = Skeleton.load(args.a), Skeleton.load(args.b)
    m = match_skeletons(a.nodes, a.edges, b.nodes, b.edges)
    m.save(args.out)
    print(json.dumps({"out": args.out, "error": float(m.best.error), "geometry_mm": float(m.best.geometry),
                      "node_pairs": len(m.node_pairs()), "alternatives": len(m.solutions) - 1}))
    return 0


def cmd_joints(args: argparse.Namespace) -> int:
    from skeleton.joints import detect_joints
    from skeleton.union import union_skeleton
    skels = [_skeleton_of(p) for p in args.inputs]
    union = union_skeleton([(s.nodes, s.edges) for s in skels])
    joints = detect_joints(union, threshold_deg=args.threshold)
    joints.save(args.out)
    if args.preview:
        from skeleton.preview import render_joints_preview
        render_joints_preview(joints, args.preview)
    print(json.dumps({"out": args.out, "joints": len(joints.nodes),
                      "by_symmetry": int(joints.by_symmetry.sum())}))
    return 0


def cmd_transfer(args: argparse.Namespace) -> int:
    from skeleton.retarget import run_transfer
    report = run_transfer(args.animation, args.target, args.out, clip=args.clip,
                          source_skeleton=args.source_skeleton, mesh=args.mesh,
                          weights=args.weights, unit_mm=args.unit_mm)
    print(json.dumps(report))
    return 0


# -- service ------------------------------------------------------------------------------

def cmd_serve(args: argparse.Namespace) -> int:
    from api.server import serve
    serve(args.host, args.port, args.data, args.redis, args.workers)
    return 0


def cmd_jobs(args: argparse.Namespace) -> int:
    import httpx
    from api.client import ScanrigClient
    if args.action != "list" and not args.id:
        raise ValueError(f"jobs {args.action} needs a job id")
    client = ScanrigClient(args.url, token=args.token)
    try:
        if args.action == "list":
            out = client.jobs(kind=args.kind, state=args.state, limit=args.limit, offset=args.offset)
        elif args.action == "show":
            out = client.job(args.id)
        else:
            out = client.cancel(args.id)
    except httpx.TransportError as e:
        raise OSError(f"cannot reach the service at {args.url}: {e}") from None
    print(json.dumps(out, default=str))
    return 0


def cmd_sessions(args: argparse.Namespace) -> int:
    """Scan sessions of a running service (the rig is the service's while it runs)."""
    import httpx
    from api.client import ScanrigClient
    from api.progress import follow_session
    if args.action not in ("list", "start") and not args.id:
        raise ValueError(f"sessions {args.action} needs a session id")
    client = ScanrigClient(args.url, token=args.token, client_name=args.client)
    try:
        if args.action == "list":
            out = client.sessions(state=args.state, limit=args.limit, offset=args.offset)
        elif args.action == "show":
            out = client.session(args.id)
        elif args.action == "cancel":
            out = client.cancel_session(args.id)
        elif args.action == "download":
            if not args.out:
                raise ValueError("sessions download needs --out FILE")
            out = {"written": str(client.download_session(args.id, args.out, what=args.what))}
        else:
            if args.action == "start":
                sim = None
                if args.sim_figure:
                    body, _, pose = args.sim_figure.partition(":")
                    sim = {"body": body, **({"pose": pose} if pose else {})}
                s = client.create_session(args.plan, hdr=args.hdr, figure=args.figure or args.sim_figure,
                                          sim_figure=sim)
            else:
                s = client.resume_session(args.id)
            out = follow_session(client, s["id"], f"session {s['id'][:8]}") if args.follow else s
    except httpx.TransportError as e:
        raise OSError(f"cannot reach the service at {args.url}: {e}") from None
    print(json.dumps(out, default=str))
    return 0 if args.action not in ("start", "resume") or not args.follow or out["state"] == "done" else EXIT_FAILURE


# -- demo -------------------------------------------------------------------------------

def cmd_demo(args: argparse.Namespace) -> int:
    from api.demo import DemoPlan, run_demo
    plan = DemoPlan()
    if args.quick:
        plan = DemoPlan(poses=("tpose", "walk"), scan_plan="4@30", hdr=None, resolution_scale=0.25,
                        skeleton_points=8000, seconds=1.0)
    overrides = {k: v for k, v in {"poses": tuple(args.poses.split(",")) if args.poses else None,
                                   "scan_plan": args.plan}.items() if v is not None}
    if args.hdr is not None:
        overrides["hdr"] = None if args.hdr == "off" else args.hdr
    plan = dataclasses.replace(plan, **overrides)
    report = run_demo(args.out, plan, say=lambda msg: print(msg, flush=True))
    print(json.dumps({"out": args.out, "seconds": report["seconds"],
                      "joints_found": report["joints"]["true_found_within_3pct"],
                      "false_joints": report["joints"]["false"]}))
    return 0


# -- parser ---------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scanrig", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("rig", help="talk to the rig's devices")
    r.add_argument("action", choices=["status", "home", "move"])
    r.add_argument("--config", required=True, help="rig.toml")
    r.add_argument("--turntable", type=float, help="target, degrees")
    r.add_argument("--elevation", type=float, help="target arm elevation, degrees")
    r.set_defaults(run=cmd_rig)

    s = sub.add_parser("sim", help="the simulator").add_subparsers(dest="sim_command", required=True)
    f = s.add_parser("figure", help="write a procedural figure with its ground truth")
    f.add_argument("--body", default="humanoid")
    f.add_argument("--pose", default="rest")
    f.add_argument("--out")
    f.add_argument("--list", action="store_true", help="name the bodies and their poses")
    f.set_defaults(run=cmd_sim_figure)
    v = s.add_parser("render", help="render what the camera sees while the projector shows an image")
    v.add_argument("--mesh", required=True)
    v.add_argument("--turntable", type=float, default=0.0, help="degrees")
    v.add_argument("--elevation", type=float, default=20.0, help="degrees")
    v.add_argument("--pattern", help="projector image (default: full white)")
    v.add_argument("--exposure", type=float, default=10.0, help="ms")
    v.add_argument("--scale", type=float, default=1.0, help="camera/projector resolution scale")
    v.add_argument("--no-noise", action="store_true")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--out", required=True)
    v.set_defaults(run=cmd_sim_render)

    d = sub.add_parser("decode", help="decode a pattern stack to projector coordinates")
    d.add_argument("stack", help="STACK_DIR")
    d.add_argument("--layout", choices=["scanrig", "opencv-graycode"])
    d.add_argument("--projector", help="WIDTHxHEIGHT (OpenCV Gray-code folders)")
    d.add_argument("--out", required=True)
    d.set_defaults(run=cmd_decode)

    c = sub.add_parser("calibrate", help="projector-camera calibration from board captures")
    c.add_argument("captures", nargs="+", help="CAPTURE_DIR, one per board pose")
    c.add_argument("--layout", default="opencv-graycode", choices=["scanrig", "opencv-graycode"])
    c.add_argument("--projector", required=True, help="WIDTHxHEIGHT")
    c.add_argument("--board", default="chessboard:9x7:75", help="chessboard:COLSxROWS:SQUARE_MM")
    c.add_argument("--out", required=True, help="calib.yml (OpenCV FileStorage)")
    c.set_defaults(run=cmd_calibrate)

    t = sub.add_parser("reconstruct", help="triangulate a stack into a point cloud")
    t.add_argument("stack", help="STACK_DIR")
    t.add_argument("--calib", required=True, help="calib.yml")
    t.add_argument("--max-reproj-px", type=float, default=1.0)
    t.add_argument("--out", required=True, help="cloud.ply")
    t.set_defaults(run=cmd_reconstruct)

    k = sub.add_parser("skeleton", help="curve skeleton of a point cloud")
    k.add_argument("cloud", help="CLOUD.ply")
    k.add_argument("--out", required=True, help="SKELETON.json")
    k.add_argument("--k", type=int, help="neighbours (default 0.02 n clamped to [8, 12])")
    k.add_argument("--components", default="largest", choices=["largest", "all", "error"])
    k.add_argument("--fill-holes", action="store_true",
                   help="fill the scan's holes with helper points first (skeleton.holes; off by "
                        "default: it can put shells round thin parts, such as ears)")
    k.add_argument("--preview", help="PNG drawing the skeleton over the cloud")
    k.set_defaults(run=cmd_skeleton)

    m = sub.add_parser("match", help="match two skeletons")
    m.add_argument("a", help="A.json")
    m.add_argument("b", help="B.json")
    m.add_argument("--out", required=True, help="MATCH.json")
    m.set_defaults(run=cmd_match)

    j = sub.add_parser("joints", help="union skeleton and joints from several poses")
    j.add_argument("inputs", nargs="+", help="SKELETON.json or CLOUD.ply, one per pose")
    j.add_argument("--out", required=True, help="JOINTS.json")
    j.add_argument("--threshold", type=float, default=20.0, help="degrees")
    j.add_argument("--preview", help="PNG of the union skeleton with its joints in red")
    j.set_defaults(run=cmd_joints)

    x = sub.add_parser("transfer", help="transfer an animation onto a skeleton")
    x.add_argument("--animation", required=True, help="SRC.bvh or SRC.glb")
    x.add_argument("--clip", help="glTF animation name or index (default the first)")
    x.add_argument("--source-skeleton", help="SRC.json the animation is first carried onto")
    x.add_argument("--target", required=True, help="TARGET.json")
    x.add_argument("--mesh", help="TARGET.ply, for .glb output")
    x.add_argument("--weights", help="SRC.glb whose skin weights are transferred to --mesh")
    x.add_argument("--unit-mm", type=float, help="mm per animation file unit (BVH default 10, glTF 1000)")
    x.add_argument("--out", required=True, help="OUT.bvh or OUT.glb")
    x.set_defaults(run=cmd_transfer)

    sc = sub.add_parser("scan", help="a multi-view scan session (or: scan resume DIR)")
    sc.add_argument("what", nargs="*", help="resume DIR")
    sc.add_argument("--rig", default="sim", help="'sim' or a rig.toml")
    sc.add_argument("--mesh", help="object on the simulated turntable (PLY/OBJ, mm)")
    sc.add_argument("--figure", help="procedural figure BODY:POSE on the simulated turntable")
    sc.add_argument("--plan", default="12x2", help="NxM, N@E1,E2 or tt:el;tt:el;... (degrees)")
    sc.add_argument("--hdr", action="store_true", help="projector weight maps")
    sc.add_argument("--scale", type=float, default=1.0, help="simulated camera/projector resolution scale")
    sc.add_argument("--markers", action="store_true", help="print the marker field on the simulated table")
    sc.add_argument("--out")
    sc.set_defaults(run=cmd_scan)

    mk = sub.add_parser("markers", help="the rig's marker field as a printable SVG")
    mk.add_argument("--out", required=True, help="field.svg")
    mk.set_defaults(run=cmd_markers)

    sv = sub.add_parser("serve", help="the REST service with its job workers")
    sv.add_argument("--host", help="default 127.0.0.1 (any other address turns token auth on)")
    sv.add_argument("--port", type=int, help="default 8000")
    sv.add_argument("--data", help="artefacts, job table and queue (default $SCANRIG_DATA_DIR)")
    sv.add_argument("--redis", help="redis://... to queue through Redis instead of SQLite")
    sv.add_argument("--workers", type=int, help="worker threads in this process (default 2)")
    sv.set_defaults(run=cmd_serve)

    jb = sub.add_parser("jobs", help="jobs of a running service")
    jb.add_argument("action", choices=["list", "show", "cancel"])
    jb.add_argument("id", nargs="?")
    jb.add_argument("--url", default="http://127.0.0.1:8000")
    jb.add_argument("--token", help="bearer token (default $SCANRIG_TOKEN)")
    jb.add_argument("--kind")
    jb.add_argument("--state")
    jb.add_argument("--limit", type=int, default=50)
    jb.add_argument("--offset", type=int, default=0)
    jb.set_defaults(run=cmd_jobs)

    ss = sub.add_parser("sessions", help="scan sessions of a running service")
    ss.add_argument("action", choices=["list", "show", "start", "cancel", "resume", "download"])
    ss.add_argument("id", nargs="?")
    ss.add_argument("--url", default="http://127.0.0.1:8000")
    ss.add_argument("--token", help="bearer token (default $SCANRIG_TOKEN)")
    ss.add_argument("--client", help="who you are, shown to others while your session holds the rig")
    ss.add_argument("--plan", default="12x2", help="start: viewpoint plan, as `scan --plan`")
    ss.add_argument("--hdr", choices=["weights", "exposures"], help="start: HDR mode")
    ss.add_argument("--figure", help="start: what is scanned, for the record")
    ss.add_argument("--sim-figure", help="start, simulated rig only: put BODY[:POSE] on the turntable")
    ss.add_argument("--follow", action="store_true", help="start/resume: show progress until it ends")
    ss.add_argument("--what", choices=["cloud", "preview", "mesh"], default="cloud", help="download: which")
    ss.add_argument("--out", help="download: file to write")
    ss.add_argument("--state")
    ss.add_argument("--limit", type=int, default=50)
    ss.add_argument("--offset", type=int, default=0)
    ss.set_defaults(run=cmd_sessions)

    e = sub.add_parser("demo", help="scan -> skeleton -> joints -> animation on the simulated rig")
    e.add_argument("--out", default="demo-out")
    e.add_argument("--quick", action="store_true", help="two poses, four views, quarter resolution, no HDR")
    e.add_argument("--poses", help="comma-separated humanoid poses (default walk,wave,crouch)")
    e.add_argument("--plan", help="viewpoint plan per pose, as `scan --plan` (default 12x2)")
    e.add_argument("--hdr", choices=["weights", "exposures", "off"], help="HDR mode (default weights)")
    e.set_defaults(run=cmd_demo)
    return p


def _known_errors() -> tuple[type[BaseException], ...]:
    from rig.errors import RigError
    from reconstruction.errors import ReconstructionError
    from skeleton.errors import SkeletonError
    from api.client import ApiClientError
    from api.demo import DemoError
    from api.progress import JobsFailed
    return (RigError, ReconstructionError, SkeletonError, ApiClientError, DemoError, JobsFailed,
            ValueError, OSError)


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        code = run(args)
    except _known_errors() as e:
        print(f"scanrig: {e}", file=sys.stderr)
        code = EXIT_FAILURE
    except KeyboardInterrupt:
        print("scanrig: interrupted", file=sys.stderr)
        code = 130
    raise SystemExit(code)


if __name__ == "__main__":
    main()
