"""`serve`: the API and (optionally) job workers in one process.

uvicorn serves the app on the main thread; a Huey consumer with `workers` threads runs beside
it, so a single machine needs nothing else (SqliteHuey in the data dir). With a Redis URL,
more workers run anywhere as ``python -m api.queue`` and `workers` may be 0.
"""
from __future__ import annotations

import logging
from pathlib import Path

import uvicorn

from api.app import create_app
from api.queue import JobQueue
from api.settings import Settings

log = logging.getLogger(__name__)


def serve(host: str | None = None, port: int | None = None, data_dir: str | Path | None = None,
          redis_url: str | None = None, workers: int | None = None) -> None:
    """Run the scanrig service until interrupted.

    Parameters
    ----------
    host, port : where the API listens (default $SCANRIG_HOST / $SCANRIG_PORT, 127.0.0.1:8000);
        a non-loopback host turns bearer-token auth on.
    data_dir : artefacts, job table and SQLite queue (default $SCANRIG_DATA_DIR).
    redis_url : use RedisHuey (default $SCANRIG_REDIS_URL; SqliteHuey when unset).
    workers : Huey worker threads in this process (default $SCANRIG_WORKERS, 2).
    """
    overrides = {k: v for k, v in {"host": host, "port": port, "data_dir": data_dir,
                                   "redis_url": redis_url, "workers": workers}.items() if v is not None}
    settings = Settings(**overrides)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    queue = JobQueue(settings)
    app = create_app(settings, queue)
    consumer = queue.consumer(settings.workers, embedded=True) if settings.workers > 0 else None
    if consumer is not None:
        consumer.start()  # uvicorn owns the signals; its shutdown stops the consumer below
    try:
        uvicorn.Server(uvicorn.Config(app, host=settings.host, port=settings.port,
                                      log_level="info", timeout_graceful_shutdown=5)).run()
    finally:
        if consumer is not None:
            consumer.stop(graceful=True)


def main(argv: list[str] | None = None) -> None:
    """``python -m api.server`` (the API container's command); flags override $SCANRIG_*."""
    import argparse
    p = argparse.ArgumentParser(prog="python -m api.server", description="the scanrig service")
    p.add_argument("--host")
    p.add_argument("--port", type=int)
    p.add_argument("--data-dir")
    p.add_argument("--redis-url")
    p.add_argument("--workers", type=int, help="job worker threads in this process")
    a = p.parse_args(argv)
    s = Settings()
    serve(a.host or s.host, a.port if a.port is not None else s.port, a.data_dir, a.redis_url, a.workers)


if __name__ == "__main__":
    main()
