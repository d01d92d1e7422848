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

The kinds here, and the artefact kind of their result:

- ``skeleton``: cloud → curve skeleton (``skeleton``).
- ``match``: two skeletons → node and branch pairs (``match``).
- ``joints``: several skeletons → union skeleton and its joints (``joints``).
- ``transfer``: an ``animation`` (BVH or glb, `api.animations`) onto a target skeleton (or a
  joints result's union skeleton) → BVH of the target (``animation``, usable as the source of
  another transfer), or with a ``cloud`` a skinned, animated glTF binary over the cloud's
  Poisson surface (``model``, media type model/gltf-binary). Parameters and metadata:
  `TransferParams`, `run_transfer`.
"""
from __future__ import annotations

import importlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Callable, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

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
    fill_holes: bool = Field(False, description="fill the scan's holes with helper points first "
                             "(skeleton.holes; off by default: it can put shells round thin parts, such as ears)")
    max_points: int | None = Field(None, ge=100, description="extract from at most this many points, "
                                   "drawn at random (a merged scan often has 10x what a skeleton needs)")
    seed: int = Field(0, ge=0, description="of the random subsample")


@job_kind(SkeletonParams, inputs={"cloud": "cloud"})
def run_skeleton(ctx: JobContext, p: SkeletonParams) -> Artefact:
    from api.ply import read_ply_points
    try:
        from skeleton.extract import run_extraction
    except ImportError as e:
        raise JobFailed(f"skeleton extraction not available: {e}") from None
    from skeleton.errors import SkeletonError

    points = read_ply_points(ctx.store.path(p.cloud), ctx.max_cloud_points)
    chosen = None
    if p.max_points is not None and len(points) > p.max_points:
        chosen = np.sort(np.random.default_rng(p.seed).choice(len(points), p.max_points, replace=False))
        points = points[chosen]
    ctx.progress(0.1, f"extracting the skeleton of {len(points)} points")
    try:
        result = run_extraction(points, p.k, components=p.components, fill_holes=p.fill_holes)
    except SkeletonError as e:
        raise JobFailed(str(e)) from None
    sk = result.skeleton
    if chosen is not None:  # node point ids refer to the stored cloud, not to the subsample
        sk.points = [chosen[ids] for ids in sk.points]
    ctx.progress(0.95, "storing the skeleton")
    return ctx.store.put_json(sk.to_json(), "skeleton", f"skeleton-{p.cloud[:12]}.json",
                              {"nodes": len(sk.nodes), "edges": len(sk.edges), "source": p.cloud,
                               "filled": result.filled})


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
                              {"skeletons": p.skeletons, "joints": len(doc["joints"]),
                               "reference_skeleton": p.skeletons[union.reference]})


# -- transfer: animation + target skeleton -> animated BVH or skinned .glb (section 6.2) -------

#: Longest transferred clip, in frames (memory grows as frames × target nodes).
MAX_TRANSFER_FRAMES = 20_000


class TransferParams(JobParams):
    """Carry an animation onto a target skeleton (paper section 6.2, `skeleton.transfer`).

    The target is an uploaded or extracted skeleton (`target`) or the union skeleton of a
    joints result (`joints`, in its reference pose); coincident nodes are merged, and of a
    target in several pieces the largest (by bone length) is animated. ``format="bvh"`` gives
    an ``animation`` artefact (BVH, y up, mm); ``format="glb"`` needs `cloud`, the cloud the
    target was extracted from: its Poisson surface is bound to the target's bones, by the
    skin weights of a skinned glb (`weights`, skeleton texture mapping, paper section 6.3)
    or by nearest-bone weights, and the result is a ``model`` artefact (skinned, animated
    glTF binary).
    """

    kind: Literal["transfer"]
    animation: ArtefactRef
    target: ArtefactRef | None = Field(None, description="skeleton artefact to animate")
    joints: ArtefactRef | None = Field(None, description="joints artefact: animate its union skeleton")
    cloud: ArtefactRef | None = Field(None, description="cloud artefact whose Poisson mesh is skinned (glb)")
    format: Literal["bvh", "glb"] = "bvh"
    fps: float | None = Field(None, gt=0, le=240, description="resample to this rate; default the source's keys")
    max_seconds: float | None = Field(None, gt=0, le=3600, description="clip length cap from the first key")
    clip: Annotated[int, Field(ge=0)] | Annotated[str, Field(min_length=1, max_length=128)] | None = Field(
        None, description="glb source: animation index or name (default the first)")
    poisson_depth: int = Field(8, ge=5, le=10, description="octree depth of the Poisson surface (glb)")
    weights: ArtefactRef | None = Field(
        None, description="glb animation artefact whose skin weights are carried onto the surface by "
                          "skeleton texture mapping (glb; default nearest-bone weights)")

    @model_validator(mode="after")
    def _one_target_and_a_mesh_for_glb(self) -> "TransferParams":
        if (self.target is None) == (self.joints is None):
            raise ValueError("give exactly one of 'target' (a skeleton) and 'joints' (a joints result)")
        if self.format == "glb" and self.cloud is None:
            raise ValueError("format 'glb' needs a mesh: give 'cloud', the cloud the target skeleton "
                             "was extracted from (its Poisson surface is skinned)")
        if self.format == "bvh" and (self.cloud is not None or self.weights is not None):
            raise ValueError("'cloud' and 'weights' are only used by format 'glb'")
        return self


#: Target edges shorter than this join coincident nodes (an extraction can leave duplicates;
#: a zero-length bone has no direction to align and its node would fall out of the transfer).
COINCIDENT_MM = 1e-3


def _graph_labels(n: int, edges: np.ndarray) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), (n, n))
    return connected_components(graph, directed=False)[1]


def _transfer_target(ctx: JobContext, p: TransferParams) -> tuple[np.ndarray, np.ndarray, str, dict]:
    """Target nodes (N, 3) mm and edges (E, 2): coincident nodes merged, the largest piece
    (by bone length) kept; where they come from; how many nodes were merged and dropped."""
    if p.target is not None:
        nodes, edges = _skeleton_arrays(ctx.store, p.target)
        what = f"target skeleton {p.target[:12]}"
    else:
        doc = json.loads(ctx.store.path(p.joints).read_text())["union_skeleton"]
        xyz = [n.get("xyz") for n in sorted(doc["nodes"], key=lambda n: n["id"])]
        # Nodes the reference pose does not hold (no xyz) drop out, with their edges.
        held = np.array([x is not None for x in xyz], bool)
        nodes = np.array([x if x is not None else [np.nan] * 3 for x in xyz], float).reshape(-1, 3)
        edges = np.array(doc["edges"], int).reshape(-1, 2)
        edges = edges[held[edges].all(axis=1)]
        what = f"union skeleton of joints {p.joints[:12]}"
    if len(edges) == 0:
        raise JobFailed(f"{what}: has no bones ({len(nodes)} nodes, 0 edges); nothing to animate")
    n_in = len(nodes)
    short = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1) < COINCIDENT_MM
    label = _graph_labels(len(nodes), edges[short])
    _, first = np.unique(label, return_index=True)
    nodes, edges = nodes[first], label[edges]
    edges = np.unique(np.sort(edges[edges[:, 0] != edges[:, 1]], axis=1), axis=0)
    merged = n_in - len(nodes)
    if len(edges) == 0:
        raise JobFailed(f"{what}: all its bones are shorter than {COINCIDENT_MM} mm; nothing to animate")
    label = _graph_labels(len(nodes), edges)
    length = np.bincount(label[edges[:, 0]], np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1))
    keep = label == int(np.argmax(length))
    new = np.cumsum(keep) - 1
    edges = edges[keep[edges[:, 0]]]
    return nodes[keep], new[edges], what, {"merged_nodes": merged, "dropped_nodes": int(len(keep) - keep.sum())}


def _clip(anim, p: TransferParams):
    """The source animation cut to `max_seconds` and resampled at `fps` (slerp)."""
    from skeleton.animation import Animation
    start, end = float(anim.times[0]), float(anim.times[-1])
    if p.max_seconds is not None:
        end = min(end, start + p.max_seconds)
    if p.fps is not None:
        frames = int(np.floor((end - start) * p.fps + 1e-9)) + 1
    else:
        frames = int(np.searchsorted(anim.times, end + 1e-9))
    if frames > MAX_TRANSFER_FRAMES:
        raise JobFailed(f"the clip would have {frames} frames, more than {MAX_TRANSFER_FRAMES}: "
                        "lower 'fps' or 'max_seconds'")
    if p.fps is not None:
        return anim.resample(start + np.arange(frames) / p.fps)
    return Animation(anim.names, anim.parents, anim.rest, anim.rotations[:frames], anim.root[:frames],
                     anim.times[:frames])


def _poisson_surface(ctx: JobContext, cloud: str, depth: int,
                     nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Screened Poisson surface (Kazhdan & Hoppe 2013, open3d) of a cloud artefact: vertices
    (V, 3) mm, faces (T, 3), and whether the normals had to be estimated. Normals come from
    the PLY when it has them (a merged scan's are outward); otherwise they are estimated from
    16 neighbours, oriented consistently over the tangent-plane graph (Hoppe 1992) and turned
    outward as a whole (most pointing away from the centroid)."""
    import open3d as o3d
    from api.ply import read_ply_points

    points = read_ply_points(ctx.store.path(cloud), ctx.max_cloud_points)
    lo, hi = points.min(0), points.max(0)
    margin = 0.1 * np.linalg.norm(hi - lo)
    outside = ~np.all((nodes >= lo - margin) & (nodes <= hi + margin), axis=1)
    if outside.any():
        raise JobFailed(f"{int(outside.sum())} of {len(nodes)} target nodes lie outside cloud {cloud[:12]} "
                        f"(bbox {np.round(lo, 1).tolist()} - {np.round(hi, 1).tolist()} mm): give the cloud "
                        "the target skeleton was extracted from")
    pcd = o3d.io.read_point_cloud(str(ctx.store.path(cloud)), format="ply")
    if len(pcd.points) > 200_000:  # a depth-8 octree gains nothing from more
        # a seeded choice, not open3d's random_down_sample: the same cloud, the same mesh
        pick = np.random.default_rng(0).choice(len(pcd.points), 200_000, replace=False)
        pcd = pcd.select_by_index(np.sort(pick).tolist())
    estimated = not pcd.has_normals()
    if estimated:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
        pcd.orient_normals_consistent_tangent_plane(16)
        p, n = np.asarray(pcd.points), np.asarray(pcd.normals)
        if np.mean(np.einsum("ij,ij->i", n, p - p.mean(0)) > 0) < 0.5:
            pcd.normals = o3d.utility.Vector3dVector(-n)
    # One thread: on more, two meshes of one cloud differ (79278 or 79279 triangles on the
    # demo's walk), and so does every glb made from them.
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth, n_threads=1)
    density = np.asarray(density)
    # The least supported 2 % are the membrane Poisson stretches over open parts.
    mesh.remove_vertices_by_mask(density < np.quantile(density, 0.02))
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(f) == 0:
        raise JobFailed(f"cloud {cloud[:12]}: the Poisson surface is empty")
    return v, f, estimated


