"""Building blocks of the API tests: a service over a tmp data dir, real uvicorn on a loopback
port, a real redis-server, worker processes, and inputs (skeleton documents, PLY files)."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import uvicorn

from api.app import create_app
from api.queue import JobQueue
from api.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = "tests.api_test_kinds"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def settings(data_dir: Path, **kw) -> Settings:
    base = dict(data_dir=data_dir, supervise_s=0.2, heartbeat_s=0.2, stale_after_s=5.0,
                lost_after_s=1.0, job_plugins=[PLUGIN])
    base.update(kw)
    return Settings(**base)


@contextlib.contextmanager
def running_workers(queue: JobQueue, n: int) -> Iterator[None]:
    """Huey thread workers inside this process."""
    consumer = queue.consumer(n, embedded=True)
    consumer.start()
    try:
        yield
    finally:
        consumer.stop(graceful=True)


@contextlib.contextmanager
def live_server(s: Settings, queue: JobQueue | None = None) -> Iterator[str]:
    """uvicorn serving the app on a loopback port, in a thread; yields the base URL."""
    app = create_app(s, queue)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           timeout_graceful_shutdown=1))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline or not t.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        t.join(10)


def redis_binary() -> str | None:
    """redis-server, installed from Debian if missing; None if that is impossible."""
    found = shutil.which("redis-server")
    if found:
        return found
    if os.geteuid() == 0 and shutil.which("apt-get"):
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        install = ["apt-get", "install", "-y", "-q", "redis-server"]
        if subprocess.run(install, capture_output=True, timeout=300, env=env).returncode != 0:
            # A fresh machine may have no package lists yet.
            subprocess.run(["apt-get", "update", "-q"], capture_output=True, timeout=300, env=env)
            subprocess.run(install, capture_output=True, timeout=300, env=env)
    return shutil.which("redis-server")


@contextlib.contextmanager
def redis_server(tmp: Path, port: int | None = None) -> Iterator[str]:
    """A redis-server on a loopback port (without persistence: a restart loses the queue)."""
    binary = redis_binary()
    if binary is None:
        import pytest
        pytest.skip("redis-server is not installed and apt-get install redis-server is not possible here")
    port = port or free_port()
    proc = subprocess.Popen([binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                             "--appendonly", "no", "--dir", str(tmp)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), 0.2) as c:
                    c.sendall(b"PING\r\n")
                    if c.recv(16).startswith(b"+PONG"):
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("redis-server did not answer PING")
            time.sleep(0.05)
        yield f"redis://127.0.0.1:{port}/0"
    finally:
        proc.terminate()
        proc.wait(10)


def start_worker(s: Settings, threads: int = 1) -> subprocess.Popen:
    """A worker process: the Huey consumer of `api.queue`, configured by environment."""
    env = dict(os.environ, SCANRIG_DATA_DIR=str(s.data_dir), SCANRIG_HEARTBEAT_S=str(s.heartbeat_s),
               SCANRIG_JOB_PLUGINS=json.dumps(s.job_plugins), PYTHONPATH=str(ROOT))
    if s.redis_url:
        env["SCANRIG_REDIS_URL"] = s.redis_url
    s.data_dir.mkdir(parents=True, exist_ok=True)
    log = open(s.data_dir / f"worker-{time.monotonic_ns()}.log", "wb")
    return subprocess.Popen([sys.executable, "-m", "api.queue", "--workers", str(threads)], cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=log,
                            start_new_session=True)


def stop_process(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def skeleton_doc(bend_deg: float = 0.0, arms: int = 2) -> dict:
    """A small figure: a spine of 5 nodes with `arms` two-segment arms off node 3, the left
    elbow bent by `bend_deg`."""
    nodes = [[0.0, 0.0, 20.0 * i] for i in range(5)]
    edges = [[i, i + 1] for i in range(4)]
    for k in range(arms):
        side = 1 if k % 2 == 0 else -1
        b = np.radians(bend_deg) if k == 0 else 0.0
        shoulder = [side * 20.0, 0.0, 60.0]
        hand = [shoulder[0] + side * 20.0 * np.cos(b), 0.0, 60.0 - 20.0 * np.sin(b)]
        nodes += [shoulder, hand]
        edges += [[3, len(nodes) - 2], [len(nodes) - 2, len(nodes) - 1]]
    return {"format": "scanrig.skeleton/v1", "units": "mm", "root": 0,
            "nodes": [{"id": i, "xyz": [float(c) for c in p]} for i, p in enumerate(nodes)],
            "edges": edges}


def write_ply(path: Path, points: np.ndarray, ascii: bool = False) -> Path:
    """A PLY written by open3d (the project's PLY writer)."""
    import open3d as o3d
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=ascii):
        raise OSError(f"open3d could not write {path}")
    return path


def wait_for(predicate, timeout_s: float = 20.0, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        v = predicate()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met in time")
        time.sleep(poll_s)
