"""Scale-out without Docker: a real redis-server, the API, and two worker processes (the Huey
consumer of `api.queue`) on loopback. A worker killed mid-job loses nothing: its job is
re-queued and completes once, on the other worker; many clients at once lose nothing either."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading

import httpx
import pytest

from api.client import ScanrigClient
from api.db import Database
from api.jobs import JobTable
from api_fixtures import (ROOT, free_port, live_server, redis_server, settings, skeleton_doc, start_worker,
                          stop_process, wait_for)


@pytest.fixture
def cluster(tmp_path):
    """(base URL, data dir, [worker processes]) over Redis."""
    with redis_server(tmp_path) as redis_url:
        s = settings(tmp_path / "data", redis_url=redis_url, workers=0)
        workers = [start_worker(s) for _ in range(2)]
        try:
            with live_server(s) as url:
                yield url, s.data_dir, workers
        finally:
            for w in workers:
                stop_process(w)


def _runs(data_dir):
    path = data_dir / "runs.log"
    return [json.loads(l) for l in path.read_text().splitlines()] if path.exists() else []


def test_a_worker_killed_mid_job_loses_nothing(cluster):
    url, data_dir, workers = cluster
    c = ScanrigClient(url)
    # Both workers must be consuming before the test means anything.
    warm = [c.submit("wait", steps=1, step_s=0.3, tag=f"warm{i}")["id"] for i in range(4)]
    assert all(c.wait(j, 30)["state"] == "succeeded" for j in warm)
    assert len({r["pid"] for r in _runs(data_dir)}) == 2

    job = c.submit("wait", steps=40, step_s=0.05, tag="victim")
    running = wait_for(lambda: (j := c.job(job["id"]))["state"] == "running" and j["progress"] > 0.1 and j, 20)
    victim_pid = int(running["worker"].split(":")[1])
    victim = next(w for w in workers if w.pid == victim_pid)
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()

    done = c.wait(job["id"], 30)
    assert done["state"] == "succeeded" and done["attempts"] == 2
    events = [h["event"] for h in done["history"]]
    assert events == ["submitted", "started", "requeued", "started", "succeeded"]
    assert f"(pid {victim_pid}) died" in done["history"][2]["reason"]
    runs = [r for r in _runs(data_dir) if r["tag"] == "victim"]
    assert [r["event"] for r in runs] == ["start", "start", "end"]
    assert runs[0]["pid"] == victim_pid and runs[2]["pid"] != victim_pid
    result = c._call("GET", f"/artefacts/{done['result']}/content")
    assert result["pid"] == runs[2]["pid"]


def test_many_clients_at_once_lose_no_job_and_run_none_twice(cluster):
    url, data_dir, _ = cluster
    setup = ScanrigClient(url)
    a = setup._call("POST", "/skeletons", content=json.dumps(skeleton_doc(0.0)))["id"]
    b = setup._call("POST", "/skeletons", content=json.dumps(skeleton_doc(40.0)))["id"]
    clients, per_client = 10, 3
    results, errors = [], []

    def one(i):
        try:
            with ScanrigClient(url, client_name=f"c{i}") as c:
                mine = [c.submit("match", skeleton_a=a, skeleton_b=b)["id"] if k % 2 else
                        c.submit("wait", steps=2, step_s=0.02, tag=f"{i}-{k}")["id"] for k in range(per_client)]
                results.extend(c.wait(j, 60, poll_s=0.05) for j in mine)
        except Exception as e:  # any failed request fails the test below
            errors.append(repr(e))
    threads = [threading.Thread(target=one, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(90)
    assert not errors
    assert len(results) == clients * per_client
    assert all(r["state"] == "succeeded" and r["attempts"] == 1 for r in results)
    assert setup.jobs(state="succeeded", limit=1)["total"] == clients * per_client
    runs = _runs(data_dir)
    tags = [r["tag"] for r in runs if r["event"] == "end"]
    assert len(tags) == len(set(tags)) == sum(1 for r in results if r["kind"] == "wait")


def _serve(data_dir, port):
    env = dict(os.environ, PYTHONPATH=str(ROOT), SCANRIG_JOB_PLUGINS='["tests.api_test_kinds"]',
               SCANRIG_SUPERVISE_S="0.2", SCANRIG_HEARTBEAT_S="0.2")
    proc = subprocess.Popen([sys.executable, "-c", "from api.server import serve; "
                             f"serve('127.0.0.1', {port}, {str(data_dir)!r}, None, 1)"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"

    def up():
        try:
            return httpx.get(url + "/api/v1/health", timeout=1).json()
        except httpx.HTTPError:
            return None
    assert wait_for(up, 30)["queue"] == "sqlite"
    return proc, ScanrigClient(url)


def test_serve_killed_mid_job_resumes_every_job_and_stops_cleanly_on_sigint(tmp_path):
    """`api.server.serve` (what `scanrig serve` calls): API and workers in one process over the
    SQLite queue. Killed -9 mid-job, a restart resumes every job; Ctrl-C lets the running job
    finish before it exits."""
    port = free_port()
    proc, c = _serve(tmp_path / "data", port)
    try:
        long = c.submit("wait", steps=30, step_s=0.05, tag="long")["id"]
        behind = c.submit("wait", steps=1, step_s=0.0, tag="behind")["id"]
        wait_for(lambda: c.job(long)["state"] == "running", 10)
        assert (tmp_path / "data" / "queue.sqlite3").exists()
        proc.kill()
        proc.wait()
    finally:
        stop_process(proc)
    proc, c = _serve(tmp_path / "data", port)
    try:
        a, b = c.wait(long, 30), c.wait(behind, 30)
        assert a["state"] == "succeeded" and a["attempts"] == 2
        assert "died during attempt 1 of 3" in a["history"][2]["reason"]
        assert b["state"] == "succeeded" and b["attempts"] == 1
        last = c.submit("wait", steps=10, step_s=0.1)["id"]
        wait_for(lambda: c.job(last)["state"] == "running", 10)
        proc.send_signal(signal.SIGINT)
        # uvicorn re-raises SIGINT once it has shut down, hence -SIGINT as well as 0.
        assert proc.wait(20) in (0, -signal.SIGINT)
        assert JobTable(Database(tmp_path / "data" / "scanrig.sqlite3")).get(last).state == "succeeded"
    finally:
        stop_process(proc)


def test_redis_losing_its_queue_loses_no_job(tmp_path):
    """Redis restarted without persistence (queue emptied), and down while a job is submitted:
    every job is still run, once."""
    port = free_port()
    first = redis_server(tmp_path, port)
    redis_url = first.__enter__()
    s = settings(tmp_path / "data", redis_url=redis_url, workers=0)
    with live_server(s) as url:
        c = ScanrigClient(url)
        queued = [c.submit("wait", steps=1, step_s=0.0, tag=f"q{i}")["id"] for i in range(3)]
        first.__exit__(None, None, None)
        during = c.submit("wait", steps=1, step_s=0.0, tag="down")  # Redis is down now
        assert during["state"] == "queued"
        with redis_server(tmp_path, port):
            worker = start_worker(s)
            try:
                done = [c.wait(j, 30) for j in queued + [during["id"]]]
            finally:
                stop_process(worker)
    assert all(j["state"] == "succeeded" and j["attempts"] == 1 for j in done)
    ends = [r["tag"] for r in _runs(s.data_dir) if r["event"] == "end"]
    assert sorted(ends) == ["down", "q0", "q1", "q2"]