def _skin_source(ctx: JobContext, ref: str) -> tuple:
    """The skinned mesh of a glb animation artefact (`skeleton.gltf.read_gltf_skin`)."""
    from api.animations import glb_path
    from skeleton.errors import SkeletonError
    from skeleton.gltf import read_gltf_skin
    art = ctx.store.get(ref, "animation")
    if art.meta.get("format") != "glb":
        raise JobFailed(f"weights {art.name}: skin weights come from a skinned glb, this is "
                        f"{art.meta.get('format', '?')}")
    try:
        with glb_path(ctx.store.path(art.id), ctx.store.tmp) as link:
            return read_gltf_skin(link)
    except (SkeletonError, ValueError) as e:
        raise JobFailed(f"weights {art.name}: {e}") from None


@job_kind(TransferParams, inputs={"animation": "animation", "target": "skeleton", "joints": "joints",
                                  "cloud": "cloud", "weights": "animation"})
def run_transfer(ctx: JobContext, p: TransferParams) -> Artefact:
    """Load and cut the clip, read the target, transfer, then write BVH, or build the Poisson
    surface, skin it and write glb. Result metadata: ``format``, ``joints`` (of the written
    rig), ``frames``, ``fps`` / ``duration_s``, ``driven_bones`` (target bones a source bone
    drives; the others follow their parent rigidly), ``target_nodes`` (after subdivision),
    ``target_input_nodes`` (nodes given to the transfer), ``merged_nodes`` (coincident nodes
    joined), ``dropped_nodes`` (nodes of other pieces of the target),
    ``source_turned_deg`` (quarter turn found for the source), the input ids; for glb also
    ``vertices``, ``triangles`` and ``normals`` (from the cloud or estimated)."""
    import tempfile

    from api.animations import bvh_meta, load_animation_artefact
    from skeleton.bvh import write_bvh
    from skeleton.errors import SkeletonError
    from skeleton.gltf import write_glb
    from skeleton.retarget import skin
    from skeleton.transfer import transfer_animation

    src = ctx.store.get(p.animation, "animation")
    ctx.progress(0.05, f"reading the {src.meta.get('format', '?')} animation {src.name}")
    try:
        anim = load_animation_artefact(ctx.store.path(src.id), src.meta, p.clip, ctx.store.tmp)
    except (SkeletonError, ValueError) as e:
        raise JobFailed(f"animation {src.name}: {e}") from None
    anim = _clip(anim, p)
    ctx.progress(0.15, f"{anim.n_frames} frames of {len(anim.names)} joints; reading the target")
    nodes, edges, what, cleaned = _transfer_target(ctx, p)
    ctx.progress(0.25, f"transferring onto the {len(nodes)}-node {what}")
    try:
        res = transfer_animation(anim, nodes, edges)
    except (SkeletonError, ValueError) as e:
        raise JobFailed(f"cannot transfer {src.name} onto the {what}: {e}") from None
    driven = int((res.source_joint >= 0).sum())
    if driven == 0:
        raise JobFailed(f"{what}: none of its branches matched a limb of {src.name}'s skeleton "
                        f"({len(res.match.best.branch_pairs)} branch pairs): no usable limbs, nothing would move")
    inputs = {"animation": p.animation, "target": p.target, "target_joints": p.joints, "cloud": p.cloud}
    meta = {**{k: v for k, v in inputs.items() if v is not None},
            "frames": int(len(res.times)), "driven_bones": driven, "target_nodes": int(len(res.rest)),
            "target_input_nodes": int(len(nodes)), **cleaned,
            "source_turned_deg": float(np.degrees(np.arctan2(res.placement[1][1, 0], res.placement[1][0, 0])))}
    base = f"transfer-{p.animation[:8]}-{(p.target or p.joints)[:8]}"
    with tempfile.TemporaryDirectory(dir=ctx.store.tmp, prefix="transfer-") as d:
        out = Path(d) / "out"
        if p.format == "bvh":
            ctx.progress(0.8, "writing BVH")
            motion = res.to_bvh()
            write_bvh(motion, out)
            meta = {**bvh_meta(motion), **meta}
            kind, name = "animation", f"{base}.bvh"
        else:
            ctx.progress(0.4, f"Poisson surface (depth {p.poisson_depth}) of cloud {p.cloud[:12]}")
            verts, faces, estimated = _poisson_surface(ctx, p.cloud, p.poisson_depth, nodes)
            source = _skin_source(ctx, p.weights) if p.weights else None
            how = f"the skin of {p.weights[:12]}" if source else "nearest bones"
            ctx.progress(0.7, f"skinning {len(verts)} vertices to {len(res.rest) - 1} bones by {how}")
            try:
                rig, joints4, w4, weights = skin(res, verts, faces, nodes, edges, source)
            except (SkeletonError, ValueError) as e:
                raise JobFailed(f"cannot skin the surface by {how} onto the {what}: {e}") from None
            ctx.progress(0.85, "writing glTF binary")
            write_glb(out, rig, verts, faces, joints4, w4)
            meta = {"format": "glb", "joints": len(rig.names), **meta, "weights": weights,
                    "vertices": int(len(verts)), "triangles": int(len(faces)),
                    "normals": "estimated" if estimated else "from the cloud"}
            span = float(res.times[-1] - res.times[0])
            meta.update(duration_s=span, fps=(len(res.times) - 1) / span if span > 0 else 0.0)
            kind, name = "model", f"{base}.glb"
        ctx.progress(0.95, f"storing the {p.format}")
        return ctx.store.put_bytes(out.read_bytes(), kind, name, meta)
