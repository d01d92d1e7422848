"""Progress of scan sessions and jobs of a running service, for a terminal: a tqdm bar per
session or job on a terminal, a line per step elsewhere (a log file, CI) so that output
stays readable without a cursor.

`follow_session` reads the session's server-sent events; `follow_jobs` polls several jobs
at once (each job's own event stream would need a connection per job).
"""
from __future__ import annotations

import sys
import time
from typing import Any, TextIO


class JobsFailed(RuntimeError):
    """Some followed jobs did not succeed; the message names each, its state and error."""


class _Lines:
    """What a bar shows, as a line each time the state, stage or quarter changes."""

    def __init__(self, desc: str, stream: TextIO) -> None:
        self.desc, self.stream, self.last = desc, stream, None

    def show(self, percent: float, detail: str) -> None:
        key = (detail.split(" ", 1)[0] if detail else "", int(percent // 25))
        if key != self.last:
            self.last = key
            print(f"{self.desc}: {percent:3.0f}% {detail}", file=self.stream, flush=True)

    def close(self) -> None:
        pass


class _Bar:
    def __init__(self, desc: str, position: int, stream: TextIO) -> None:
        from tqdm import tqdm
        self.tqdm = tqdm(total=100.0, desc=desc, position=position, leave=True, file=stream,
                         bar_format="{desc:<24} {bar}| {n:3.0f}% [{elapsed}]{postfix}")

    def show(self, percent: float, detail: str) -> None:
        self.tqdm.n = round(percent, 1)
        self.tqdm.set_postfix_str(detail[:48], refresh=False)
        self.tqdm.refresh()

    def close(self) -> None:
        self.tqdm.close()


def _bar(desc: str, position: int = 0, stream: TextIO | None = None) -> _Bar | _Lines:
    stream = stream or sys.stderr
    return _Bar(desc, position, stream) if stream.isatty() else _Lines(desc, stream)


def follow_session(client: Any, session_id: str, label: str, stream: TextIO | None = None) -> dict:
    """Show a session's progress until it ends (done, cancelled, interrupted or failed).

    Parameters
    ----------
    client : api.client.ScanrigClient
    session_id : str
    label : str
        What the bar is called (e.g. ``"scan walk"``).

    Returns
    -------
    dict
        The session's final record (`ScanrigClient.session`).
    """
    bar = _bar(label, 0, stream)
    try:
        for snap in client.session_events(session_id):
            p = snap.get("progress") or {}
            detail = snap.get("state", "")
            if p and detail in ("running", "merging"):
                detail = f"{p.get('stage', '')} view {int(p.get('view', 0)) + 1}/{p.get('n_views', '?')}"
            bar.show(100.0 * float(p.get("fraction", 0.0)), detail)
        final = client.session(session_id)
        bar.show(100.0 if final["state"] == "done" else bar_percent(final), final["state"])
    finally:
        bar.close()
    return final


def bar_percent(session: dict) -> float:
    """Share of a session's views done, per cent."""
    views = session.get("views") or []
    return 100.0 * sum(v["state"] == "done" for v in views) / max(1, len(views))


def follow_jobs(client: Any, jobs: dict[str, str], timeout_s: float = 3600.0, poll_s: float = 0.25,
                stream: TextIO | None = None) -> dict[str, dict]:
    """Show several jobs' progress at once, a bar each, until all have ended.

    Parameters
    ----------
    client : api.client.ScanrigClient
    jobs : dict
        Label -> job id.

    Returns
    -------
    dict
        Label -> the job's final record, every one succeeded.

    Raises
    ------
    JobsFailed
        Naming each job that failed or was cancelled, with its error.
    TimeoutError
        Some job had not ended after `timeout_s`.
    """
    from api.jobs import TERMINAL

    bars = {label: _bar(label, i, stream) for i, label in enumerate(jobs)}
    done: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    try:
        while len(done) < len(jobs):
            for label, job_id in jobs.items():
                if label in done:
                    continue
                j = client.job(job_id)
                bars[label].show(100.0 * j["progress"], j["message"] or j["state"])
                if j["state"] in TERMINAL:
                    done[label] = j
            if len(done) < len(jobs):
                if time.monotonic() > deadline:
                    raise TimeoutError(f"jobs {sorted(set(jobs) - set(done))} had not ended after {timeout_s} s")
                time.sleep(poll_s)
    finally:
        for b in bars.values():
            b.close()
    failed = {label: j for label, j in done.items() if j["state"] != "succeeded"}
    if failed:
        raise JobsFailed("; ".join(f"{label} job {j['id']} {j['state']}: {j['error']}"
                                   for label, j in failed.items()))
    return done
