"""Request and response bodies of the scan-session resource (``/api/v1/sessions``).

Strict like the job parameters: unknown fields, wrong types and NaN are 422s naming the field.
Angles are degrees, times ISO 8601 UTC. The response is built from the session's own file
(``session.json``, `reconstruction.session`) plus the service's record kept in it under
``"api"`` (see `api.sessions`).
"""
from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from api.schemas import Page

#: Session states. "pending": accepted, not capturing yet; "merging": every view captured,
#: the merge running; "done": merged, the cloud stored as an artefact. "cancelled",
#: "interrupted" (device fault, emergency stop, service stopped) and "failed" (the merge or
#: storing the cloud failed) are resumable.
SessionState = Literal["pending", "running", "merging", "done", "cancelled", "interrupted", "failed"]
TERMINAL = ("done", "cancelled", "interrupted", "failed")
RESUMABLE = ("cancelled", "interrupted", "failed")

_STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class ViewpointIn(BaseModel):
    model_config = _STRICT
    turntable_deg: float = Field(ge=-3600, le=3600)
    elevation_deg: float = Field(ge=-90, le=90)


class SimFigure(BaseModel):
    """A procedural figure (`sim.figures.make_figure`) put on the simulated turntable before
    the scan. Only on a rig whose camera is simulated."""

    model_config = _STRICT
    body: str = Field(description="humanoid or quadruped", max_length=32)
    pose: str = Field("rest", description="a named pose of the body", max_length=32)
    seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of the simulator's sensor noise")
    resolution_mm: float = Field(1.5, ge=0.7, le=6.0, description="meshing voxel of the figure, mm")


class PatternOptions(BaseModel):
    """Pattern set options; width and height are the projector's."""

    model_config = _STRICT
    period_px: int = Field(16, ge=4, le=4096, description="phase period, projector pixels, even")
    phase_steps: int = Field(4, ge=4, le=64)
    complementary: bool = True


class MergeParams(BaseModel):
    """Options of the merge (`reconstruction.merge.MergeOptions`); a field left out keeps its
    default there."""

    model_config = _STRICT
    table_margin_mm: float | None = Field(None, ge=0, le=100)
    icp: bool | None = None
    icp_voxel_mm: float | None = Field(None, gt=0, le=50)
    icp_distances_mm: list[float] | None = Field(None, min_length=1, max_length=8)
    icp_iterations: int | None = Field(None, ge=1, le=1000)
    min_overlap: float | None = Field(None, ge=0, le=1)
    max_pairs_per_view: int | None = Field(None, ge=1, le=64)
    fuse_voxel_mm: float | None = Field(None, ge=0, le=50)
    outlier_neighbours: int | None = Field(None, ge=1, le=1000)
    outlier_std_ratio: float | None = Field(None, gt=0, le=100)
    min_component_fraction: float | None = Field(None, ge=0, le=1)
    poisson_depth: int | None = Field(None, ge=4, le=12)


class SessionCreate(BaseModel):
    """A scan session to run on the rig now."""

    model_config = _STRICT
    plan: str | list[ViewpointIn] = Field(
        description="'12x2' (12 turntable angles at 2 default elevations), '8', '12@10,40', "
                    "'0:15;90:15' (turntable:elevation degrees), or an explicit list of viewpoints",
        examples=["12x2"])
    hdr: Literal["weights", "exposures"] | None = Field(None, description="HDR mode of each view")
    figure: str | None = Field(None, description="what is scanned, for the record",
                               pattern=r"^[^\x00-\x1f\x7f]{1,128}$")
    sim_figure: SimFigure | None = Field(None, description="simulator only: the figure to scan")
    patterns: PatternOptions | None = None
    merge: MergeParams | None = None


class ViewOut(BaseModel):
    index: int
    turntable_deg: float
    elevation_deg: float
    state: Literal["pending", "done", "failed"]
    reason: str | None
    attempts: int
    pose_source: str | None = Field(description="markers or encoders, once done")
    n_points: int | None
    captured: datetime | None
    cloud_url: str | None = Field(description="the view's cloud (camera frame), once done")


class ProgressOut(BaseModel):
    view: int = Field(description="0-based view the session is at")
    n_views: int
    stage: str = Field(description="moving, capturing, decoding, triangulating, done; merging")
    fraction: float = Field(ge=0, le=1, description="of the whole session")
    message: str


class PlanOut(BaseModel):
    spec: str | None = Field(description="the plan as given, when given as a string")
    hdr: str | None
    n_views: int
    viewpoints: list[dict[str, float]]


class SessionOut(BaseModel):
    id: str
    state: SessionState
    reason: str | None = Field(description="why it was cancelled, interrupted or failed")
    figure: str | None = Field(description="the figure name given for the record")
    sim_figure: SimFigure | None = Field(description="the procedural figure placed on the simulator")
    owner: str
    plan: PlanOut
    views: list[ViewOut]
    progress: ProgressOut | None = Field(description="the latest step, while this service ran it")
    cloud: str | None = Field(description="artefact id (kind cloud) of the merged cloud, once done")
    cloud_url: str | None
    merge: dict[str, Any] | None = Field(description="points, views, pose sources of the merge")
    created: datetime
    updated: datetime
    started: datetime | None
    finished: datetime | None


class SessionList(Page):
    items: list[SessionOut]
