"""The job queue: Huey carries job ids to workers; the job table remembers everything else.

SqliteHuey (a file in the data dir) by default, with the consumer inside `serve`; RedisHuey
when `Settings.redis_url` is set, so worker processes on this or other machines share the
queue. Either way the same single task runs: `JobQueue.execute(job_id)`, which claims the
job in the job table, runs its kind (`api.tasks`), heartbeats while it runs and records the
result. Huey's own retries and result store are off: a message lost with a killed worker is
found again by `supervise` (dead worker → re-queued) and `requeue_lost` (queued in the table
but in no queue), and a duplicate message is harmless because only one claim can win.

Run a worker process (the container command of a worker replica)::

    python -m api.queue --data-dir /data --redis-url redis://redis:6379/0 --workers 2
"""
from __future__ import annotations

import argparse
import logging
import os
import socket
import threading
import time

from huey import RedisHuey, SqliteHuey
from huey.api import Huey
from huey.consumer import Consumer
from pydantic import ValidationError

from api.db import Database
from api.jobs import JobTable, Lease, LeaseLost
from api.settings import Settings
from api.storage import ArtefactStore
from api.tasks import KINDS, JobContext, JobFailed, load_plugins

log = logging.getLogger(__name__)

TASK_NAME = "scanrig.run_job"


def make_huey(settings: Settings) -> Huey:
    """RedisHuey for a configured Redis URL, else SqliteHuey in the data dir."""
    if settings.redis_url:
        return RedisHuey("scanrig", url=settings.redis_url, results=False)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return SqliteHuey("scanrig", filename=str(settings.queue_path), results=False)


class EmbeddedConsumer(Consumer):
    """A Huey consumer inside a process whose signals belong to someone else (uvicorn, a
    test runner): `start` runs the workers without taking over SIGINT / SIGTERM."""

    def _set_signal_handlers(self) -> None:
        pass


