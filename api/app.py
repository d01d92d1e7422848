"""The FastAPI application: built from `Settings`, over one data dir and one rig.

`create_app` wires the parts (job queue and table, artefact store, rig control) into
``app.state`` for the dependencies of `api.deps`, mounts the routers under ``/api/v1`` and the
error mapping of `api.errors`. Its lifespan connects the rig, marks the scan sessions a previous
process left running as interrupted (resumable), puts back into the queue every queued job the
queue lost (a restart keeps every job), and runs the supervisor that finds jobs of dead
workers; at shutdown it interrupts the sessions still running before closing the rig.
"""
from __future__ import annotations

import logging
import threading
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI
from starlette.concurrency import run_in_threadpool

from api.deps import reject_unknown_query
from api.errors import install_error_handlers
from api.queue import JobQueue
from api.rig_control import RigControl
from api.routes import PREFIX, routers
from api.sessions import SessionManager
from api.settings import Settings

log = logging.getLogger(__name__)


def build_rig(settings: Settings):
    """The rig of `settings.rig_config`, or an all-simulated rig with a bare table."""
    from rig.config import RigDescription
    from rig.rig import Rig
    desc = RigDescription.load(settings.rig_config) if settings.rig_config else RigDescription.simulated()
    return Rig.from_description(desc)


class Supervisor:
    """A thread that sweeps the job table every `period_s` (see `JobQueue.supervise`)."""

    def __init__(self, queue: JobQueue, period_s: float) -> None:
        self.queue, self.period_s = queue, period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        # A fresh thread each time: one app may go through its lifespan more than once.
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, args=(self._stop,), name="job-supervisor",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _loop(self, stop: threading.Event) -> None:
        while not stop.wait(self.period_s):
            try:
                self.queue.supervise()
            except Exception:  # the next sweep tries again; a sweep must never end the thread
                log.exception("job supervisor: sweep failed")


def create_app(settings: Settings | None = None, queue: JobQueue | None = None,
               rig: RigControl | None = None) -> FastAPI:
    """The scanrig API.

    Parameters
    ----------
    settings : Settings, optional
        Default: from the environment.
    queue : JobQueue, optional
        Default: built from `settings`.
    rig : RigControl, optional
        Default: over `build_rig(settings)`.
    """
    settings = settings or Settings()
    if settings.auth_enabled and not settings.tokens:
        raise ValueError(f"authentication is on (bound to {settings.host}) but no tokens are "
                         "configured: set SCANRIG_TOKENS='{\"name\": \"secret\"}'")
    queue = queue or JobQueue(settings)
    rig = rig or RigControl(build_rig(settings), settings.rig_stop_timeout_s)
    supervisor = Supervisor(queue, settings.supervise_s)
    sessions = SessionManager(settings.data_dir / "sessions", rig, queue.store, settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await run_in_threadpool(rig.start)
        stale = await run_in_threadpool(sessions.mark_stale)
        if stale:
            log.warning("marked %d scan sessions of the last run interrupted", len(stale))
        lost = await run_in_threadpool(queue.requeue_lost)
        if lost:
            log.warning("re-enqueued %d queued jobs the queue had lost", len(lost))
        await run_in_threadpool(queue.supervise)
        supervisor.start()
        try:
            yield
        finally:
            supervisor.stop()
            await run_in_threadpool(sessions.shutdown)
            await run_in_threadpool(rig.close)

    app = FastAPI(title="scanrig", version="1.0.0", lifespan=lifespan,
                  dependencies=[Depends(reject_unknown_query)],
                  description="Structured-light scanner rig: devices, scan sessions, artefacts and the job queue.",
                  openapi_url=f"{PREFIX}/openapi.json", docs_url=f"{PREFIX}/docs", redoc_url=None)
    app.state.settings, app.state.queue, app.state.rig = settings, queue, rig
    app.state.sessions = sessions
    install_error_handlers(app)
    for r in routers():
        app.include_router(r, prefix=PREFIX)
    return app
