"""Jobs: the job table's guarantees (one claim, leases, dead-worker sweep) and the job kinds
run end to end through the SQLite queue with workers in this process."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from api.db import Database
from api.jobs import JobTable, LeaseLost
from api.queue import JobQueue
from api_fixtures import live_server, running_workers, settings, skeleton_doc, wait_for, write_ply


@pytest.fixture
def table(tmp_path):
    return JobTable(Database(tmp_path / "jobs.sqlite3"))


# -- the job table ----------------------------------------------------------------------------

def test_a_job_is_claimed_once_however_many_workers_race(table):
    job = table.submit("wait", {}, "t", 3)
    leases, barrier = [], threading.Barrier(8)

    def race(i):
        barrier.wait()
        leases.append(JobTable(table.db).claim(job.id, f"w{i}", 1000 + i, "h"))
    threads = [threading.Thread(target=race, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    won = [l for l in leases if l is not None]
    assert len(won) == 1 and table.get(job.id).attempts == 1 and table.get(job.id).state == "running"


def test_leases_fence_late_writers(table):
    job = table.submit("wait", {}, "t", 3)
    first = table.claim(job.id, "w1", 1, "h")
    table.cancel(job.id, "t")
    with pytest.raises(LeaseLost):
        table.heartbeat(first, 0.5)
    with pytest.raises(LeaseLost):
        table.finish(first, "0" * 64)
    assert table.get(job.id).state == "cancelled" and table.get(job.id).result is None
    table.retry(job.id, "t")
    second = table.claim(job.id, "w2", 2, "h")
    with pytest.raises(LeaseLost):
        table.finish(first, "0" * 64)  # the old run cannot complete the new one
    table.finish(second, "1" * 64)
    assert table.get(job.id).state == "succeeded" and table.get(job.id).result == "1" * 64


def test_sweep_requeues_a_dead_workers_job_then_fails_it_with_the_reason(table):
    job = table.submit("wait", {}, "t", 2)
    for attempt in (1, 2):
        dead = subprocess.Popen([sys.executable, "-c", "pass"])
        dead.wait()
        assert table.claim(job.id, f"w{attempt}", dead.pid, "thishost")
        assert table.sweep(stale_after_s=60, host="thishost") == ([job.id] if attempt == 1 else [])
    j = table.get(job.id)
    assert j.state == "failed" and f"(pid {dead.pid}) died during attempt 2 of 2" in j.error
    assert [h["event"] for h in j.history] == ["submitted", "started", "requeued", "started", "failed"]


def test_sweep_uses_the_heartbeat_for_workers_on_other_hosts(table):
    job = table.submit("wait", {}, "t", 3)
    lease = table.claim(job.id, "far", 1, "otherhost")
    assert table.sweep(stale_after_s=0.5, host="thishost") == []
    time.sleep(0.6)
    table.heartbeat(lease)
    assert table.sweep(stale_after_s=0.5, host="thishost") == []
    time.sleep(0.6)
    assert table.sweep(stale_after_s=0.5, host="thishost") == [job.id]
    assert "sent no heartbeat" in table.get(job.id).message


# -- through the API with SQLite queue and in-process workers ---------------------------------

@pytest.fixture
def service(tmp_path):
    s = settings(tmp_path / "data")
    queue = JobQueue(s)
    with TestClient(create_app(s, queue)) as c, running_workers(queue, 2):
        yield c, queue


def _upload_skeleton(c, doc) -> str:
    r = c.post("/api/v1/skeletons", content=json.dumps(doc))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _done(c, job_id, timeout_s=30):
    return wait_for(lambda: (j := c.get(f"/api/v1/jobs/{job_id}").json())["state"] in
                    ("succeeded", "failed", "cancelled") and j, timeout_s)


def test_match_job_result_is_what_match_skeletons_returns(service):
    from skeleton.matching import match_skeletons
    from skeleton.model import Skeleton
    c, _ = service
    da, db = skeleton_doc(0.0), skeleton_doc(30.0)
    a, b = _upload_skeleton(c, da), _upload_skeleton(c, db)
    r = c.post("/api/v1/jobs", json={"kind": "match", "skeleton_a": a, "skeleton_b": b})
    assert r.status_code == 201 and r.json()["state"] == "queued"
    job = _done(c, r.json()["id"])
    assert job["state"] == "succeeded", job["error"]
    assert job["progress"] == 1 and job["attempts"] == 1 and job["started"] and job["finished"]
    got = c.get(job["result_url"]).json()
    sa, sb = Skeleton.from_json(da), Skeleton.from_json(db)
    want = json.loads(json.dumps(match_skeletons(sa.nodes, sa.edges, sb.nodes, sb.edges).to_json(),
                                 default=lambda v: v.item()))
    assert got == want and got["node_pairs"]


def test_joints_job_over_three_poses(service):
    c, _ = service
    ids = [_upload_skeleton(c, skeleton_doc(bend)) for bend in (0.0, 35.0, 70.0)]
    job = _done(c, c.post("/api/v1/jobs", json={"kind": "joints", "skeletons": ids}).json()["id"])
    assert job["state"] == "succeeded", job["error"]
    doc = c.get(job["result_url"]).json()
    assert doc["format"] == "scanrig.joints/v1" and "union_skeleton" in doc
    art = c.get(f"/api/v1/artefacts/{job['result']}").json()
    assert art["kind"] == "joints" and art["meta"]["skeletons"] == ids


def test_skeleton_job_on_an_uploaded_cloud(service, tmp_path):
    from sim.figures import make_figure
    from sim.figures.sampling import sample_cloud
    c, _ = service
    pts = sample_cloud(make_figure("humanoid", None), 1500, seed=0)[0]
    cloud = c.post("/api/v1/clouds", content=write_ply(tmp_path / "h.ply", pts).read_bytes()).json()["id"]
    job = _done(c, c.post("/api/v1/jobs", json={"kind": "skeleton", "cloud": cloud}).json()["id"], 60)
    assert job["state"] == "succeeded", job["error"]
    sk = c.get(job["result_url"]).json()
    assert sk["format"] == "scanrig.skeleton/v1" and len(sk["nodes"]) >= 5
    # Every input point belongs to one node (extract.py's contract), so ids index the upload.
    ids = np.concatenate([n["points"] for n in sk["nodes"]])
    assert len(np.unique(ids)) == len(ids) and ids.max() < 1500
    # A skeleton from the store can be matched like an uploaded one.
    m = _done(c, c.post("/api/v1/jobs", json={"kind": "match", "skeleton_a": job["result"],
                                              "skeleton_b": job["result"]}).json()["id"])
    assert m["state"] == "succeeded", m["error"]


def test_skeleton_job_fills_holes_without_listing_the_fill(service, tmp_path):
    from sim.figures import make_figure
    from sim.figures.sampling import sample_cloud
    c, _ = service
    pts = sample_cloud(make_figure("humanoid", "rest", resolution_mm=4), 4000, missing_fraction=0.1, seed=2)[0]
    cloud = c.post("/api/v1/clouds", content=write_ply(tmp_path / "h.ply", pts).read_bytes()).json()["id"]
    job = _done(c, c.post("/api/v1/jobs", json={"kind": "skeleton", "cloud": cloud, "fill_holes": True}).json()["id"], 60)
    assert job["state"] == "succeeded", job["error"]
    sk = c.get(job["result_url"]).json()
    # The cloud gets ~500 helper points in its holes; node ids still index the upload only.
    ids = np.concatenate([n["points"] for n in sk["nodes"]])
    assert len(np.unique(ids)) == len(ids) and ids.max() < 4000
    assert np.sum(np.bincount(np.ravel(sk["edges"])) == 1) == 5
    art = c.get(f"/api/v1/artefacts/{job['result']}").json()
    assert art["meta"]["filled"] > 100


def test_a_job_that_cannot_succeed_fails_with_the_reason(service, tmp_path):
    c, _ = service
    tiny = c.post("/api/v1/clouds", content=write_ply(tmp_path / "t.ply", np.eye(3) * 10).read_bytes()).json()["id"]
    job = _done(c, c.post("/api/v1/jobs", json={"kind": "skeleton", "cloud": tiny}).json()["id"])
    assert job["state"] == "failed" and "point" in job["error"] and job["attempts"] == 1


def test_submit_is_validated_field_by_field(service, tmp_path):
    c, _ = service
    sk = _upload_skeleton(c, skeleton_doc())
    cloud = c.post("/api/v1/clouds", content=write_ply(tmp_path / "c.ply", np.random.rand(60, 3)).read_bytes()).json()["id"]
    cases = [
        ({"kind": "dance"}, "body"),
        ({"kind": "match", "skeleton_a": sk}, "body.match.skeleton_b"),
        ({"kind": "match", "skeleton_a": sk, "skeleton_b": "../etc"}, "body.match.skeleton_b"),
        ({"kind": "match", "skeleton_a": sk, "skeleton_b": "a" * 64}, "body.skeleton_b"),
        ({"kind": "match", "skeleton_a": sk, "skeleton_b": cloud}, "body.skeleton_b"),
        ({"kind": "joints", "skeletons": [sk]}, "body.joints.skeletons"),
        ({"kind": "joints", "skeletons": [sk, cloud]}, "body.skeletons.1"),
        ({"kind": "match", "skeleton_a": sk, "skeleton_b": sk, "length_weight": 3}, "body.match.length_weight"),
        ({"kind": "match", "skeleton_a": sk, "skeleton_b": sk, "colour": 1}, "body.match.colour"),
    ]
    for body, field in cases:
        r = c.post("/api/v1/jobs", json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["fields"][0]["field"].startswith(field), (body, r.json())
    # Literals that Python's JSON reader takes but JSON does not.
    for raw, field in ((f'{{"kind": "match", "skeleton_a": "{sk}", "skeleton_b": "{sk}", "tolerance": Infinity}}',
                        "body.match.tolerance"), ('{"kind": "wait", "step_s": NaN}', "body.wait.step_s"),
                       ('{"kind": "wait", "steps": false}', "body.wait.steps"), ("{kind", "body")):
        r = c.post("/api/v1/jobs", content=raw, headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and r.json()["fields"][0]["field"] == field, r.text
    assert c.get("/api/v1/jobs").json()["total"] == 0


def test_cancel_retry_list_and_filters(tmp_path):
    s = settings(tmp_path / "data")
    queue = JobQueue(s)
    with TestClient(create_app(s, queue)) as c:
        ids = [c.post("/api/v1/jobs", json={"kind": "wait", "steps": 1, "step_s": 0, "tag": str(i)}).json()["id"]
               for i in range(5)]
        assert c.post(f"/api/v1/jobs/{ids[0]}/cancel").json()["state"] == "cancelled"
        r = c.post(f"/api/v1/jobs/{ids[0]}/cancel")
        assert r.status_code == 409 and r.json()["error"] == "job_finished"
        assert c.post(f"/api/v1/jobs/{ids[1]}/retry").status_code == 409
        page = c.get("/api/v1/jobs", params={"state": "queued", "limit": 2, "offset": 1}).json()
        assert page["total"] == 4 and [j["id"] for j in page["items"]] == ids[2:4]
        assert c.get("/api/v1/jobs", params={"kind": "match"}).json()["total"] == 0
        assert c.get("/api/v1/jobs", params={"state": "lost"}).status_code == 422
        assert c.get("/api/v1/jobs/" + "0" * 32).status_code == 404
        assert c.get("/api/v1/jobs/xyz").status_code == 422
        with running_workers(queue, 2):
            done = [_done(c, j) for j in ids[1:]]
            assert all(j["state"] == "succeeded" for j in done)
            assert c.post(f"/api/v1/jobs/{ids[0]}/retry").json()["state"] == "queued"
            assert _done(c, ids[0])["state"] == "succeeded"
        assert c.get("/api/v1/jobs", params={"state": "succeeded", "kind": "wait"}).json()["total"] == 5
        kinds = {k["kind"]: k for k in c.get("/api/v1/jobs/kinds").json()}
        assert {"skeleton", "match", "joints", "wait"} <= set(kinds)
        assert kinds["match"]["inputs"] == {"skeleton_a": "skeleton", "skeleton_b": "skeleton"}


def test_cancelling_a_running_job_stops_it_and_drops_its_result(service, tmp_path):
    c, _ = service
    jid = c.post("/api/v1/jobs", json={"kind": "wait", "steps": 50, "step_s": 0.05, "tag": "c"}).json()["id"]
    wait_for(lambda: c.get(f"/api/v1/jobs/{jid}").json()["progress"] > 0.05)
    assert c.post(f"/api/v1/jobs/{jid}/cancel").json()["state"] == "cancelled"
    time.sleep(0.3)
    j = c.get(f"/api/v1/jobs/{jid}").json()
    assert j["state"] == "cancelled" and j["result"] is None and j["progress"] < 0.9
    runs = [json.loads(l) for l in (tmp_path / "data" / "runs.log").read_text().splitlines()]
    assert [r["event"] for r in runs] == ["start"]


def test_events_stream_progress_until_the_end(tmp_path):
    s = settings(tmp_path / "data")
    queue = JobQueue(s)
    with live_server(s, queue) as url, running_workers(queue, 1), httpx.Client(base_url=url) as h:
        jid = h.post("/api/v1/jobs", json={"kind": "wait", "steps": 5, "step_s": 0.2}).json()["id"]
        events = []
        with h.stream("GET", f"/api/v1/jobs/{jid}/events", params={"poll_s": 0.05}) as r:
            assert r.headers["content-type"].startswith("text/event-stream")
            for line in r.iter_lines():
                if line.startswith("data: "):
                    events.append(json.loads(line[6:]))
        states = [e["state"] for e in events]
        assert states[-1] == "succeeded" and "running" in states
        progress = [e["progress"] for e in events if e["state"] == "running"]
        assert progress == sorted(progress) and len(set(progress)) >= 3
        assert h.get("/api/v1/jobs/" + "f" * 32 + "/events").status_code == 404


def test_a_restart_keeps_every_queued_job(tmp_path):
    s = settings(tmp_path / "data")
    q1 = JobQueue(s)
    with TestClient(create_app(s, q1)) as c:
        ids = [c.post("/api/v1/jobs", json={"kind": "wait", "steps": 1, "step_s": 0}).json()["id"] for _ in range(4)]
    q1.huey.flush()  # the queue lost its messages (a Redis without persistence restarted)
    assert q1.huey.pending_count() == 0
    q2 = JobQueue(s)
    with TestClient(create_app(s, q2)) as c, running_workers(q2, 2):
        assert all(_done(c, j)["state"] == "succeeded" for j in ids)
        assert all(c.get(f"/api/v1/jobs/{j}").json()["attempts"] == 1 for j in ids)


def test_openapi_documents_every_job_kind_under_v1(tmp_path):
    with TestClient(create_app(settings(tmp_path / "data"))) as c:
        doc = c.get("/api/v1/openapi.json").json()
    assert doc["openapi"].startswith("3.")
    assert all(p.startswith("/api/v1/") for p in doc["paths"])
    body = doc["paths"]["/api/v1/jobs"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    mapping = body["discriminator"]["mapping"]
    assert {"skeleton", "match", "joints", "wait"} <= set(mapping)
    assert "HTTPBearer" in doc["components"]["securitySchemes"]
    assert doc["paths"]["/api/v1/rig/move"]["post"]["responses"]["409"]["content"]["application/json"]


def test_client_uploads_submits_waits_downloads(tmp_path):
    from api.client import ApiClientError, ScanrigClient
    s = settings(tmp_path / "data")
    queue = JobQueue(s)
    src = tmp_path / "pose.json"
    src.write_text(json.dumps(skeleton_doc(10.0)))
    with live_server(s, queue) as url, running_workers(queue, 1), ScanrigClient(url, client_name="cli") as c:
        sk = c.upload("skeleton", src)
        assert sk["name"] == "pose.json" and c.artefacts("skeleton")["total"] == 1
        job = c.wait(c.submit("match", skeleton_a=sk["id"], skeleton_b=sk["id"])["id"], 20)
        assert job["state"] == "succeeded" and job["owner"] == "cli"
        out = c.download(job["result"], tmp_path / "match.json")
        assert json.loads(out.read_text())["format"] == "scanrig.match/v1"
        assert [j["id"] for j in c.jobs(kind="match")["items"]] == [job["id"]]
        with pytest.raises(ApiClientError) as e:
            c.cancel(job["id"])
        assert e.value.status == 409 and "succeeded" in e.value.message
        with pytest.raises(ApiClientError) as e:
            c.download("0" * 64, tmp_path / "x")
        assert e.value.status == 404 and not (tmp_path / "x").exists()


def test_a_run_over_the_job_timeout_fails_and_its_late_result_is_dropped(table):
    job = table.submit("wait", {}, "t", 3)
    lease = table.claim(job.id, "slow", 1, "thishost")
    assert table.sweep(stale_after_s=60, host="otherhost", timeout_s=10) == []
    time.sleep(0.3)
    table.heartbeat(lease)  # alive, but too slow
    assert table.sweep(stale_after_s=60, host="otherhost", timeout_s=0.2) == []
    j = table.get(job.id)
    assert j.state == "failed" and "job timeout of 0.2 s" in j.error
    with pytest.raises(LeaseLost):
        table.finish(lease, "0" * 64)
