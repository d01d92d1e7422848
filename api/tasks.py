"""The job kinds: what each job runs, on which input artefacts, with which parameters.

A kind is a pydantic model of its parameters (its ``kind`` field is the discriminator of the
submit request, so each kind appears in the OpenAPI schema) and a function that runs it::

    class MatchParams(JobParams):
        kind: Literal["match"]
        skeleton_a: ArtefactRef
        ...

    @job_kind(MatchParams, inputs={"skeleton_a": "skeleton", "skeleton_b": "skeleton"})
    def run_match(ctx: JobContext, p: MatchParams) -> Artefact: ...

That is the whole change needed to add a kind: the API validates the inputs at submit time
(each named field must be an artefact of that kind), workers run the function, its returned
artefact is the job's result. Modules listed in `Settings.job_plugins` are imported at start
so kinds can also live outside this file.
"""
from __future__ import annotations

import importlib
import json
from dataclasses import dataclass
from typing import Annotated, Callable, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from api.storage import ID_PATTERN, Artefact, ArtefactStore

ArtefactRef = Annotated[str, Field(pattern=ID_PATTERN, description="artefact id (sha256 hex)")]


class JobFailed(Exception):
    """The job cannot succeed with these inputs; its message is the job's error."""


class JobParams(BaseModel):
    # Strict: `false` is not a number of seconds, "3" is not a count, NaN is not a tolerance.
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    kind: str


@dataclass
class JobContext:
    """What a running job may use.

    Attributes
    ----------
    store : ArtefactStore
    progress : callable(fraction, message)
        Report progress in [0, 1]; raises `api.jobs.LeaseLost` once the job was cancelled, so
        a job stops at its next report.
    max_cloud_points : int
    """

    store: ArtefactStore
    progress: Callable[[float, str], None]
    max_cloud_points: int


@dataclass(frozen=True)
class JobKind:
    name: str
    params: type[JobParams]
    inputs: dict[str, str]  # params field -> artefact kind (a list field: each element)
    run: Callable[[JobContext, JobParams], Artefact]


KINDS: dict[str, JobKind] = {}


def job_kind(params: type[JobParams], inputs: dict[str, str]):
    """Register `run` as the job kind named by `params`' ``kind`` literal."""
    (name,) = get_args(params.model_fields["kind"].annotation)

    def register(run: Callable) -> Callable:
        KINDS[name] = JobKind(name, params, inputs, run)
        return run
    return register


def load_plugins(modules: list[str]) -> None:
    for m in modules:
        importlib.import_module(m)


# -- inputs -----------------------------------------------------------------------------------

def _skeleton_arrays(store: ArtefactStore, ident: str) -> tuple[np.ndarray, np.ndarray]:
    from skeleton.model import Skeleton
    sk = Skeleton.from_json(json.loads(store.path(ident).read_text()), source=f"skeleton {ident[:12]}")
    return sk.nodes, sk.edges


# -- skeleton: cloud -> curve skeleton ---------------------------------------------------------

class SkeletonParams(JobParams):
    """Curve skeleton of an uploaded cloud (paper section 4)."""

    kind: Literal["skeleton"]
    cloud: ArtefactRef
    k: int | None = Field(None, ge=4, le=64, description="kNN size; default 0.02 n clamped to [8, 12]")
    components: Literal["largest", "all", "error"] = "largest"


@job_kind(SkeletonParams, inputs={"cloud": "cloud"})
def run_skeleton(ctx: JobContext, p: SkeletonParams) -> Artefact:
    from api.ply import read_ply_points
    try:
        from skeleton.extract import extract_skeleton
    except ImportError as e:
        raise JobFailed(f"skeleton extraction not available: {e}") from None
    from skeleton.errors import SkeletonError

    points = read_ply_points(ctx.store.path(p.cloud), ctx.max_cloud_points)
    ctx.progress(0.1, f"extracting the skeleton of {len(points)} points")
    try:
        sk = extract_skeleton(points, p.k, components=p.components)
    except SkeletonError as e:
        raise JobFailed(str(e)) from None
    ctx.progress(0.95, "storing the skeleton")
    return ctx.store.put_json(sk.to_json(), "skeleton", f"skeleton-{p.cloud[:12]}.json",
                              {"nodes": len(sk.nodes), "edges": len(sk.edges), "source": p.cloud})


# -- match: two skeletons -> node and branch pairs (Algorithm 1) ------------------------------

class MatchParams(JobParams):
    """Match skeleton A onto skeleton B (paper section 5, Algorithm 1)."""

    kind: Literal["match"]
    skeleton_a: ArtefactRef
    skeleton_b: ArtefactRef
    length_weight: float = Field(0.5, ge=0, le=1)
    tolerance: float = Field(1.0, ge=0)
    exhaustive: bool = False


@job_kind(MatchParams, inputs={"skeleton_a": "skeleton", "skeleton_b": "skeleton"})
def run_match(ctx: JobContext, p: MatchParams) -> Artefact:
    from skeleton.errors import SkeletonError
    from skeleton.matching import match_skeletons

    na, ea = _skeleton_arrays(ctx.store, p.skeleton_a)
    nb, eb = _skeleton_arrays(ctx.store, p.skeleton_b)
    ctx.progress(0.1, "matching")
    try:
        m = match_skeletons(na, ea, nb, eb, length_weight=p.length_weight, tolerance=p.tolerance,
                            exhaustive=p.exhaustive)
    except (SkeletonError, ValueError) as e:
        raise JobFailed(str(e)) from None
    ctx.progress(0.95, "storing the match")
    return ctx.store.put_json(m.to_json(), "match", f"match-{p.skeleton_a[:8]}-{p.skeleton_b[:8]}.json",
                              {"skeleton_a": p.skeleton_a, "skeleton_b": p.skeleton_b})


# -- joints: several poses -> union skeleton -> joints (Algorithm 5, section 5.3) -------------

class JointsParams(JobParams):
    """Union skeleton of one figure in several poses, and its joints."""

    kind: Literal["joints"]
    skeletons: list[ArtefactRef] = Field(min_length=2, max_length=64)
    threshold_deg: float = Field(20.0, gt=0, lt=180)
    symmetric: bool = True


@job_kind(JointsParams, inputs={"skeletons": "skeleton"})
def run_joints(ctx: JobContext, p: JointsParams) -> Artefact:
    from skeleton.errors import SkeletonError
    from skeleton.joints import detect_joints
    from skeleton.union import union_skeleton

    poses = [_skeleton_arrays(ctx.store, s) for s in p.skeletons]
    ctx.progress(0.1, f"union of {len(poses)} skeletons")
    try:
        union = union_skeleton(poses)
        ctx.progress(0.6, "detecting joints")
        joints = detect_joints(union, threshold_deg=p.threshold_deg, symmetric=p.symmetric)
    except (SkeletonError, ValueError) as e:
        raise JobFailed(str(e)) from None
    ctx.progress(0.95, "storing the joints")
    doc = joints.to_json()
    return ctx.store.put_json(doc, "joints", f"joints-{len(poses)}-poses.json",
                              {"skeletons": p.skeletons, "joints": len(doc["joints"])})
