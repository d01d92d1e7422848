"""Scan sessions on the simulated rig: plans, per-view files, faults, cancel, SIGKILL, resume."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from reconstruction.partial_cloud import load_partial
from reconstruction.session import (SESSION_FILE, ScanCancelled, ScanPlan, ScanSession, SessionError,
                                    progress_bar, resume, resume_scan, run_scan)
from rig.config import HeadConfig, RigDescription, SimSceneConfig
from rig.errors import DeviceTimeout
from rig.rig import Rig
from sim.figures import make_figure

ROOT = Path(__file__).resolve().parents[1]
FRAMES_PER_VIEW = 32            # the default PatternSet at quarter resolution, no HDR


@pytest.fixture(scope="module")
def figure_mesh(tmp_path_factory):
    fig = make_figure("humanoid", "rest", resolution_mm=3)
    d = tmp_path_factory.mktemp("figure")
    fig.save(d)
    return fig, d / "mesh.ply"


def _desc(mesh: Path) -> RigDescription:
    return RigDescription(head=HeadConfig(resolution_scale=0.25), sim=SimSceneConfig(mesh=str(mesh)))


def _surface_distance(points, fig):
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(fig.vertices.astype(np.float32)),
                        o3d.core.Tensor(fig.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _view_files(session_dir: Path, index: int) -> dict[str, tuple[int, int]]:
    d = session_dir / "views" / f"{index:03d}"
    return {p.name: (p.stat().st_mtime_ns, p.stat().st_size) for p in d.iterdir()}


# -- plans ------------------------------------------------------------------------------------

def test_grid_plan_from_the_command_line():
    plan = ScanPlan.parse("12x2", hdr="weights")
    assert len(plan.viewpoints) == 24 and plan.hdr == "weights"
    assert sorted({v.elevation_deg for v in plan.viewpoints}) == [15.0, 45.0]
    assert [v.turntable_deg for v in plan.viewpoints[:12]] == pytest.approx(np.arange(0, 360, 30))
    # The arm moves once: a whole turn at each elevation.
    assert all(v.elevation_deg == 15.0 for v in plan.viewpoints[:12])
    assert [v.elevation_deg for v in ScanPlan.parse("3@10,40").viewpoints] == [10, 10, 10, 40, 40, 40]
    explicit = ScanPlan.parse("0:15;90:20.5")
    assert [(v.turntable_deg, v.elevation_deg) for v in explicit.viewpoints] == [(0, 15), (90, 20.5)]
    assert ScanPlan.model_validate_json(plan.model_dump_json()) == plan


@pytest.mark.parametrize("spec", ["", "x2", "0x2", "12x0", "a:b", "12@"])
def test_bad_plans_are_refused_by_name(spec):
    with pytest.raises(SessionError, match="plan"):
        ScanPlan.parse(spec)


# -- a session --------------------------------------------------------------------------------

def test_a_session_writes_every_view_with_its_pose_and_lands_on_the_surface(tmp_path, figure_mesh):
    fig, mesh = figure_mesh
    events = []
    session = run_scan(tmp_path / "s", _desc(mesh), ScanPlan.parse("0:15;180:45"), merge=False,
                       progress=events.append)
    doc = json.loads((tmp_path / "s" / SESSION_FILE).read_text())
    assert doc["state"] == "captured" and [v["state"] for v in doc["views"]] == ["done", "done"]
    assert doc["rig"]["head"]["resolution_scale"] == 0.25
    assert doc["plan"]["patterns"]["width"] == 320          # resolved from the projector
    for v in doc["views"]:
        assert v["positions_deg"] == pytest.approx({"turntable": v["turntable_deg"],
                                                    "elevation": v["elevation_deg"]}, abs=1e-6)
        # No marker field printed on the simulated table: the encoders, and why.
        assert v["pose"]["source"] == "encoders" and "marker field not used" in v["pose"]["note"]
        assert set(v["timings_s"]) >= {"move", "capture_and_decode", "triangulate"}
        for key in ("stack", "correspondence", "cloud"):
            assert (tmp_path / "s" / v[key]).is_file()
        cloud = load_partial(tmp_path / "s" / v["cloud"])
        assert len(cloud) == v["n_points"] > 10000
        world = cloud.transformed(session.pose(v["index"]).world_from_camera, "world")
        on_figure = world.points[world.points[:, 2] > 2.0]
        d = _surface_distance(on_figure, fig)
        assert np.median(d) < 0.3, "the recorded pose puts the view on the true surface"
    # Events: every stage of both views in order, fraction rising to 1.
    stages = [(e.view, e.stage) for e in events if e.stage != "capturing"]
    assert stages == [(k, s) for k in (0, 1) for s in ("moving", "decoding", "triangulating", "done")]
    assert sum(e.stage == "capturing" for e in events) == 2 * FRAMES_PER_VIEW
    fr = [e.fraction for e in events]
    assert fr == sorted(fr) and fr[-1] == 1.0
    with pytest.raises(SessionError, match="already holds a scan session"):
        ScanSession.create(tmp_path / "s", ScanPlan.parse("2"))


def test_progress_bar_follows_the_events(tmp_path, figure_mesh, capsys):
    _, mesh = figure_mesh
    progress, close = progress_bar(file=sys.stderr)
    run_scan(tmp_path / "s", _desc(mesh), ScanPlan.parse("1"), merge=False, progress=progress)
    close()
    err = capsys.readouterr().err
    assert "view 1/1 done" in err and "100/100%" in err


def test_camera_timeout_stops_the_session_and_resume_finishes_it(tmp_path, figure_mesh):
    _, mesh = figure_mesh
    d = tmp_path / "s"
    plan = ScanPlan.parse("3")
    with Rig.from_description(_desc(mesh)) as rig:
        rig.camera.default_timeout_s = 0.1
        rig.camera.world.faults.add("camera", "capture", at=FRAMES_PER_VIEW + 5, kind="timeout")
        with pytest.raises(DeviceTimeout, match="camera"):
            run_scan(d, rig, plan, merge=False)
    s = ScanSession.load(d)
    assert s.state == "interrupted" and "view 1" in s.doc["reason"]
    assert [v["state"] for v in s.views] == ["done", "failed", "pending"]
    assert "DeviceTimeout" in s.views[1]["reason"]
    assert not (d / "views" / "001").exists() and not list((d / "views").glob(".*"))
    before = {0: _view_files(d, 0)}
    stamps = [s.views[0]["captured_utc"]]

    with Rig.from_description(_desc(mesh)) as rig:
        resume(d, rig)
        captured = rig.camera.world.faults.calls("camera", "capture")
    s = ScanSession.load(d)
    assert s.state == "captured" and s.missing() == []
    assert captured == 2 * FRAMES_PER_VIEW, "only the two missing views are captured"
    assert {0: _view_files(d, 0)} == before
    assert [s.views[0]["captured_utc"]] == stamps
    assert s.views[1]["attempts"] == 2 and s.views[2]["attempts"] == 1


def test_cancel_keeps_the_views_done(tmp_path, figure_mesh):
    _, mesh = figure_mesh
    stop = threading.Event()

    def progress(ev):
        if ev.view == 1 and ev.stage == "capturing" and ev.fraction > 0.6:
            stop.set()

    with pytest.raises(ScanCancelled, match="view 1"):
        run_scan(tmp_path / "s", _desc(mesh), ScanPlan.parse("2"), merge=False, progress=progress,
                 cancel=stop)
    s = ScanSession.load(tmp_path / "s")
    assert s.state == "cancelled" and [v["state"] for v in s.views] == ["done", "pending"]
    assert not list((tmp_path / "s" / "views").glob(".*")), "the half view is dropped"
    resume_scan(tmp_path / "s", merge=False)       # the rig from the session file
    assert ScanSession.load(tmp_path / "s").missing() == []


def test_a_whole_view_left_unrecorded_is_adopted_not_recaptured(tmp_path, figure_mesh):
    _, mesh = figure_mesh
    d = tmp_path / "s"
    run_scan(d, _desc(mesh), ScanPlan.parse("2"), merge=False)
    # As if killed between the rename of view 1 and the session update, and during view 2.
    doc = json.loads((d / SESSION_FILE).read_text())
    stamp = doc["views"][1]["captured_utc"]
    doc["views"][1] = {k: doc["views"][1][k] for k in ("index", "turntable_deg", "elevation_deg")}
    doc["views"][1].update(state="pending", reason=None, attempts=1)
    (d / SESSION_FILE).write_text(json.dumps(doc))
    (d / "views" / ".002.partial").mkdir()
    with Rig.from_description(_desc(mesh)) as rig:
        s = resume(d, rig)
        assert rig.camera.world.faults.calls("camera", "capture") == 0
    assert s.views[1]["state"] == "done" and s.views[1]["captured_utc"] == stamp
    assert not (d / "views" / ".002.partial").exists()


_CHILD = """
import sys
from reconstruction.session import ScanPlan, run_scan
from rig.config import HeadConfig, RigDescription, SimSceneConfig
desc = RigDescription(head=HeadConfig(resolution_scale=0.25), sim=SimSceneConfig(mesh=sys.argv[2]))
run_scan(sys.argv[1], desc, ScanPlan.parse("6"), merge=False)
"""


def test_sigkill_mid_session_loses_no_view_and_resume_does_each_once(tmp_path, figure_mesh):
    _, mesh = figure_mesh
    d = tmp_path / "s"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(d), str(mesh)], cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    path = d / SESSION_FILE
    deadline = time.monotonic() + 40
    done: list[int] = []
    try:
        while time.monotonic() < deadline and child.poll() is None:
            if path.exists():
                # Replaced atomically: a reader never sees a half-written file.
                doc = json.loads(path.read_text())
                done = [v["index"] for v in doc["views"] if v["state"] == "done"]
                if len(done) >= 2:
                    break
            time.sleep(0.02)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL, "killed mid-way, not finished"
    assert 2 <= len(done) < 6
    killed = ScanSession.load(d)
    done = [v["index"] for v in killed.views if v["state"] == "done"]
    # Whole views on disk: those done plus, maybe, one renamed just before the kill.
    whole = [k for k in range(6) if (d / "views" / f"{k:03d}" / "view.json").is_file()]
    assert set(done) <= set(whole) and len(whole) <= len(done) + 1
    before = {k: _view_files(d, k) for k in whole}
    stamps = {k: killed.views[k].get("captured_utc") for k in done}

    with Rig.from_description(_desc(mesh)) as rig:
        s = resume(d, rig)
        captured = rig.camera.world.faults.calls("camera", "capture")
    assert s.missing() == []
    recorded = sorted(int(p.name) for p in (d / "views").iterdir())
    assert recorded == list(range(6)) and not list((d / "views").glob(".*"))
    # Each view once: the whole views on disk before the resume are untouched, only the
    # others are captured now.
    assert {k: _view_files(d, k) for k in whole} == before
    assert {k: s.views[k]["captured_utc"] for k in done} == stamps
    assert captured == FRAMES_PER_VIEW * (6 - len(whole))


def test_views_that_see_the_marker_field_take_its_pose(tmp_path, figure_mesh):
    _, mesh = figure_mesh
    desc = RigDescription(head=HeadConfig(resolution_scale=0.5),
                          sim=SimSceneConfig(mesh=str(mesh), print_markers=True))
    s = run_scan(tmp_path / "s", desc, ScanPlan.parse("30:45"), merge=False)
    pose = s.pose(0)
    assert pose.source == "markers" and pose.marker["n_markers"] >= 20
    # The simulator's encoders are exact: the marker pose must agree within its uncertainty.
    T = desc.head.geometry().world_from_camera(30.0, 45.0)
    dR = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ pose.world_from_camera[:3, :3]) - 1) / 2, -1, 1)))
    dc = np.linalg.norm(T[:3, 3] - pose.world_from_camera[:3, 3])
    assert dR < 4 * np.linalg.norm(pose.marker["rotation_std_deg"]) + 0.005
    assert dc < 4 * np.linalg.norm(pose.marker["translation_std_mm"]) + 0.05