class JobQueue:
    """Job table, artefact store and Huey queue of one data dir, and the task that runs jobs."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        load_plugins(settings.job_plugins)
        self.db = Database(settings.db_path, settings.sqlite_journal)
        self.table = JobTable(self.db)
        self.store = ArtefactStore(settings.artefact_dir, self.db)
        self.huey = make_huey(settings)
        self._task = self.huey.task(name=TASK_NAME)(self.execute)
        self.host = socket.gethostname()
        self._next_lost_check = 0.0

    # -- producer side ------------------------------------------------------------------------
    def enqueue(self, job_id: str) -> None:
        self._task(job_id)

    def pending_ids(self) -> set[str]:
        return {t.args[0] for t in self.huey.pending() if t.name == TASK_NAME and t.args}

    def requeue_lost(self, min_age_s: float = 0.0) -> list[str]:
        """Enqueue jobs queued in the table (for at least `min_age_s`) that no queue holds.

        A job popped by a worker but not yet claimed looks lost for a moment; enqueueing it
        again is harmless (the second delivery finds it claimed)."""
        queued = self.table.queued_before(time.time() - min_age_s)
        if not queued:
            return []
        pending = self.pending_ids()
        lost = [j for j in queued if j not in pending]
        for j in lost:
            self.enqueue(j)
        return lost

    def supervise(self) -> list[str]:
        """One sweep: re-queue the jobs of dead workers, and (every `lost_after_s` / 2, as it
        reads the whole queue) the jobs the queue lost."""
        again = self.table.sweep(self.settings.stale_after_s, self.host, self.settings.job_timeout_s)
        for j in again:
            log.warning("job %s: its worker died; queued again", j)
            self.enqueue(j)
        lost = []
        if time.monotonic() >= self._next_lost_check:
            self._next_lost_check = time.monotonic() + self.settings.lost_after_s / 2
            lost = self.requeue_lost(min_age_s=self.settings.lost_after_s)
            for j in lost:
                log.warning("job %s: queued but missing from the queue; enqueued again", j)
        return again + lost

    # -- consumer side ------------------------------------------------------------------------
    def consumer(self, workers: int, embedded: bool = False) -> Consumer:
        """A thread-worker consumer; `embedded` for one started inside another server."""
        cls = EmbeddedConsumer if embedded else Consumer
        return cls(self.huey, workers=workers, worker_type="thread", periodic=False,
                   initial_delay=0.05, backoff=1.5, max_delay=0.5,
                   shutdown_timeout=self.settings.shutdown_timeout_s)

    def execute(self, job_id: str) -> None:
        """Run one delivery of job `job_id` (the Huey task)."""
        worker = f"{self.host}:{os.getpid()}:{threading.current_thread().name}"
        lease = self.table.claim(job_id, worker, os.getpid(), self.host)
        if lease is None:
            log.info("job %s: not queued any more; delivery dropped", job_id)
            return
        stop = threading.Event()
        beat = threading.Thread(target=self._heartbeat, args=(lease, stop), daemon=True,
                                name=f"heartbeat-{job_id[:8]}")
        beat.start()
        try:
            self._run(lease, job_id)
        finally:
            stop.set()
            beat.join()

    def _heartbeat(self, lease: Lease, stop: threading.Event) -> None:
        while not stop.wait(self.settings.heartbeat_s):
            try:
                self.table.heartbeat(lease)
            except LeaseLost:
                return
            except Exception as e:  # a busy database must not kill the heartbeat for good
                log.warning("job %s: heartbeat failed: %s", lease.job_id, e)

    def _run(self, lease: Lease, job_id: str) -> None:
        job = self.table.get(job_id)
        try:
            kind = KINDS.get(job.kind)
            if kind is None:
                raise JobFailed(f"job kind {job.kind!r} is not known to worker {lease.worker} "
                                f"(known: {sorted(KINDS)})")
            params = kind.params.model_validate(job.params)
            ctx = JobContext(self.store, lambda f, m="": self.table.heartbeat(lease, f, m),
                             self.settings.max_cloud_points)
            ctx.progress(0.0, "started")
            artefact = kind.run(ctx, params)
            self.table.finish(lease, artefact.id)
        except LeaseLost as e:
            log.info("%s; its run is dropped", e)
        except (JobFailed, ValidationError) as e:
            self._fail(lease, str(e))
        except FileNotFoundError as e:
            self._fail(lease, f"input artefact missing from the store: {e.filename}")
        except Exception as e:
            log.exception("job %s failed", job_id)
            self._fail(lease, f"{type(e).__name__}: {e}")

    def _fail(self, lease: Lease, error: str) -> None:
        try:
            self.table.fail(lease, error)
        except LeaseLost as e:
            log.info("%s; its failure is dropped", e)


def run_worker(settings: Settings, workers: int) -> None:
    """Consume jobs until SIGINT (finish running jobs) or SIGTERM (stop now)."""
    queue = JobQueue(settings)
    log.info("worker pid %d: %d threads on %s", os.getpid(), workers,
             settings.redis_url and "redis" or settings.queue_path)
    queue.consumer(workers).run()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m api.queue", description="a scanrig job worker")
    p.add_argument("--data-dir", help="shared data dir (default $SCANRIG_DATA_DIR)")
    p.add_argument("--redis-url", help="queue (default $SCANRIG_REDIS_URL, else the SQLite queue)")
    p.add_argument("--workers", type=int, help="worker threads (default $SCANRIG_WORKERS)")
    a = p.parse_args(argv)
    overrides = {k: v for k, v in {"data_dir": a.data_dir, "redis_url": a.redis_url,
                                   "workers": a.workers}.items() if v is not None}
    settings = Settings(**overrides)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    run_worker(settings, settings.workers)


if __name__ == "__main__":
    # Run the copy imported as `api.queue`: Huey names tasks by module, and API and workers
    # must agree on "api.queue.scanrig.run_job", not "__main__.…".
    from api.queue import main as _main
    _main()
