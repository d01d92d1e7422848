"""Request and response bodies of the HTTP API (pydantic v2; the OpenAPI schema is built from them).

Job parameters are not here: each job kind declares its own model in `api.tasks`, and the
submit body is their discriminated union. Angles are degrees at this surface (what an operator
types); times are ISO 8601 UTC.
"""
from __future__ import annotations

from datetime import datetime, timezone
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from api.jobs import STATES, Job
from api.storage import Artefact


def _when(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, timezone.utc)


class FieldError(BaseModel):
    field: str = Field(description="where: body.x, query.y, path.z, header.w")
    reason: str


class ErrorBody(BaseModel):
    error: str = Field(description="machine-readable code, e.g. invalid, not_found, rig_busy")
    message: str
    fields: list[FieldError] = []


ERRORS = {code: {"model": ErrorBody} for code in (401, 404, 405, 409, 413, 422)}


class Page(BaseModel):
    total: int
    limit: int
    offset: int


# -- artefacts ---------------------------------------------------------------------------------

class ArtefactOut(BaseModel):
    id: str = Field(description="sha256 of the content, hex")
    kind: str
    name: str
    size: int = Field(description="bytes")
    created: datetime
    media_type: str
    meta: dict[str, Any]
    content_url: str

    @staticmethod
    def of(a: Artefact) -> "ArtefactOut":
        return ArtefactOut(id=a.id, kind=a.kind, name=a.name, size=a.size, created=_when(a.created),
                           media_type=a.media_type, meta=a.meta,
                           content_url=f"/api/v1/artefacts/{a.id}/content")


class ArtefactList(Page):
    items: list[ArtefactOut]


# -- jobs -------------------------------------------------------------------------------------

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
assert set(JobState.__args__) == set(STATES)


class JobOut(BaseModel):
    id: str
    kind: str
    state: JobState
    params: dict[str, Any]
    owner: str
    progress: float = Field(ge=0, le=1)
    message: str
    result: str | None = Field(description="artefact id of the result, once succeeded")
    result_url: str | None
    error: str | None
    attempts: int
    max_attempts: int
    created: datetime
    queued_at: datetime
    started: datetime | None
    finished: datetime | None
    worker: str | None
    heartbeat: datetime | None
    history: list[dict[str, Any]]

    @staticmethod
    def of(j: Job) -> "JobOut":
        return JobOut(
            id=j.id, kind=j.kind, state=j.state, params=j.params, owner=j.owner, progress=j.progress,
            message=j.message, result=j.result,
            result_url=f"/api/v1/artefacts/{j.result}/content" if j.result else None,
            error=j.error, attempts=j.attempts, max_attempts=j.max_attempts, created=_when(j.created),
            queued_at=_when(j.queued_at), started=_when(j.started), finished=_when(j.finished),
            worker=j.worker, heartbeat=_when(j.heartbeat), history=j.history)


class JobList(Page):
    items: list[JobOut]


class JobKindOut(BaseModel):
    kind: str
    description: str
    inputs: dict[str, str] = Field(description="parameter -> artefact kind it must name")
    params_schema: dict[str, Any]


# -- rig --------------------------------------------------------------------------------------

class DeviceOut(BaseModel):
    name: str
    driver: str
    connected: bool
    state: str
    detail: dict[str, Any]


class LeaseOut(BaseModel):
    holder: str
    purpose: str
    acquired: datetime
    expires: datetime

    @staticmethod
    def of(lease) -> "LeaseOut":
        return LeaseOut(holder=lease.holder, purpose=lease.purpose, acquired=_when(lease.acquired),
                        expires=_when(lease.expires))


class OperationOut(BaseModel):
    holder: str
    action: str
    since: datetime


class EstopOut(BaseModel):
    by: str
    at: datetime


class RigStatus(BaseModel):
    devices: dict[str, DeviceOut]
    connect_error: str | None
    lease: LeaseOut | None
    operation: OperationOut | None
    estop: EstopOut | None = Field(description="set while an emergency stop is latched")

    @staticmethod
    def of(s: dict) -> "RigStatus":
        def times(d: dict | None, *keys: str) -> dict | None:
            return None if d is None else {k: (_when(v) if k in keys else v) for k, v in d.items()}
        return RigStatus(devices=s["devices"], connect_error=s["connect_error"],
                         lease=times(s["lease"], "acquired", "expires"),
                         operation=times(s["operation"], "since"), estop=times(s["estop"], "at"))


class MoveRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    turntable_deg: float | None = Field(None, description="absolute turntable angle, degrees")
    elevation_deg: float | None = Field(None, description="absolute arm elevation, degrees")

    @model_validator(mode="after")
    def _something(self) -> "MoveRequest":
        if self.turntable_deg is None and self.elevation_deg is None:
            raise ValueError("give turntable_deg and/or elevation_deg")
        return self


class Positions(BaseModel):
    turntable_deg: float
    elevation_deg: float

    @staticmethod
    def of(p: dict[str, float]) -> "Positions":
        return Positions(turntable_deg=p["turntable"], elevation_deg=p["elevation"])


class LeaseRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    purpose: str = Field("manual", max_length=200)
    ttl_s: float = Field(300.0, gt=0, le=86400)


class StopReport(BaseModel):
    latched: bool
    confirmed: bool = Field(description="every device confirmed its safe state in time")
    failures: list[str]
    interrupted: dict[str, Any] | None = Field(description="the operation that was running")
    at: datetime
    by: str


class Health(BaseModel):
    status: Literal["ok"]
    queue: Literal["sqlite", "redis"]
    job_kinds: list[str]
    auth: bool
