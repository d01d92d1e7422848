"""Load on the scanrig service: 50 clients submitting jobs and polling them at once.

Runs the service as it is deployed, in a subprocess: `api.server.serve` with SqliteHuey and
two in-process workers, and (when redis-server is installed) the API over Redis with two
worker processes. Each client uploads nothing (the two skeletons are uploaded once), submits
`--jobs` match jobs, and polls each until it ends. Prints one JSON object per line: failed
requests, lost jobs, jobs run more than once, throughput and latencies; the peer is the same
matches computed in one process with `skeleton.matching.match_skeletons`, no service.

    .venv/bin/python bench/bench_api_load.py --clients 50 --jobs 4
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from api_fixtures import skeleton_doc  # noqa: E402  (the figure the API tests use)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_up(url: str, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/api/v1/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"service at {url} did not come up")


def start(mode: str, data: Path) -> tuple[str, list[subprocess.Popen]]:
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), SCANRIG_DATA_DIR=str(data))
    procs = []
    if mode == "redis":
        rport = free_port()
        procs.append(subprocess.Popen([shutil.which("redis-server"), "--port", str(rport), "--bind", "127.0.0.1",
                                       "--save", "", "--appendonly", "no"], stdout=subprocess.DEVNULL))
        env["SCANRIG_REDIS_URL"] = f"redis://127.0.0.1:{rport}/0"
        time.sleep(0.3)
        for _ in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "api.queue", "--workers", "1"], cwd=ROOT, env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        workers = 0
    else:
        workers = 2
    procs.append(subprocess.Popen(
        [sys.executable, "-c", f"from api.server import serve; serve('127.0.0.1', {port}, workers={workers})"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    url = f"http://127.0.0.1:{port}"
    wait_up(url)
    return url, procs


def stop(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        p.terminate()
    for p in procs:
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_load(url: str, clients: int, jobs: int) -> dict:
    with httpx.Client(base_url=url + "/api/v1", timeout=60) as h:
        a = h.post("/skeletons", content=json.dumps(skeleton_doc(0.0))).json()["id"]
        b = h.post("/skeletons", content=json.dumps(skeleton_doc(40.0))).json()["id"]
    latencies: list[float] = []
    turnaround: list[float] = []
    failures: list[str] = []
    finals: list[dict] = []
    lock = threading.Lock()
    barrier = threading.Barrier(clients)

    def call(h: httpx.Client, method: str, path: str, **kw) -> httpx.Response | None:
        t = time.perf_counter()
        try:
            r = h.request(method, path, **kw)
        except httpx.HTTPError as e:
            with lock:
                failures.append(f"{method} {path}: {e!r}")
            return None
        with lock:
            latencies.append(time.perf_counter() - t)
            if r.status_code >= 400:
                failures.append(f"{method} {path}: {r.status_code} {r.text[:200]}")
        return r if r.status_code < 400 else None

    def client(i: int) -> None:
        with httpx.Client(base_url=url + "/api/v1", timeout=60, headers={"X-Scanrig-Client": f"c{i}"}) as h:
            barrier.wait()
            started = {}
            for k in range(jobs):
                r = call(h, "POST", "/jobs", json={"kind": "match", "skeleton_a": a, "skeleton_b": b})
                if r is not None:
                    started[r.json()["id"]] = time.perf_counter()
            pending = set(started)
            while pending:
                time.sleep(0.1)
                for j in list(pending):
                    r = call(h, "GET", f"/jobs/{j}")
                    if r is not None and r.json()["state"] in ("succeeded", "failed", "cancelled"):
                        pending.discard(j)
                        with lock:
                            finals.append(r.json())
                            turnaround.append(time.perf_counter() - started[j])

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    with httpx.Client(base_url=url + "/api/v1", timeout=60) as h:
        total = h.get("/jobs", params={"kind": "match", "limit": 1}).json()["total"]
    return {"wall_s": wall, "latencies": latencies, "turnaround": turnaround, "failures": failures,
            "finals": finals, "submitted": clients * jobs, "in_table": total}


def direct_rate(n: int) -> float:
    from skeleton.matching import match_skeletons
    from skeleton.model import Skeleton
    sa, sb = Skeleton.from_json(skeleton_doc(0.0)), Skeleton.from_json(skeleton_doc(40.0))
    t = time.perf_counter()
    for _ in range(n):
        json.dumps(match_skeletons(sa.nodes, sa.edges, sb.nodes, sb.edges).to_json(), default=lambda v: v.item())
    return n / (time.perf_counter() - t)


def emit(figure: str, value: float, unit: str, peer: str | None = None, peer_value: float | None = None) -> None:
    ratio = None if peer_value in (None, 0) else value / peer_value
    print(json.dumps({"figure": figure, "value": round(value, 4), "unit": unit, "peer": peer,
                      "peer_value": None if peer_value is None else round(peer_value, 4),
                      "ratio": None if ratio is None else round(ratio, 4)}), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--jobs", type=int, default=4, help="jobs per client")
    p.add_argument("--modes", default="sqlite,redis")
    a = p.parse_args()
    peer = direct_rate(max(20, a.jobs * 5))
    for mode in a.modes.split(","):
        if mode == "redis" and not shutil.which("redis-server"):
            print(json.dumps({"figure": "api_load_redis", "skipped": "redis-server not installed"}))
            continue
        data = Path(tempfile.mkdtemp(prefix=f"bench-api-{mode}-"))
        url, procs = start(mode, data)
        try:
            res = run_load(url, a.clients, a.jobs)
        finally:
            stop(procs)
            shutil.rmtree(data, ignore_errors=True)
        finals = res["finals"]
        ok = sum(1 for j in finals if j["state"] == "succeeded")
        lat, turn = np.array(res["latencies"]), np.array(res["turnaround"] or [np.nan])
        tag = f"api_load_{mode}_{a.clients}clients"
        emit(f"{tag}_failed_requests", len(res["failures"]), "requests")
        emit(f"{tag}_lost_jobs", res["submitted"] - ok, "jobs")
        emit(f"{tag}_jobs_run_more_than_once", sum(1 for j in finals if j["attempts"] != 1), "jobs")
        emit(f"{tag}_jobs_in_table", res["in_table"], "jobs")
        emit(f"{tag}_throughput", ok / res["wall_s"], "jobs/s", "match_skeletons in one process", peer)
        emit(f"{tag}_request_latency_p50", float(np.percentile(lat, 50)) * 1e3, "ms")
        emit(f"{tag}_request_latency_p95", float(np.percentile(lat, 95)) * 1e3, "ms")
        emit(f"{tag}_job_turnaround_p50", float(np.percentile(turn, 50)), "s")
        emit(f"{tag}_job_turnaround_p95", float(np.percentile(turn, 95)), "s")
        for f in res["failures"][:5]:
            print(json.dumps({"figure": f"{tag}_failure_sample", "detail": f}))


if __name__ == "__main__":
    main()
