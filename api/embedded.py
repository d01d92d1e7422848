"""The service inside another program: the API on a loopback port and its job workers, in
threads of the calling process, for as long as a ``with`` block lasts.

What `scanrig serve` runs, minus the signal handling: the same `create_app`, the same Huey
queue (SqliteHuey in the data dir unless the settings name a Redis), the same workers. The
demo drives every stage through it with `api.client.ScanrigClient`, so it exercises exactly
what a lab UI would talk to::

    with EmbeddedService(Settings(data_dir=out / "service")) as url:
        client = ScanrigClient(url)
"""
from __future__ import annotations

import logging
import socket
import threading
import time
from typing import Any

import uvicorn

from api.app import create_app
from api.queue import JobQueue
from api.rig_control import RigControl
from api.settings import Settings

log = logging.getLogger(__name__)


class EmbeddedService:
    """Serve the scanrig API on ``127.0.0.1`` (a free port) with `settings.workers` job
    threads, while the ``with`` block runs; ``__enter__`` returns the base URL.

    Parameters
    ----------
    settings : Settings
        Its host must be loopback (nothing outside this machine is meant to reach an
        embedded service); its port is ignored: the OS picks a free one.
    rig : RigControl, optional
        Default: the rig of `settings` (see `api.app.build_rig`).
    start_timeout_s : float
        Longest wait for uvicorn to accept connections.
    """

    def __init__(self, settings: Settings, rig: RigControl | None = None,
                 start_timeout_s: float = 30.0) -> None:
        if settings.auth_enabled:
            raise ValueError("EmbeddedService: settings turn authentication on; an embedded "
                             f"service binds to loopback only (host = {settings.host!r})")
        self.settings = settings
        self.queue = JobQueue(settings)
        self.app = create_app(settings, self.queue, rig)
        self.start_timeout_s = start_timeout_s
        self.url: str | None = None
        self._consumer: Any = None
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> str:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))  # bound before uvicorn starts: no race for the port
        port = sock.getsockname()[1]
        self._server = uvicorn.Server(uvicorn.Config(self.app, log_level="warning",
                                                     timeout_graceful_shutdown=2))
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]},
                                        name="scanrig-api", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self._server.should_exit = True
                raise RuntimeError(f"the embedded scanrig service did not start within "
                                   f"{self.start_timeout_s} s")
            time.sleep(0.02)
        if self.settings.workers > 0:
            self._consumer = self.queue.consumer(self.settings.workers, embedded=True)
            self._consumer.start()
        self.url = f"http://127.0.0.1:{port}"
        log.info("embedded scanrig service at %s (data in %s)", self.url, self.settings.data_dir)
        return self.url

    def __exit__(self, *exc: Any) -> None:
        if self._consumer is not None:
            self._consumer.stop(graceful=True)
            self._consumer = None
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(15)
        self.url = None
