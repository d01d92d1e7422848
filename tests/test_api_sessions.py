"""Scan sessions through the service, on a simulated rig at quarter resolution: a procedural
figure scanned and merged into a cloud artefact, one session at a time, progress as server-sent
events, cancel, a device fault, an emergency stop and a restart, each resumed to the end."""
from __future__ import annotations

import contextlib
import json
import threading
import time
import zipfile
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import uvicorn
from api_fixtures import free_port, settings, wait_for

from api.app import create_app
from api.client import ApiClientError, ScanrigClient
from sim.figures import make_figure

FRAMES_PER_VIEW = 32            # the default PatternSet at quarter resolution, no HDR
SIM_RIG = "[head]\nresolution_scale = 0.25\n"
WALK = {"body": "humanoid", "pose": "walk", "seed": 0}


@contextlib.contextmanager
def serve(app) -> Iterator[str]:
    """uvicorn serving `app` on a loopback port (the tests reach into its rig to inject faults)."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           timeout_graceful_shutdown=1))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    wait_for(lambda: server.started or not t.is_alive(), 20)
    assert t.is_alive(), "uvicorn did not start"
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        t.join(20)


def make_app(tmp_path: Path, rig_toml: str = SIM_RIG):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(rig_toml)
    return create_app(settings(tmp_path / "data", rig_config=cfg, rig_stop_timeout_s=1.0))


@pytest.fixture
def service(tmp_path):
    """(app, alice's client, bob's client) over a live server."""
    app = make_app(tmp_path)
    with serve(app) as url, ScanrigClient(url, client_name="alice") as alice, \
            ScanrigClient(url, client_name="bob") as bob:
        yield app, alice, bob


@pytest.fixture(scope="module")
def idle_service(tmp_path_factory):
    """One live server for the tests whose requests are all refused (they change nothing)."""
    app = make_app(tmp_path_factory.mktemp("idle"))
    with serve(app) as url, ScanrigClient(url, client_name="alice") as alice:
        yield app, alice


def at_view(client: ScanrigClient, sid: str, view: int, stage: str = "capturing") -> dict:
    """Wait until the session is capturing (by default) view `view` or later."""
    def reached():
        s = client.session(sid)
        p = s["progress"]
        return s if p and (p["view"] > view or (p["view"] == view and p["stage"] == stage)) else None
    return wait_for(reached, 30, 0.02)


def surface_distance(points: np.ndarray, fig) -> np.ndarray:
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(fig.vertices.astype(np.float32)),
                        o3d.core.Tensor(fig.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def error(call) -> ApiClientError:
    with pytest.raises(ApiClientError) as e:
        call()
    return e.value


def fields(e: ApiClientError) -> list[str]:
    return [f["field"] for f in e.body.get("fields", [])]


# -- a whole session --------------------------------------------------------------------------

def test_a_session_scans_the_figure_streams_progress_and_stores_the_cloud(service, tmp_path):
    app, alice, bob = service
    s = alice.create_session("3", figure="walker", sim_figure=WALK, merge={"poisson_depth": 6})
    sid = s["id"]
    assert s["state"] == "pending" and s["owner"] == "alice" and s["figure"] == "walker"
    assert s["sim_figure"]["body"] == "humanoid" and s["sim_figure"]["pose"] == "walk"
    assert s["plan"]["n_views"] == 3 and [v["state"] for v in s["views"]] == ["pending"] * 3
    # One session owns the rig: a second session and a move by anyone are refused, naming it.
    e = error(lambda: bob.create_session("2"))
    assert e.status == 409 and e.body["error"] == "rig_leased" and f"session {sid}" in e.message
    e = error(lambda: bob.rig_move(turntable_deg=10))
    assert e.status == 409 and f"session {sid}" in e.message
    assert alice.sessions()["total"] == 1, "the refused session left nothing behind"

    snaps = list(bob.session_events(sid, poll_s=0.05))
    assert snaps[-1]["state"] == "done" and all(x["state"] != "done" for x in snaps[:-1])
    assert {x["state"] for x in snaps} >= {"running", "done"}
    progress = [x["progress"] for x in snaps if x["progress"]]
    assert {p["stage"] for p in progress} >= {"capturing", "done"}
    fractions = [p["fraction"] for p in progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and len(progress) >= 5

    done = alice.session(sid)
    assert done == snaps[-1] | {"updated": done["updated"]}
    assert done["finished"] and done["started"] and [v["state"] for v in done["views"]] == ["done"] * 3
    assert all(v["pose_source"] == "encoders" and v["n_points"] > 10000 for v in done["views"])
    # The merged cloud is an artefact a skeleton job can take, and it lies on the figure.
    art = alice._call("GET", f"/artefacts/{done['cloud']}")
    assert art["kind"] == "cloud" and art["meta"]["session"] == sid and art["meta"]["points"] == done["merge"]["points"]
    alice.download(done["cloud"], tmp_path / "cloud.ply")
    alice.download_session(sid, tmp_path / "same.ply")
    assert (tmp_path / "cloud.ply").read_bytes() == (tmp_path / "same.ply").read_bytes()
    alice.download_session(sid, tmp_path / "preview.png", what="preview")
    assert (tmp_path / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import open3d as o3d
    alice.download_session(sid, tmp_path / "mesh.ply", what="mesh")
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert len(mesh.triangles) > 1000
    assert np.median(surface_distance(np.asarray(mesh.vertices), make_figure("humanoid", "walk"))) < 2.0
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "cloud.ply")).points)
    assert len(pts) == art["meta"]["points"] > 5000
    d = surface_distance(pts, make_figure("humanoid", "walk"))
    assert np.median(d) < 0.5 and np.percentile(d, 95) < 2.0, (np.median(d), np.percentile(d, 95))
    # A view's cloud and its captures.
    alice.download_view(sid, 1, tmp_path / "v1.ply")
    v1 = o3d.io.read_point_cloud(str(tmp_path / "v1.ply"))
    assert len(v1.points) == done["views"][1]["n_points"]
    alice.download_view(sid, 1, tmp_path / "v1.zip", what="captures")
    with zipfile.ZipFile(tmp_path / "v1.zip") as z:
        names = z.namelist()
        assert json.loads(z.read("view.json"))["index"] == 1
    assert sum(n.endswith(".png") for n in names) == FRAMES_PER_VIEW and "stack.json" in names
    # The rig is free again.
    assert bob.rig_move(turntable_deg=10)["turntable_deg"] == pytest.approx(10)
    job = bob.submit("skeleton", cloud=done["cloud"])
    assert job["state"] == "queued" and job["params"]["cloud"] == done["cloud"]
    e = error(lambda: alice.resume_session(sid))
    assert e.status == 409 and e.body["error"] == "not_resumable"
    e = error(lambda: alice.cancel_session(sid))
    assert e.status == 409 and e.body["error"] == "not_running"
    assert [x["id"] for x in alice.sessions(state="done")["items"]] == [sid]
    assert alice.sessions(state="running")["total"] == 0
    # The states stored between capture and merge ("captured", "merged") are "merging" to the
    # API, in the list's filter too.
    doc_file = tmp_path / "data" / "sessions" / sid / "session.json"
    stored = doc_file.read_text()
    for inner in ("captured", "merged"):
        doc_file.write_text(json.dumps({**json.loads(stored), "state": inner}))
        assert [x["id"] for x in alice.sessions(state="merging")["items"]] == [sid]
        assert alice.sessions(state="done")["total"] == 0
    doc_file.write_text(stored)
    # Unknown view, finished session: 404 naming the index.
    e = error(lambda: alice.download_view(sid, 3, tmp_path / "x.ply"))
    assert e.status == 404 and fields(e) == ["path.index"]


def test_cancel_keeps_the_views_done_and_resume_captures_only_the_rest(service):
    app, alice, bob = service
    world = app.state.rig.rig.camera.world
    sid = alice.create_session("2", sim_figure=WALK)["id"]
    at_view(alice, sid, 1)
    s = bob.cancel_session(sid)
    assert s["state"] == "cancelled" and "cancelled" in s["reason"]
    states = [v["state"] for v in s["views"]]
    n_done = states.count("done")
    assert states == ["done", "pending"]
    root = Path(app.state.sessions.root) / sid
    assert all((root / "views" / f"{k:03d}" / "view.json").is_file() for k in range(n_done))
    assert not (root / "views" / f"{n_done:03d}").exists() and not list((root / "views").glob(".*"))
    assert s["cloud"] is None
    e = error(lambda: alice.download_session(sid, root / "x.ply"))
    assert e.status == 404 and "cancelled" in e.message
    captured = [v["captured"] for v in s["views"][:n_done]]
    before = world.faults.calls("camera", "capture")

    assert alice.resume_session(sid)["state"] in ("pending", "running")
    done = alice.wait_session(sid, 60)
    assert done["state"] == "done" and done["cloud"]
    assert [v["captured"] for v in done["views"][:n_done]] == captured, "views done are not redone"
    e = error(lambda: alice.download_session(sid, root / "mesh.ply", what="mesh"))
    assert e.status == 404 and "merge options" in e.message
    assert world.faults.calls("camera", "capture") - before == FRAMES_PER_VIEW * (2 - n_done)


def test_a_device_fault_interrupts_the_session_and_resume_finishes_it(service):
    app, alice, bob = service
    world = app.state.rig.rig.camera.world
    world.faults.add("camera", "capture", at=FRAMES_PER_VIEW + 5, kind="error", reason="sensor link lost")
    sid = alice.create_session([{"turntable_deg": 0, "elevation_deg": 20},
                                {"turntable_deg": 180, "elevation_deg": 20}], sim_figure=WALK)["id"]
    s = alice.wait_session(sid, 60)
    assert s["state"] == "interrupted" and "sensor link lost" in s["reason"] and "view 1" in s["reason"]
    assert [v["state"] for v in s["views"]] == ["done", "failed"]
    assert "camera" in s["views"][1]["reason"]
    root = Path(app.state.sessions.root) / sid
    assert (root / "views" / "000" / "cloud.ply").is_file() and not (root / "views" / "001").exists()
    # The rig was given back and made safe.
    st = bob.rig_status()
    assert st["lease"] is None and st["devices"]["projector"]["state"] == "dark"

    alice.resume_session(sid)
    s = alice.wait_session(sid, 60)
    assert s["state"] == "done" and s["views"][1]["attempts"] == 2 and s["views"][0]["attempts"] == 1


def test_an_emergency_stop_interrupts_the_session(service):
    app, alice, bob = service
    sid = alice.create_session("2", sim_figure=WALK)["id"]
    at_view(alice, sid, 0)
    t0 = time.monotonic()
    stop = bob.rig_stop()
    assert time.monotonic() - t0 < 1.0 and stop["confirmed"]
    assert stop["interrupted"]["holder"] == f"session {sid}"
    s = alice.wait_session(sid, 20)
    assert s["state"] == "interrupted" and "emergency stop by 'bob'" in s["reason"]
    assert "failed" in [v["state"] for v in s["views"]]
    # Latched: nothing scans until reset.
    e = error(lambda: alice.resume_session(sid))
    assert e.status == 409 and e.body["error"] == "estop_latched"
    e = error(lambda: alice.create_session("2"))
    assert e.status == 409 and e.body["error"] == "estop_latched"
    assert alice.session(sid)["state"] == "interrupted"
    bob.rig_reset()
    alice.resume_session(sid)
    assert alice.wait_session(sid, 60)["state"] == "done"


# -- bad requests -----------------------------------------------------------------------------

@pytest.mark.parametrize("body, field", [
    ({"plan": "x2"}, "body.plan"),
    ({"plan": "12x0"}, "body.plan"),
    ({"plan": []}, "body.plan"),
    ({"plan": [{"turntable_deg": 0}]}, "body.plan"),
    ({"plan": "3", "hdr": "always"}, "body.hdr"),
    ({"plan": "3", "sim_figure": {"body": "dragon"}}, "body.sim_figure.body"),
    ({"plan": "3", "sim_figure": {"body": "humanoid", "pose": "dance"}}, "body.sim_figure.pose"),
    ({"plan": "3", "sim_figure": {"body": "humanoid", "colour": "red"}}, "body.sim_figure.colour"),
    ({"plan": "3", "merge": {"icp_voxel_mm": -1}}, "body.merge.icp_voxel_mm"),
    ({"plan": "3", "merge": {"icp_distances_mm": [3.0, -1.0]}}, "body.merge"),
    ({"plan": "3", "patterns": {"period_px": 7}}, "body.patterns"),
    ({"plan": "3", "figure": "a\nb"}, "body.figure"),
    ({"plan": "3", "rig": "other"}, "body.rig"),
    ({"plan": 12}, "body.plan"),
])
def test_bad_session_requests_name_the_field(idle_service, body, field):
    app, alice = idle_service
    e = error(lambda: alice._call("POST", "/sessions", json=body))
    assert e.status == 422 and any(f.startswith(field) for f in fields(e)), e.body
    assert alice.sessions()["total"] == 0 and app.state.rig.current_lease() is None


def test_unknown_and_malformed_session_ids(idle_service, tmp_path):
    _, alice = idle_service
    unknown = "0123456789abcdef0123456789abcdef"
    for call in (lambda: alice.session(unknown), lambda: alice.resume_session(unknown),
                 lambda: alice.cancel_session(unknown), lambda: list(alice.session_events(unknown)),
                 lambda: alice.download_session(unknown, tmp_path / "x.ply")):
        e = error(call)
        assert e.status == 404 and unknown in e.message
    for bad in ("..%2F..%2Fetc", "0123", unknown.upper()):
        e = error(lambda bad=bad: alice.session(bad))
        assert e.status in (404, 422), e
        if e.status == 422:
            assert fields(e) == ["path.session_id"]
    e = error(lambda: alice._call("GET", f"/sessions/{unknown}/views/-1/cloud"))
    assert e.status == 422 and fields(e) == ["path.index"]
    e = error(lambda: alice._call("GET", "/sessions", params={"stat": "done"}))
    assert e.status == 422 and fields(e) == ["query.stat"]


def test_sim_figure_on_a_rig_that_is_not_simulated_is_refused(tmp_path):
    toml = SIM_RIG + '[camera]\ndriver = "opencv"\ndevice = "/nonexistent/camera.mp4"\n'
    with serve(make_app(tmp_path, toml)) as url, ScanrigClient(url) as c:
        e = error(lambda: c.create_session("2", sim_figure=WALK))
        assert e.status == 422 and fields(e) == ["body.sim_figure"] and "not simulated" in e.message
        assert c.sessions()["total"] == 0


# -- restart ----------------------------------------------------------------------------------

def test_a_session_running_when_the_service_stops_is_interrupted_and_resumable(tmp_path):
    with serve(make_app(tmp_path)) as url, ScanrigClient(url) as c:
        sid = c.create_session("3", sim_figure=WALK)["id"]
        at_view(c, sid, 1)
    # A graceful stop interrupts it.
    root = tmp_path / "data" / "sessions" / sid
    doc = json.loads((root / "session.json").read_text())
    assert doc["state"] == "interrupted" and "service stopped" in doc["reason"]
    n_done = sum(v["state"] == "done" for v in doc["views"])
    assert 1 <= n_done < 3
    # As if the process had been killed mid-view instead: state still "running", half a view.
    doc["state"], doc["reason"] = "running", None
    for v in doc["views"]:
        if v["state"] == "failed":
            v["state"], v["reason"] = "pending", None
    (root / "session.json").write_text(json.dumps(doc))
    (root / "views" / f".{n_done:03d}.partial").mkdir()
    captured = [datetime.fromisoformat(v["captured_utc"]) for v in doc["views"][:n_done]]

    with serve(make_app(tmp_path)) as url, ScanrigClient(url) as c:
        s = c.session(sid)
        assert s["state"] == "interrupted" and "while the session was running" in s["reason"]
        assert c.sessions(state="interrupted")["total"] == 1
        c.resume_session(sid)
        s = c.wait_session(sid, 60)
        assert s["state"] == "done"
        assert [datetime.fromisoformat(v["captured"]) for v in s["views"][:n_done]] == captured
        assert not (root / "views" / f".{n_done:03d}.partial").exists()
