"""Jobs: submit, list (filter by kind and state, paginated), get with progress, cancel, retry,
and follow as server-sent events.

The submit body is the discriminated union (on ``kind``) of the registered kinds' parameter
models, so the OpenAPI schema documents every kind and a wrong parameter is a 422 naming it.
"""
# No `from __future__ import annotations`: the submit body type is built at run time and
# FastAPI must see it as an object, not a string naming a local.
import logging
from typing import Annotated, Union

from fastapi import APIRouter, Body, Depends, Path, Query
from fastapi.responses import StreamingResponse
from pydantic import Field

from api.auth import Caller, get_caller
from api.deps import get_queue, get_settings, get_store, get_table
from api.errors import InvalidInput, NotFound
from api.events import poll_events, sse_response
from api.jobs import TERMINAL, JobTable
from api.schemas import ERRORS, JobKindOut, JobList, JobOut, JobState
from api.settings import Settings
from api.storage import ArtefactStore
from api.tasks import KINDS, JobParams

log = logging.getLogger(__name__)

_JOB_ID = Path(pattern=r"^[0-9a-f]{32}$", description="job id (32 hex digits)")


def _check_inputs(params: JobParams, store: ArtefactStore) -> None:
    """Every artefact a job names must exist and be of the kind it needs (optional inputs
    left out are None)."""
    for field, kind in KINDS[params.kind].inputs.items():
        value = getattr(params, field)
        if value is None:
            continue
        refs = [(f"body.{field}", value)] if isinstance(value, str) else \
            [(f"body.{field}.{i}", v) for i, v in enumerate(value)]
        for where, ident in refs:
            try:
                store.get(ident, kind, where)
            except NotFound:
                raise InvalidInput(f"{ident} is not a {kind} in the store", where, "unknown_input") from None


def _enqueue(queue, job_id: str) -> None:
    """Hand the job to the queue. The job table already holds it, so a queue that is down
    (Redis restarting) does not lose it: the supervisor enqueues it once the queue is back."""
    try:
        queue.enqueue(job_id)
    except Exception as e:
        log.error("job %s: recorded but not enqueued (%s: %s); the supervisor will retry",
                  job_id, type(e).__name__, e)


def build_router() -> APIRouter:
    """The jobs router for the kinds registered now (call after plugins are loaded)."""
    router = APIRouter(prefix="/jobs", tags=["jobs"], responses=ERRORS)
    models = tuple(k.params for k in KINDS.values())
    Submit = Annotated[Union[models], Field(discriminator="kind")] if len(models) > 1 else models[0]

    @router.post("", response_model=JobOut, status_code=201, summary="Submit a job")
    def submit(params: Annotated[Submit, Body()], store: ArtefactStore = Depends(get_store),
               table: JobTable = Depends(get_table), queue=Depends(get_queue),
               settings: Settings = Depends(get_settings), caller: Caller = Depends(get_caller)) -> JobOut:
        _check_inputs(params, store)
        job = table.submit(params.kind, params.model_dump(mode="json"), caller.name,
                           settings.job_max_attempts)
        _enqueue(queue, job.id)
        return JobOut.of(job)

    @router.get("/kinds", response_model=list[JobKindOut], summary="The job kinds and their parameters")
    def kinds(caller: Caller = Depends(get_caller)) -> list[JobKindOut]:
        return [JobKindOut(kind=k.name, description=(k.params.__doc__ or "").strip(), inputs=k.inputs,
                           params_schema=k.params.model_json_schema()) for k in KINDS.values()]

    @router.get("", response_model=JobList, summary="List jobs, oldest first")
    def list_jobs(kind: str | None = Query(None, max_length=64), state: JobState | None = None,
                  limit: int = Query(50, ge=1, le=1000), offset: int = Query(0, ge=0, le=2**53),
                  table: JobTable = Depends(get_table), caller: Caller = Depends(get_caller)) -> JobList:
        items, total = table.list(kind, state, limit, offset)
        return JobList(items=[JobOut.of(j) for j in items], total=total, limit=limit, offset=offset)

    @router.get("/{job_id}", response_model=JobOut, summary="A job, with its progress")
    def get_job(job_id: str = _JOB_ID, table: JobTable = Depends(get_table),
                caller: Caller = Depends(get_caller)) -> JobOut:
        return JobOut.of(table.get(job_id))

    @router.post("/{job_id}/cancel", response_model=JobOut, summary="Cancel a queued or running job")
    def cancel(job_id: str = _JOB_ID, table: JobTable = Depends(get_table),
               caller: Caller = Depends(get_caller)) -> JobOut:
        return JobOut.of(table.cancel(job_id, caller.name))

    @router.post("/{job_id}/retry", response_model=JobOut, summary="Queue a failed or cancelled job again")
    def retry(job_id: str = _JOB_ID, table: JobTable = Depends(get_table), queue=Depends(get_queue),
              caller: Caller = Depends(get_caller)) -> JobOut:
        job = table.retry(job_id, caller.name)
        _enqueue(queue, job.id)
        return JobOut.of(job)

    @router.get("/{job_id}/events", summary="Follow a job: server-sent events until it ends",
                response_class=StreamingResponse,
                responses={200: {"content": {"text/event-stream": {}}}})
    async def events(job_id: str = _JOB_ID, poll_s: float = Query(0.2, ge=0.05, le=10),
                     table: JobTable = Depends(get_table), caller: Caller = Depends(get_caller)):
        table.get(job_id)  # 404 before the stream starts

        def snapshot() -> dict:
            return JobOut.of(table.get(job_id)).model_dump(mode="json", exclude={"history", "params"})

        return sse_response(poll_events(snapshot, lambda s: s["state"] in TERMINAL, "job", poll_s))

    return router
