"""Server-sent events of a changing record (a job now; a scan session later).

The stream polls a snapshot function and sends an event each time the snapshot changes, then
ends after the first terminal snapshot. Polling our own table (rather than a pub/sub channel)
means any API replica can serve any job's events and a restarted API loses nothing: the table
is the truth. A comment line every `keepalive_s` keeps proxies from closing an idle stream.

Wire format (https://html.spec.whatwg.org/multipage/server-sent-events.html)::

    id: 3
    event: job
    data: {"id": "...", "state": "running", "progress": 0.4, ...}

"""
from __future__ import annotations

import asyncio
import json
import time
from typing import AsyncIterator, Callable

from fastapi.responses import StreamingResponse


async def poll_events(snapshot: Callable[[], dict], terminal: Callable[[dict], bool], event: str,
                      poll_s: float = 0.2, keepalive_s: float = 15.0,
                      ignore: tuple[str, ...] = ("heartbeat",)) -> AsyncIterator[str]:
    """Yield SSE frames of `snapshot()` whenever it changes (fields in `ignore` aside)."""
    last = None
    seq = 0
    quiet_since = time.monotonic()
    while True:
        snap = snapshot()
        key = json.dumps({k: v for k, v in snap.items() if k not in ignore}, sort_keys=True, default=str)
        if key != last:
            last = key
            seq += 1
            quiet_since = time.monotonic()
            yield f"id: {seq}\nevent: {event}\ndata: {json.dumps(snap, default=str)}\n\n"
            if terminal(snap):
                return
        elif time.monotonic() - quiet_since > keepalive_s:
            quiet_since = time.monotonic()
            yield ": keep-alive\n\n"
        await asyncio.sleep(poll_s)


def sse_response(frames: AsyncIterator[str]) -> StreamingResponse:
    return StreamingResponse(frames, media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
