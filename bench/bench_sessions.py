"""Benchmark of a scan session run through the service against the same session run by the
library directly (the peer: `reconstruction.session.run_scan` on the same rig description).

Both scan the same procedural figure with the same plan, patterns and seed; the service run
goes through `api.embedded.EmbeddedService` and `ScanrigClient` (create, follow the SSE
stream, fetch the cloud artefact), so its extra time is what the API, the rig lease, the
progress stream and storing the cloud cost. Figures: wall time of each, and the merged point
counts (which must agree: the same views are captured and merged).

Run: ``.venv/bin/python bench/bench_sessions.py [--plan 4@30] [--scale 0.5] [--hdr weights]``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.report import emit  # noqa: E402

PEER = "reconstruction.session.run_scan (library, no service)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plan", default="4@30")
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--hdr", default=None)
    ap.add_argument("--pose", default="walk")
    a = ap.parse_args()

    import open3d as o3d

    from api.client import ScanrigClient
    from api.embedded import EmbeddedService
    from api.rig_control import RigControl
    from api.settings import Settings
    from reconstruction.patterns import PatternSet
    from reconstruction.session import ScanPlan, run_scan
    from rig.config import HeadConfig, RigDescription, SimSceneConfig
    from rig.rig import Rig

    period = max(4, int(round(8 * a.scale)) * 2)
    tmp = Path(tempfile.mkdtemp(prefix="bench-sessions-"))

    # Peer: the library on a rig description that already holds the figure.
    desc = RigDescription(head=HeadConfig(resolution_scale=a.scale),
                          sim=SimSceneConfig(figure=f"humanoid:{a.pose}", print_markers=True))
    w, h = desc.head.geometry().projector.size
    t = time.perf_counter()
    session = run_scan(tmp / "direct", desc, ScanPlan.parse(a.plan, hdr=a.hdr,
                                                            patterns=PatternSet(width=w, height=h, period_px=period)))
    t_direct = time.perf_counter() - t
    n_direct = len(o3d.io.read_point_cloud(str(session.directory / "cloud.ply")).points)

    # Ours: the service, the figure placed by the session.
    bare = RigDescription(head=HeadConfig(resolution_scale=a.scale), sim=SimSceneConfig(print_markers=True))
    rig = RigControl(Rig.from_description(bare))
    with EmbeddedService(Settings(data_dir=tmp / "service", workers=0), rig) as url, ScanrigClient(url) as c:
        t = time.perf_counter()
        s = c.create_session(a.plan, hdr=a.hdr, figure=f"humanoid:{a.pose}",
                             sim_figure={"body": "humanoid", "pose": a.pose}, patterns={"period_px": period})
        for _ in c.session_events(s["id"]):
            pass
        final = c.session(s["id"])
        c.download(final["cloud"], tmp / "service.ply")
        t_service = time.perf_counter() - t
    n_service = len(o3d.io.read_point_cloud(str(tmp / "service.ply")).points)
    label = f"[plan {a.plan}, scale {a.scale}, hdr {a.hdr}]"
    emit(f"session wall time through the service {label}", round(t_service, 2), "s", PEER, round(t_direct, 2))
    emit(f"merged points through the service {label}", n_service, "count", PEER, n_direct)


if __name__ == "__main__":
    main()
