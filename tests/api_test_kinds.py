"""A job kind for fault tests of the queue (loaded with SCANRIG_JOB_PLUGINS=tests.api_test_kinds).

``wait`` takes a known time, reports progress at each step and appends one line per run to
``runs.log`` beside the job table, so a test can kill its worker mid-run and then count how
many runs started and which one completed. It also shows that adding a kind is one model and
one function.
"""
from __future__ import annotations

import json
import os
import time
from typing import Literal

from pydantic import Field

from api.storage import register_artefact_kind
from api.tasks import JobContext, JobParams, job_kind

register_artefact_kind("report", "application/json")


class WaitParams(JobParams):
    """Wait `steps` × `step_s` seconds, reporting progress after each step."""

    kind: Literal["wait"]
    steps: int = Field(10, ge=1, le=1000)
    step_s: float = Field(0.1, ge=0, le=10)
    tag: str = ""


@job_kind(WaitParams, inputs={})
def run_wait(ctx: JobContext, p: WaitParams):
    log = ctx.store.root.parent / "runs.log"
    with open(log, "a") as f:
        f.write(json.dumps({"event": "start", "tag": p.tag, "pid": os.getpid()}) + "\n")
    for i in range(p.steps):
        time.sleep(p.step_s)
        ctx.progress((i + 1) / p.steps, f"step {i + 1} of {p.steps}")
    with open(log, "a") as f:
        f.write(json.dumps({"event": "end", "tag": p.tag, "pid": os.getpid()}) + "\n")
    return ctx.store.put_json({"tag": p.tag, "pid": os.getpid(), "steps": p.steps}, "report",
                              f"wait-{p.tag or 'job'}.json")
