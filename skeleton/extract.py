"""Curve skeleton of a point cloud: the paper's section 4 end to end.

    points ─► checks, duplicate merge
           ─► with fill_holes, helper points in the holes (`skeleton.holes.fill_points`)
           ─► components
           ─► k-NN + local one-ring Delaunay triangulations, global triangulation D
           ─► Laplacian contraction (cotangent Laplacian of the one-rings)
           ─► simplification of D over the contracted points (QEM collapse)
           ─► embedding refinement, radii, pruning of spurious branches
           ─► junction rules, branch nodes centred on their normal lines
              (`centre_branch_nodes`), ends at the centres of their tips (`refine_ends`)
           ─► `Skeleton` (nodes carry the ids of the input points they stand for)

Input rules
-----------
- `points` must be an (n, 3) array of finite numbers in mm; a NaN or infinity is an error
  that names the first offending row.
- Fewer than `MIN_POINTS` points (after merging duplicates) is an error.
- Duplicate points (closer than 10⁻⁶ of the bounding-box diagonal) are merged: the
  skeleton is computed on one copy, and every copy's id is listed with the node of that
  copy, so each input id appears in exactly one node.
- With ``fill_holes=True`` holes in the scan are filled first with helper points on a
  Poisson surface of the cloud (`skeleton.holes`; none where no hole is found, so a cloud
  without holes gives the skeleton it gave without this step). They are skeletonised with
  the cloud but belong to no node: node point ids refer to input points only.
- A cloud whose graph D falls apart into several connected components is handled by
  `components`: ``"largest"`` (default) skeletonises the largest and reports the others
  (their ids belong to no node), except the pieces that continue one of its ends across
  a hole (a foot's toes cut off by a gap in the scan), whose skeletons are joined to that
  end (`attach_piece`), and the limbs that a hole cut off at their root (an arm at the
  shoulder), joined to the body's skeleton as a branch (`join_limb`), or, with no axis
  of their own, at the body's nearest node (`join_blob`: a head cut off at the neck), or,
  when none of these takes a piece, to the end it faces across a cut (`join_cut`: toes
  cut off across the foot, bent off the shin), and two ends
  facing each other across a hole through a limb on a loop are joined (`join_facing_ends`,
  after the pieces), and so are two ends whose axes meet in front of both, the stumps of
  a limb cut at a bent joint (`join_bent_ends`), and so is an end that such a hole left
  facing the body (`join_stumps`: at the body it faces, to an end that faces it back, or
  where its axis meets the body, through a node where the axis meets the body when the
  body's node lies off that axis); a piece whose skeleton is a path but for a stub inside
  a branch node's cross-section is taken as that path (`_drop_stubs`); the branch nodes
  the joins made
  are then centred in their junctions' balls (`centre_joined_junctions`); ``"all"``
  skeletonises each component of at least `MIN_POINTS` points into one skeleton with
  several connected parts, ``"error"`` raises
  `ComponentsError`. Components of fewer than `MIN_POINTS` points (outliers) are left
  out and reported, but for ``"largest"``'s fragments of at least k points (one
  neighbourhood) that continue an end as `attach_piece` takes a piece: too small to
  contract, such a fragment is one node (`_fragment`) joined to that end.

The root of the skeleton is the branch node nearest the centroid of the cloud (any node
if there is no branch node), a neutral choice that the matching stage may override.
"""
from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from skeleton.contraction import ContractionParams, ContractionResult, contract
from skeleton.errors import ComponentsError, InputError
from skeleton.model import Skeleton
from skeleton.neighbourhood import default_k, local_delaunay_one_rings
from skeleton.ends import refine_ends
from skeleton.holes import fill_points
from skeleton.junctions import centre_junctions, merge_close_branch_nodes, refine_junctions, split_junctions
from skeleton.simplification import (RING_MARGIN, SimplificationParams, adjacency_sets, cluster_contracted,
                                     collapse_to_skeleton, cycle_count, narrow_cycle_nodes, node_means,
                                     point_to_skeleton_distances, prune_short_branches, refine_embedding,
                                     walk_branch, zip_spurious_cycles)

#: Smallest cloud (or component) that is skeletonised.
MIN_POINTS = 50

#: A component of at most this fraction of the largest one's points may be a limb or the
#: tip of a limb cut off by a hole (`attach_piece`, `join_limb`); larger ones are parts of
#: their own. At 10 % missing (seed 3) a whole arm cut off at the shoulder is 10.1–11.9 %
#: of the rest, a leg cut at the knee 10.2 % (0.1 left them out).
PIECE_FRACTION = 0.25

#: Largest angle between an end's branch and the way to a piece of the cloud beyond a long
#: gap, for the piece to be joined to it as its continuation (`attach_piece`).
ATTACH_CONE = np.radians(30.0)

#: Largest angle between a piece's axis at its end and the way from that end to the body's
#: points facing it across the gap, for a limb cut off at its root (`join_limb`).
LIMB_CONE = np.radians(60.0)

#: Largest mean |cosine| between the surface normals at the two sides of a gap and the way
#: across it, for the gap to be a cut across one limb (`join_cut`): 0.5 is the mean for a
#: way at random to the normals, neither along the surfaces nor across them.
CUT_COS = 0.5

#: Smallest mean |cosine| between the surface normals at the two sides of a gap and the way
#: across it that reads two parts side by side (`attach_piece`, a piece with no axis behind
#: an end): between the readings across cuts through one limb (0.04-0.53 measured, `join_cut`
#: and hand on hip / crouch with 10 % missing) and those between a foot's toes and the other
#: foot or the head (0.67-0.92).
SIDE_COS = 0.6

#: Largest ratio of the radii on the two sides of a cut that `join_cut` joins: one limb
#: has about one cross-section on either side of a hole across it.
CUT_RADII = 1.5

#: Body points whose plane is the surface where a limb's axis meets the body (`_grazes`).
GRAZE_NEIGHBOURS = 10

#: Passes of `centre_branch_nodes`.
BRANCH_PASSES = 2

_COMPONENT_MODES = ("largest", "all", "error")


class Link(NamedTuple):
    """Where a piece of the cloud joins the main skeleton (`attach_piece`, `join_limb`)."""

    main: int      #: node of the main skeleton
    piece: int     #: node of the piece's skeleton
    gap: float     #: mm, between the points of the two sides that face each other


@dataclass
class ExtractionResult:
    """A skeleton and how it was made.

    Attributes
    ----------
    skeleton : Skeleton
        Node point ids index the *input* array.
    k : int
        Neighbourhood size used.
    n_input : int
    duplicates_merged : int
        Input points that were copies of another and were merged into it.
    component_sizes : list of int
        Input points (distinct) in each connected component of D, largest first (by all its
        points, the fill's included).
    filled : int
        Helper points added in the cloud's holes (`skeleton.holes.fill_points`); no node
        lists them.
    skipped_points : (m,) int64
        Input ids that belong to no node (other components, outliers).
    contracted : (n, 3) float64, mm
        Contracted position of every input point (NaN for skipped points).
    contraction : list of ContractionResult, one per skeletonised component.
    counts : dict
        Node counts after each step: ``clusters``, ``collapsed``, ``final``.
    timings : dict of str → seconds
    """

    skeleton: Skeleton
    k: int
    n_input: int
    duplicates_merged: int
    component_sizes: list[int]
    skipped_points: np.ndarray
    contracted: np.ndarray
    contraction: list[ContractionResult] = field(default_factory=list)
    filled: int = 0
    counts: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


def check_points(points: object) -> np.ndarray:
    """Validate a point cloud and return it as (n, 3) float64.

    Raises
    ------
    InputError
        Wrong shape or type, NaN/infinite values, or fewer than `MIN_POINTS` points.
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"point cloud: not a numeric array ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"point cloud: expected shape (n, 3), got {arr.shape}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise InputError(f"point cloud: {int(bad.sum())} of {len(arr)} points are NaN or infinite "
                         f"(first at index {int(np.argmax(bad))})")
    if len(arr) < MIN_POINTS:
        raise InputError(f"point cloud: {len(arr)} points, at least {MIN_POINTS} are needed")
    return arr


def merge_duplicates(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge points closer than 10⁻⁶ of the bounding-box diagonal.

    Returns
    -------
    unique_ids : (u,) int64, input index of the kept copy of each distinct point
    inverse : (n,) int64, for each input point the row in `unique_ids` it was merged into
    """
    n = len(points)
    diag = float(np.linalg.norm(points.max(0) - points.min(0)))
    tol = 1e-6 * diag
    pairs = cKDTree(points).query_pairs(tol, output_type="ndarray") if diag > 0 else \
        np.column_stack([np.zeros(n - 1, np.int64), np.arange(1, n)])
    if len(pairs) == 0:
        return np.arange(n), np.arange(n)
    g = sp.csr_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    first = np.full(comp.max() + 1, n)
    np.minimum.at(first, comp, np.arange(n))
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[comp]


def extract_skeleton(points: np.ndarray, k: int | None = None, **kwargs) -> Skeleton:
    """Curve skeleton of a point cloud (paper section 4). See `run_extraction`."""
    return run_extraction(points, k, **kwargs).skeleton


def run_extraction(points: np.ndarray, k: int | None = None, *, components: str = "largest",
                   contraction: ContractionParams = ContractionParams(),
                   simplification: SimplificationParams = SimplificationParams(),
                   fill_holes: bool = False) -> ExtractionResult:
    """Curve skeleton of a point cloud, with diagnostics.

    Parameters
    ----------
    points : (n, 3) array_like of float, mm, any frame.
    k : int, optional
        Neighbourhood size; default the paper's k = 0.02 n clamped to [8, 12].
    components : {"largest", "all", "error"}
        What to do when the cloud is in several pieces (module docstring).
    contraction, simplification : parameter sets of the two stages.
    fill_holes : bool
        Fill the cloud's holes with helper points first (`skeleton.holes.fill_points`).
        Over the 63 clouds with 10 % missing of bench seeds 34-42 (20k points): topology
        58 -> 62 of 63, junctions within 2 % 32 -> 43, ends 47 -> 55 (`skeleton.holes`);
        seeds 25-33: 56 -> 60, 35 -> 42, 52 -> 55. Off by default: the Poisson surface
        puts shells round parts thinner than its octree cells (TOSCA dog0's ears and tail:
        562 fill points, and the ear shells pull the head's end between the ears, 31.9 % of
        the height from the snout), and on hand on hip holes s18 the fill smoothed across
        the armpit's crease, up to 3.3 mm inside the surface, splits the chest (4 branch
        nodes).

    Returns
    -------
    ExtractionResult
    """
    t0 = time.perf_counter()
    pts = check_points(points)
    if components not in _COMPONENT_MODES:
        raise InputError(f"components={components!r}: expected one of {_COMPONENT_MODES}")
    n_input = len(pts)
    uid, inverse = merge_duplicates(pts)
    upts = pts[uid]
    if len(upts) < MIN_POINTS:
        raise InputError(f"point cloud: {len(upts)} distinct points after merging duplicates, "
                         f"at least {MIN_POINTS} are needed")
    if k is None:
        k = default_k(len(upts))
    if not isinstance(k, (int, np.integer)) or not 3 <= k < len(upts):
        raise InputError(f"k={k!r}: must be an integer in [3, {len(upts) - 1}]")
    timings: dict[str, float] = {}

    t = time.perf_counter()
    n_held = len(upts)
    if fill_holes:
        upts = np.vstack([upts, fill_points(upts)])
    timings["fill"] = time.perf_counter() - t

    t = time.perf_counter()
    rings = local_delaunay_one_rings(upts, int(k))
    timings["neighbourhood"] = time.perf_counter() - t
    if len(rings.triangles) == 0:
        raise InputError("point cloud: no neighbourhood spans a surface (all points collinear?)")
    n = len(upts)
    g = sp.csr_matrix((np.ones(len(rings.edges)), (rings.edges[:, 0], rings.edges[:, 1])), shape=(n, n))
    n_comp, comp = connected_components(g, directed=False)
    sizes = np.bincount(comp)
    order = np.argsort(-sizes, kind="stable")
    big = [int(c) for c in order if sizes[c] >= MIN_POINTS]
    if not big:
        raise InputError(f"point cloud: no connected piece has {MIN_POINTS} points "
                         f"(largest {int(sizes.max())}); the cloud is too sparse or degenerate for k={k}")
    if components == "error" and n_comp > 1:
        raise ComponentsError([int(sizes[c]) for c in order])
    chosen = big[:1] if components == "largest" else big

    all_nodes, all_edges, all_radii, node_of = [], [], [], np.full(n, -1, np.int64)
    contracted = np.full((n, 3), np.nan)
    results: list[ContractionResult] = []
    counts = {"clusters": 0, "collapsed": 0, "final": 0}
    offset = 0
    for c in chosen:
        ids = np.nonzero(comp == c)[0]
        sub = _component(upts, rings, ids, contraction, simplification, timings, counts)
        nodes, edges, radii, labels, cres = sub
        results.append(cres)
        contracted[ids] = cres.positions
        node_of[ids] = labels + offset
        all_nodes.append(nodes)
        all_edges.append(edges + offset)
        all_radii.append(radii)
        offset += len(nodes)
    nodes = np.vstack(all_nodes)
    edges = np.vstack(all_edges)
    radii = np.concatenate(all_radii)
    if components == "largest":
        body_deg = np.bincount(edges.ravel(), minlength=len(nodes))
        pieces = {}
        for c in big[1:]:
            if sizes[c] <= PIECE_FRACTION * sizes[big[0]]:
                ids = np.nonzero(comp == c)[0]
                pieces[c] = (ids, _drop_stubs(*_component(upts, rings, ids, contraction, simplification, timings,
                                                          counts)))
        for c in order:
            if k <= sizes[c] < MIN_POINTS:
                ids = np.nonzero(comp == c)[0]
                pieces[int(c)] = (ids, _fragment(upts[ids], rings.normals[ids], simplification.anchor_weight))
        # A piece joined can carry the end that the next one continues (an arm cut off at
        # the shoulder and its hand cut off at the wrist), so the others are tried again;
        # of the pieces that join, the one across the smallest gap goes first (`_next_link`).
        # Only when no piece joins that way is a cut read (`join_cut`).
        while (found := _next_link(upts, rings.normals, node_of, nodes, edges, radii, pieces,
                                   simplification.attach_factor)
               or _next_cut(upts, rings.normals, node_of, nodes, edges, radii, pieces,
                            simplification.attach_factor)) is not None:
            c, link = found
            ids, (pn, pe, pr, pl, cres) = pieces.pop(c)
            results.append(cres)
            contracted[ids] = cres.positions
            node_of[ids] = pl + len(nodes)
            edges = np.vstack([edges, pe + len(nodes), [[link.main, link.piece + len(nodes)]]])
            nodes = np.vstack([nodes, pn])
            radii = np.concatenate([radii, pr])
        edges = join_facing_ends(upts, node_of, nodes, edges, radii)
        edges = join_bent_ends(nodes, edges, radii, simplification.attach_factor)
        node_of, nodes, edges, radii = join_stumps(upts, node_of, nodes, edges, radii, simplification.attach_factor,
                                                   simplification.junction_reach)
        node_of, nodes, edges, radii = centre_joined_junctions(upts, node_of, nodes, edges, radii, body_deg,
                                                               simplification)
    # back to input ids: every copy of a duplicate goes with its kept copy
    input_node = node_of[:n_held][inverse]
    skipped = np.nonzero(input_node < 0)[0]
    used = np.nonzero(input_node >= 0)[0]
    order_pts = used[np.argsort(input_node[used], kind="stable")]
    bounds = np.searchsorted(input_node[order_pts], np.arange(len(nodes) + 1))
    node_points = [order_pts[bounds[i]:bounds[i + 1]] for i in range(len(nodes))]
    skel = Skeleton(nodes=nodes, edges=edges, root=_choose_root(nodes, edges, upts[:n_held]),
                    points=node_points, radii=radii)
    timings["total"] = time.perf_counter() - t0
    return ExtractionResult(
        skeleton=skel, k=int(k), n_input=n_input, duplicates_merged=n_input - len(uid),
        component_sizes=[int(c) for c in np.bincount(comp[:n_held], minlength=len(sizes))[order]],
        skipped_points=skipped, filled=len(upts) - n_held,
        contracted=contracted[:n_held][inverse], contraction=results, counts=counts, timings=timings)


def centre_joined_junctions(points: np.ndarray, node_of: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
                            radii: np.ndarray, body_deg: np.ndarray, sparams: SimplificationParams
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Place the branch nodes that joining pieces made or changed (`centre_junctions`, on
    the whole skeleton): a piece joins at whatever body node lies nearest, so a leg cut off
    at the hip makes its pelvis at a node of the other leg, in the crotch, which no step
    after the joins moves (wave with 10 % missing, seeds 10, 17, 20: pelvis 5.6–8.5 % of the
    height from its joint).

    When the joins closed a cycle (`cycle_count` of all edges against the body's, which
    come first), `split_junctions` runs again first: at the body's own split the looped
    branch was on no cycle, so its pair was judged without the handle's tests (hand on hip
    with 10 % missing, seed 9: a hole at the left shoulder cut the arm from the chest,
    `join_stumps` closed the loop again, and the hip stayed fused into the pelvis, 7.1 % of
    the height off). So it does when a join gave a body node a branch in a skeleton with a
    cycle: a limb joined beside a junction on the cycle after the body's split is a branch
    that split never saw (hand on hip with 10 % missing, seed 135: a hole cut the left leg
    below the hip, the leg joined at the pelvis node, which held the hand, the spine and the
    other leg; the hip stayed fused, two branch nodes, 6.56 % of the height off; now three,
    1.70 %). On hand on hip's holes clouds, seeds 1–225, that is the only change. Its new
    nodes get their radii (`_radii`) and are centred with the rest.

    Parameters
    ----------
    points : (n, 3) mm ; node_of : (n,) node of each point, −1 where none ; nodes : (N, 3) mm ;
    edges : (E, 2) ; radii : (N,) mm
    body_deg : (N0,) valence of the body's first N0 nodes before the pieces joined

    Returns
    -------
    node_of, nodes, edges, radii : as given, with nodes merged by `centre_junctions` dropped
    """
    has = node_of >= 0
    held, labels = points[has], node_of[has]
    cycles = cycle_count(len(nodes), edges)
    grown = np.bincount(edges.ravel(), minlength=len(nodes))[:len(body_deg)] > body_deg
    if cycles > cycle_count(len(nodes), edges[:int(body_deg.sum()) // 2]) or (grown.any() and cycles > 0):
        labels, nodes, edges = split_junctions(held, labels, nodes, edges, radii)
        radii = np.concatenate([radii, _radii(held, labels, nodes, edges, len(nodes))[len(radii):]])
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    before = np.zeros(len(nodes), np.int64)
    before[:len(body_deg)] = body_deg
    joined = np.nonzero((deg > 2) & (deg != before))[0]
    if len(joined):
        labels, nodes, edges, radii = centre_junctions(held, labels, nodes, edges, radii, sparams.junction_reach,
                                                       sparams.junction_tolerance, only=joined,
                                                       merge_factor=sparams.merge_factor)
    node_of = node_of.copy()
    node_of[has] = labels
    return node_of, nodes, edges, radii


def _component(upts: np.ndarray, rings, ids: np.ndarray, cparams: ContractionParams,
               sparams: SimplificationParams, timings: dict, counts: dict):
    """Skeleton of one connected component (rows `ids` of `upts`)."""
    n = len(upts)
    local = np.full(n, -1, np.int64)
    local[ids] = np.arange(len(ids))
    P = upts[ids]
    tri = rings.triangles[np.isin(rings.triangles[:, 0], ids)]
    tri = local[tri]
    edges = local[rings.edges[np.isin(rings.edges[:, 0], ids)]]
    normals = rings.normals[ids]

    t = time.perf_counter()
    cres = contract(P, tri, cparams)
    timings["contraction"] = timings.get("contraction", 0.0) + time.perf_counter() - t

    t = time.perf_counter()
    spacing = float(cKDTree(P).query(P, 2)[0][:, 1].mean())
    # How far points moved is the local thickness of the shape; the cell follows it so the
    # skeleton's resolution is the same at any sampling density.
    thickness = float(np.median(np.linalg.norm(P - cres.positions, axis=1)))
    cell = max(sparams.cell_factor * thickness, sparams.min_cell_spacings * spacing)
    labels = cluster_contracted(cres.positions, edges, cell)
    m = int(labels.max()) + 1
    cpos = node_means(cres.positions, labels, m)
    ce = labels[edges]
    ce = ce[ce[:, 0] != ce[:, 1]]
    ce = np.unique(np.sort(ce, 1), axis=0)
    # With keep_open_rings, only the one-ring faces of D collapse (a ring round a handle
    # shortened to three nodes is no face) and a ring round open space is not zipped.
    owner, kedges, kept = collapse_to_skeleton(cpos, ce, sparams, labels[tri] if sparams.keep_open_rings else None)
    remap = np.full(m, -1, np.int64)
    remap[kept] = np.arange(len(kept))
    labels = remap[owner[labels]]
    kedges = remap[kedges]
    timings["collapse"] = timings.get("collapse", 0.0) + time.perf_counter() - t
    counts["clusters"] += m
    counts["collapsed"] += len(kept)

    t = time.perf_counter()
    C = cres.positions
    count = len(kept)
    labels, kedges, count = _prune(P, normals, C, labels, kedges, count, sparams)
    nodes = refine_embedding(P, normals, labels, node_means(C, labels, count), sparams.anchor_weight)
    radii = _radii(P, labels, nodes, kedges, count)
    zipped, closed = zip_spurious_cycles(nodes, kedges, radii, labels, sparams.cycle_factor,
                                         P if sparams.keep_open_rings else None)
    if len(closed) != len(kedges) or not np.array_equal(zipped, labels):
        labels, kedges, count = _compact(zipped, closed)
        labels, kedges, count = _prune(P, normals, C, labels, kedges, count, sparams)
    nodes = refine_embedding(P, normals, labels, node_means(C, labels, count), sparams.anchor_weight)
    radii = _radii(P, labels, nodes, kedges, count)
    labels, kedges = merge_close_branch_nodes(nodes, kedges, radii, labels, sparams.merge_factor)
    labels, kedges, count = _compact(labels, kedges)
    nodes = refine_embedding(P, normals, labels, node_means(C, labels, count), sparams.anchor_weight)
    radii = _radii(P, labels, nodes, kedges, count)
    labels, nodes, kedges = split_junctions(P, labels, nodes, kedges, radii)
    count = len(nodes)
    radii = _radii(P, labels, nodes, kedges, count)
    nodes = refine_junctions(nodes, kedges, radii, points=P)
    labels, nodes, kedges, radii = centre_junctions(P, labels, nodes, kedges, radii, sparams.junction_reach,
                                                    sparams.junction_tolerance, merge_factor=sparams.merge_factor)
    count = len(nodes)
    nodes = centre_branch_nodes(P, normals, labels, nodes, kedges, sparams.anchor_weight)
    nodes = refine_ends(P, labels, nodes, kedges, radii, edges, normals, sparams.anchor_weight)
    radii = _radii(P, labels, nodes, kedges, count)
    timings["refinement"] = timings.get("refinement", 0.0) + time.perf_counter() - t
    counts["final"] += count
    return nodes, kedges, radii, labels, cres


def _next_link(points: np.ndarray, normals: np.ndarray, node_of: np.ndarray, nodes: np.ndarray,
               edges: np.ndarray, radii: np.ndarray, pieces: dict, attach_factor: float) -> tuple[int, Link] | None:
    """The piece to join next and where: of the links of the pieces (component → (its point
    ids, its skeleton as `_component` returns it)) as continuations of an end
    (`attach_piece`) or as limbs (`join_limb`), the one across the smallest gap (mm; ties
    to the first piece, and to `attach_piece`). Taken one by one in order of size instead,
    a foot cut off beyond a shin that a second hole cut off below the knee was joined to
    the knee's end, across the shin's place, before the shin (walk with 10 % missing, seed
    10: 61.6 mm against the shin's 8.0 mm); the shin then joined the knee as a third branch
    and the foot's end was lost. And `join_limb` was asked only when `attach_piece` found
    no end: the crouch's right toes (10 % missing, seed 11), cut off in front of the
    right ankle's end (10.6 mm, 104 degrees off the shin, so no continuation of it), lay
    beside the left foot's end (24.4 mm, 89 degrees off) and were taken for its
    continuation (the left foot's end lost: 14.5 %); as a limb they join the right ankle's
    end, 10.6 mm away (end error 1.8 %). A piece with no axis (`join_blob`) is asked last,
    only when neither offers a link for it. `normals` (n, 3): unit normals of `points`."""
    best = None
    body = _body(points, node_of)
    for c, (ids, (pn, pe, pr, pl, _)) in pieces.items():
        tip = attach_piece(points, node_of, nodes, edges, radii, points[ids], pl, pn, pe, attach_factor,
                           normals, normals[ids])
        limb = join_limb(points, node_of, nodes, edges, radii, points[ids], pl, pn, pe, pr, attach_factor, body)
        blob = join_blob(node_of, nodes, edges, radii, points[ids], pn, pe, pr, attach_factor, body) \
            if tip is None and limb is None else None
        for link in (tip, limb, blob):
            if link is not None and (best is None or link.gap < best[1].gap):
                best = (c, link)
    return best


def _next_cut(points: np.ndarray, normals: np.ndarray, node_of: np.ndarray, nodes: np.ndarray,
              edges: np.ndarray, radii: np.ndarray, pieces: dict, attach_factor: float) -> tuple[int, Link] | None:
    """The piece to join next and where when no piece joins as `_next_link` reads it: of the
    links of the pieces (as in `_next_link`) that `join_cut` offers, the one across the
    smallest gap (mm). `normals` (n, 3): unit normals of `points`."""
    best = None
    for c, (ids, (pn, pe, pr, pl, _)) in pieces.items():
        link = join_cut(points, normals, node_of, nodes, edges, radii, points[ids], normals[ids], pn, pe, pr,
                        attach_factor)
        if link is not None and (best is None or link.gap < best[1].gap):
            best = (c, link)
    return best


def join_cut(points: np.ndarray, normals: np.ndarray, node_of: np.ndarray, nodes: np.ndarray,
             edges: np.ndarray, radii: np.ndarray, piece_points: np.ndarray, piece_normals: np.ndarray,
             piece_nodes: np.ndarray, piece_edges: np.ndarray, piece_radii: np.ndarray,
             attach_factor: float) -> Link | None:
    """Where a piece that no other join takes continues an end across a cut: the tip of a
    limb bent at its last joint (toes cut off by a hole across the middle of the foot).

    `attach_piece` reads a continuation along the end's axis (or within `attach_factor` r
    in front of it), `join_limb` along the piece's; toes bent off the shin at the ankle and
    cut off across the instep fit neither: 10.9-29.2 mm (1.6-4.2 r) from the heel's end,
    39-113 degrees off the shin, in front of the end or behind it (the crouch), and often as
    near the other foot, which lies beside them. What tells the heel from the other foot is
    the gap itself. A hole across one limb leaves two rims whose surfaces run along the
    gap, their normals across it; two parts side by side face each other, their normals
    along the gap. So a piece whose skeleton is a path continues an end e (the points of e
    and its neighbour, r the larger radius of the two) when the gap between them

    - is shorter than e's branch (end to the first node of valence ≠ 2) and than
      2 `attach_factor` r,
    - is a cut (`_runs_along`): over the pairs of facing points (e's points and their
      nearest piece points, within the gap + r) the mean |cosine| between the way across
      and the surface normals at both sides is below `CUT_COS`,
    - and lies between two sides of one girth: the piece's radius at its end nearest e (the
      larger of that node's and its neighbour's) within `CUT_RADII` of r.

    Of the ends it continues, the nearest (gap, mm) is joined to that end of the piece.

    Asked only when no piece joins by the other rules (`_next_cut`), so it changes none of
    their joins: a cut says that the two sides are one limb, not that the end is that
    limb's tip, which the axes tell. An arm cut off at the shoulder faces the neck (its node
    the head end's neighbour) across a cut (T pose with 10 % missing, seed 50: 8.8 mm, mean
    |cosine| 0.38); `join_limb` joins it at the chest. The girths keep a piece of another
    limb from the end of a thicker part: that arm; the walk's left upper arm (10 % missing,
    seed 26), left out beside the chest, which reads 0.33 to the head's end 29.6 mm away
    (radius 15.4 mm). Across a long gap the pairs tell nothing
    of a cut: the same upper arm reads 0.08 to the left hand's end 89.1 mm (18 r) away, an
    80-point piece of the rest pose (seed 22) 0.36 to the left foot's end 69.4 mm (11 r)
    away and 0.41 to the right's, 68.3 mm.

    Measured (bench figures, 20k points, 10 % missing, seeds 61-75): the toes left out read
    0.37-0.46 to the heel's end (wave seeds 62, 65, hand on hip 65, T pose 74, crouch 67;
    radii 1.13-1.33 apart; joined, each foot's end 0.09-0.66 % of the height from the
    truth, from 8.6-13.1 %) and 0.71-0.78 to the other foot's. The pieces the other rules
    join (crouch seeds 5, 11, 15, wave 14, 46, hand on hip 48, T pose 4; pairs within the
    gap + r/2 or + r) read 0.04-0.46 to the end they join, 0.67-0.92 to the other foot's
    or the head's, but for the crouch's (seed 15: the toes 0.42-0.45 from the other foot's
    end too; its feet stand close, and `attach_piece` joins them by the smaller gap).
    Left out still: a 20-point fragment of the walk's right toes (seed 68), 0.54. Bench
    61-75 (315 cases): those 5 cases change, no other figure of any case; ends within 2 %
    270 -> 273, within 2 % of the truth or the retreated tip 295 -> 300. Over the holes
    clouds of dev seeds 31-60 (210) it joins twice, each the right toes to the right heel
    (wave seeds 41 and 54, end error 8.59 -> 1.27 and 9.59 -> 0.99 %).

    Parameters
    ----------
    points : (n, 3) mm ; normals : (n, 3) unit ; node_of : (n,) main skeleton node of each
        point (−1 none)
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm, the main skeleton
    piece_points : (m, 3) mm ; piece_normals : (m, 3) unit
    piece_nodes : (M, 3) mm ; piece_edges : (F, 2) ; piece_radii : (M,) mm, the piece's skeleton
    attach_factor : float, the gap's bound is twice it, in units of r

    Returns
    -------
    Link (main end node, piece end node, gap mm), or None.
    """
    m = len(piece_nodes)
    if not _is_path(m, piece_edges):
        return None
    padj = adjacency_sets(m, piece_edges)
    piece_ends = [v for v in range(m) if len(padj[v]) <= 1]
    adj = adjacency_sets(len(nodes), edges)
    best = None
    for e, r, own, gaps, near in _end_gaps(adj, radii, node_of, points, cKDTree(piece_points)):
        gap = float(gaps.min())
        tip = min(piece_ends, key=lambda v: float(np.linalg.norm(piece_nodes[v] - nodes[e])))
        girth = max([piece_radii[tip], *(piece_radii[v] for v in padj[tip])])
        bound = min(2 * attach_factor * r, _end_axis(nodes, adj, radii, e)[1])
        if not (max(girth, r) <= CUT_RADII * min(girth, r) and gap < bound
                and _runs_along(points, normals, own, gaps, near, piece_points, piece_normals, gap + r)):
            continue
        if best is None or gap < best.gap:
            best = Link(e, int(tip), gap)
    return best


def _runs_along(points: np.ndarray, normals: np.ndarray, own: np.ndarray, gaps: np.ndarray, near: np.ndarray,
                piece_points: np.ndarray, piece_normals: np.ndarray, reach: float) -> bool:
    """Whether the gap between an end's points and a piece's is a cut across one limb: the
    mean |cosine| of `_gap_cos` below `CUT_COS`."""
    return _gap_cos(points, normals, own, gaps, near, piece_points, piece_normals, reach) < CUT_COS


def _gap_cos(points: np.ndarray, normals: np.ndarray, own: np.ndarray, gaps: np.ndarray, near: np.ndarray,
             piece_points: np.ndarray, piece_normals: np.ndarray, reach: float) -> float:
    """Over the pairs of facing points of an end's points (rows `own` of `points`, mm, unit
    `normals`) and a piece's (`piece_points`, mm, unit `piece_normals`; `gaps`, `near`: each
    own point's distance to its nearest piece point and that point) closer than `reach` mm,
    the mean |cosine| between the way across and the normals at both sides: low across a
    cut through one limb (the rims' normals run across the gap), high between two parts
    side by side (their normals along it)."""
    pair = gaps <= reach
    body, piece = own[pair], near[pair]
    way = piece_points[piece] - points[body]
    way /= np.maximum(np.linalg.norm(way, axis=1), 1e-12)[:, None]
    across = np.abs(np.concatenate([(normals[body] * way).sum(1), (piece_normals[piece] * way).sum(1)]))
    return float(across.mean())


def _body(points: np.ndarray, node_of: np.ndarray) -> tuple[np.ndarray, cKDTree]:
    """The rows of `points` that belong to a node of the main skeleton (`node_of` >= 0) and a
    k-d tree over them."""
    main = np.nonzero(node_of >= 0)[0]
    return main, cKDTree(points[main])


def attach_piece(points: np.ndarray, node_of: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
                 radii: np.ndarray, piece_points: np.ndarray, piece_labels: np.ndarray,
                 piece_nodes: np.ndarray, piece_edges: np.ndarray,
                 attach_factor: float, normals: np.ndarray | None = None,
                 piece_normals: np.ndarray | None = None) -> Link | None:
    """Where a small piece of the cloud continues an end of the main skeleton across a hole.

    A hole in the scan can cut the tip off a limb (the toes of a foot, a shin and its foot):
    D then falls apart, the tip is a small component of its own and the main skeleton ends
    at the edge of the hole. The piece is taken for the limb's continuation when its own
    skeleton is a path (so joining it adds no limb, end or cycle), its points lie on the far
    side of an end of the main skeleton (beyond it along the branch), and the gap between
    them and the points of the end's tip (the end node and its neighbour, on to the first
    node r back, `_tip_nodes`) is either below `attach_factor` ×
    r (r the larger radius of the two), or shorter than the end's branch (end to the first
    node of valence ≠ 2) with the piece's nearest point within `ATTACH_CONE` of the
    branch's axis (from the node ≈ 2 r back to the end). The second case is a straight
    limb that a hole cut across: the simulator's holes are balls of 5 % of the height
    (15 mm on the humanoid), and a forearm of radius 4.6–6.4 mm loses 23–62 mm, 4.5–9.7 r
    (seed 2, 10 % missing: rest, tpose, walk, hand on hip, each its right hand's tip, end
    errors 9.3, 12.9, 27.6, 26.6 % of the height); those pieces lay 5–18 degrees off the
    axis, 80–130 mm branches; toe pieces, 54–71 degrees off the shin, are within 3.5 r.
    Of the ends that take it, the nearest (smallest gap in mm) is joined to the nearer end
    of the piece's path: the gap is what the hole took, and a thick end's radius, which
    widens the gap it accepts, is no reason to prefer it (wave with 10 % missing, seed 14:
    the right forearm, cut off below the elbow, lay 3.45 radii of the head (16.4 mm,
    56.8 mm away, 83 degrees off the neck) and 3.68 radii of the elbow's end (29.7 mm at
    20 degrees); taken by gap / r it became the head's continuation, head end 18.5 %, and
    now continues the arm; over seeds 1-15 with 10 % missing no other piece had two ends
    to choose from whose two orders differ). Wave seed 14 no longer tells them apart (the
    later rules); hand_on_hip seed 48 does: by gap / r the right foot's end was lost
    (13.5 % of the height off).
    "Beyond" is read on the branch's axis, not on the end's last edge: the collapse can
    leave an end on top of its neighbour (wave with 10 % missing, seed 6: the head's end),
    whose edge then points anywhere, and the raised arm that a hole had cut off at the
    shoulder, beside and below the head's end (129 degrees off the neck's axis, 3.4 r
    away), was taken for the head's continuation (4 ends; `join_limb` joins it at the
    chest now). Bench 20k: seeds 1-3 identical, 4-6 topology 62 -> 63 of 63.
    A piece whose skeleton is shorter than the end's r has no axis of its own, so it can be
    no limb of its own (`join_limb` cannot tell what it faces): within `attach_factor` × r
    of an end it is that end's lost tip on whichever side of the end it lies. A crouched
    foot bends back more than 90 degrees from the shin, so its toes lie behind the ankle's
    end on the shin's axis (the crouch with 10 % missing: seed 4, a 43-point fragment
    11.4 mm = 1.40 r from the left ankle's end at 108 degrees, left out, end error 12.9 %;
    seed 15, 57 points 20.3 mm = 2.84 r from it at 107 degrees, taken for the continuation
    of the right foot's complete end 27.8 mm away at 82 degrees, the left foot's end lost,
    14.3 %). Over seeds 1-21 with 10 % missing (147 clouds) nine more pieces that short lie
    within `attach_factor` r behind an end: toes behind their own ankle's end (the crouch,
    seeds 5, 9, 11, 13, 20), where `join_limb` already joined them, and a heel or toes
    behind the other foot's end but nearer an end of their own (rest seed 11; wave seed 14,
    23.8 mm behind the right foot's end, joined by `join_limb` to the left ankle's end
    across 23.3 mm); on those the bench's figures are unchanged. Behind the end, such a
    piece is refused where the gap reads two parts side by side, not a cut through one
    limb (with `normals` given: `_gap_cos` at least `SIDE_COS` over the pairs within the
    gap + r): hand on hip with 10 % missing, seed 95, the left toes (95 points, 1.2 mm
    long) lay 23.9 mm = 3.44 r behind the right foot's end, beside it, and were taken for
    its tip (0.70; the right foot's end lost, 11.5 % of the height off); to the left
    ankle's end, 24.4 mm in front of it, the gap reads 0.33, and `join_cut` joins them
    there. The crouch's toes behind their own ankle's end read 0.52 (seed 75).

    Parameters
    ----------
    points : (n, 3) mm, all points ; node_of : (n,) main skeleton node of each point (−1 none)
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm, the main skeleton
    piece_points : (m, 3) mm ; piece_labels : (m,) node of each point in the piece's skeleton
    piece_nodes : (M, 3) mm ; piece_edges : (F, 2), the piece's skeleton
    attach_factor : float, largest gap in units of the end's radius
    normals : (n, 3) unit, of `points` ; piece_normals : (m, 3) unit, of `piece_points`;
        None: the side-by-side reading is not made

    Returns
    -------
    Link (main end node, piece node, gap mm), or None when the piece continues no end.
    """
    m = len(piece_nodes)
    if not _is_path(m, piece_edges):
        return None
    pdeg = np.bincount(piece_edges.ravel(), minlength=m) if len(piece_edges) else np.zeros(m, int)
    piece_ends = np.nonzero(pdeg <= 1)[0]
    extent = _length(piece_nodes, piece_edges)
    adj = adjacency_sets(len(nodes), edges)
    tree = cKDTree(piece_points)
    best = None
    for e, r, own, gaps, near in _end_gaps(adj, radii, node_of, points, tree, nodes):
        gap = float(gaps.min())
        axis, length = _end_axis(nodes, adj, radii, e)
        ahead = (piece_points[near].mean(0) - nodes[e]) @ axis > 0
        if not ahead and not (extent < r and gap < attach_factor * r
                              and (normals is None or _gap_cos(points, normals, own, gaps, near, piece_points,
                                                               piece_normals, gap + r) < SIDE_COS)):
            continue
        if gap >= attach_factor * r:
            to_piece = piece_points[near[int(np.argmin(gaps))]] - nodes[e]
            if gap >= length or _cos(axis, to_piece) < np.cos(ATTACH_CONE):
                continue
        if best is None or gap < best.gap:
            tip = piece_ends[np.argmin(np.linalg.norm(piece_nodes[piece_ends] - nodes[e], axis=1))]
            best = Link(e, int(tip), gap)
    return best


def join_limb(points: np.ndarray, node_of: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
              radii: np.ndarray, piece_points: np.ndarray, piece_labels: np.ndarray,
              piece_nodes: np.ndarray, piece_edges: np.ndarray, piece_radii: np.ndarray,
              attach_factor: float, body: tuple[np.ndarray, cKDTree] | None = None) -> Link | None:
    """Where a limb cut off at its root by a hole joins the main skeleton, as a new branch.

    A hole in the scan can cut a whole limb off where it leaves the body (an arm at the
    shoulder, a forearm at the elbow) with no stub of the main skeleton pointing at it: D
    falls apart, the limb is a component of its own, and the main skeleton has no end
    that it continues (`attach_piece` finds none). The piece is taken for such a limb when
    its own skeleton is a path (joining it adds one branch and one end, no cycle) and, at
    one of its two ends, with r the larger radius of that end node and its neighbour, the
    gap between the points of those two nodes and the main skeleton's points

    - is below `attach_factor` × r, and the main skeleton's points facing the end (those
      within gap + r of the end's points) lie in front of it: their centroid within
      `LIMB_CONE` of the piece's axis (from the node ≈ 2 r back to the end), or of the
      axis read without the end node, from its neighbour (`_inner_cos`): the collapse can
      leave a piece's end on a sliver of the cut's rim, whose last edge bends the axis
      (T pose with 10 % missing, seed 50: the left arm cut off at the shoulder, 2337
      points, its end node holding 19 points 11.5 mm beside the neighbour's line, which
      holds 224; the axis to it 40 degrees off the arm, the chest's facing points 106
      degrees off it, 8.8 mm = 1.22 r away; read from the neighbour they lie in front, the
      arm joins the chest and the left hand's end is at its tip, 55.5 -> 0.09 %), or
    - is shorter than the piece (its path's length), with that centroid within
      `ATTACH_CONE` of the axis: a wide hole across the root of a straight limb, as in
      `attach_piece`; or shorter than the branch of the main skeleton's end that the
      nearest body point belongs to (that end or its neighbour), when the piece's end lies
      beyond that end on its axis (`_stump`): the piece then faces the stump of the limb
      it continues straight on, the case of `attach_piece` seen from the piece (wave with
      10 % missing, seed 14: the left foot's toes, 136 points, 23.3 mm = 4.3 r from the
      left ankle's end, 5 degrees off their axis but 88 degrees off the shin's, so neither
      case took them; end error 8.8 -> 1.2 %; before the shin was joined they faced the
      right foot's end at 20 degrees, 23.8 mm away, but lay behind it, 2.6 mm). In both,
      the body may be read where the axis points as well: the body point nearest the end
      node, when it lies within `ATTACH_CONE` of the axis, or else the nearest body point
      within that cone (`_axis_hit`), when the gap from the end's points to it (then the
      gap to compare) is at least `attach_factor` × r. Across a wide hole the centroid of
      the facing points says little: those within gap + r of the end's points are a handful at the
      edge of the gap, off to the side the end's points reach (10 % missing: hand_on_hip
      seed 14, the right forearm cut off at the elbow with its upper arm gone, 32.3 mm =
      5.2 r from the body, the centroid 38 degrees off its axis, the point nearest its end
      node 10 degrees, at the shoulder; wave seed 9, the left forearm, 25.2 mm, 54 and 15
      degrees; wave seed 21, the left leg cut off above the knee, 12.3 mm, 102 and 25
      degrees; each limb was left out, its end lost). Read so, the limb joins the node of
      that point: the point nearest the gap may lie on another limb beside it (shins cut
      below the knee, 10 % missing: rest seed 5, wave seeds 6 and 12, where the gap's
      nearest point is on the other leg while the axis points at the knee's stump; joined
      there, the leg got a third branch, 6 ends). The axis can also point past a part of
      the body beside the end, which is then the nearest: a hole across a knee leaves the
      thigh a stump shorter than `prune_factor` radii of the pelvis, which pruning removes
      (`prune_short_branches`), and the shin's upper end sees the other knee beside it
      (10 % missing: rest and tpose seed 22, the right shin, 1599 and 1436 points, its
      thigh's stump 0.77 and 1.97 r long, the other knee 25.1 and 21.1 mm away, 99 and 97
      degrees off, the thigh's points 33.4 mm up the axis, 5.05 and 4.69 r; wave seed 24
      before c088339's contraction, which keeps its thigh to the knee, the left shin,
      23.8 mm, 3.69 r; each left out, the pelvis no junction, 18.9-22.9 % off, and a
      foot's end lost), or a forearm whose upper arm a hole took sees the
      chest's side (rest seed 14, 33.6 mm at 66 degrees, the shoulder 41.7 mm = 6.61 r up
      the axis; walk seed 26, 33.8 mm at 63 degrees, 39.1 mm = 6.22 r; hand end 51 and 55 %
      off). Nearer than `attach_factor` r, a part in line is the first case's to read: the
      walk's upper arm (427 points, 0.9 r beside the chest, 131 degrees off) faces the end
      of its forearm, joined across the gap, only along its axis, 18.5 mm = 2.65 r away; it
      is a piece of the limb that the join spans, and joined it made a sixth end. No
      reading of this case joins an end of the body that the piece does not continue
      (`_takes_end`): an end is a limb's tip, and a limb joined to it from the side takes
      that tip away (wave seed 8, the left arm cut off at the shoulder, whose axis points up
      past the neck at the head, 43.5 mm = 6.48 r: joined there, the head's end was lost
      for the hand's; the walk's upper arm, whose other end's axis meets the head 29.6 mm
      away, shorter than its 29.7 mm). Nor does a point where the cone's rim grazes a
      surface alongside the axis count as where it points (`_grazes`): a separate capsule
      parallel to the trunk, 2 r beside it (the tests' "beside"), met the trunk's side at
      29.9 degrees, 73 mm away, shorter than itself, the surface there 81-90 degrees off
      square to the axis; the thigh stumps above are met 10.5-15.9 degrees in, the
      shoulders 24.1 and 28.9 degrees in on surfaces 25-32 degrees off square.

    A piece beside the body and parallel to it sees the body at ≈ 90 degrees from its
    axis; one off the end of a limb's axis farther than its own length and `attach_factor`
    r is out too: both stay separate components. The end with the smallest gap / r is
    joined to the main node that owns the body point nearest the gap or, when a branch node
    or an end lies within twice that node's radius (a diameter of the body there), to the
    nearest such node: a branch node is then the junction where the body's other limbs
    meet (an arm at the chest), an end the stump of the limb the piece continues at an
    angle (toes cut off in front of an ankle, where `attach_piece` looks only straight
    on); joining the node beside either would add a branch node and, for the end, a
    short spurious branch. In the first case the node is also taken to an end whose tip
    it is part of, when the piece lies beyond that end (`_tip_end`): the foot beyond the
    shin's end, its nearest body point on a shin node farther than twice its radius from
    that end.

    Measured (bench figures, 20k points, 10 % missing, seed 3: arms cut off at the
    shoulder and a forearm at the elbow, 863–2003 points): the joining ends lie 0.68–2.47 r
    from the body and see it 18–56 degrees off their axis (the hanging arms of walk and
    hand on hip face the chest's side rather than the shoulder), wave's upper arm 4.06 r
    = 24 mm away at 11 degrees, 0.28 of its length; the far ends of the same pieces see
    the body 118–176 degrees off. The branch node snapped to lay 0.65–1.83 of the nearest
    node's radii from it. Topology of the 7 seed-3 missing cases 1 → 6 of 7. Held-out
    seeds 4–6 (21 missing cases): topology 15 → 17 (rest and walk at seed 6, whole arms);
    end error of crouch at seed 5 13.2 → 1.7 %: its toes (82 points) joined an ankle node
    1.7 r from the leg's end, a branch node and a stub end until ends were snapped to as
    well. Over seeds 1–6 every end joined lay 0.68–4.06 r from the body at 11–56 degrees;
    the pieces refused were a wrist 6 r beyond a gap as long as itself (wave, seed 2) and
    shins whose thigh the main skeleton had lost, 3.0–4.1 r away with the body 87–106
    degrees off (wave, seeds 4 and 6).

    Parameters
    ----------
    points : (n, 3) mm, all points ; node_of : (n,) main skeleton node of each point (−1 none)
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm, the main skeleton
    piece_points : (m, 3) mm ; piece_labels : (m,) node of each point in the piece's skeleton
    piece_nodes : (M, 3) mm ; piece_edges : (F, 2) ; piece_radii : (M,) mm, the piece's skeleton
    attach_factor : float, largest gap of the first case, in units of the end's radius
    body : the rows of `points` with a node and their k-d tree (`_body`), if already built

    Returns
    -------
    Link (main node, piece end node, gap mm), or None when the piece is not a limb of the body.
    """
    m = len(piece_nodes)
    if not _is_path(m, piece_edges):
        return None
    padj = adjacency_sets(m, piece_edges)
    adj = adjacency_sets(len(nodes), edges)
    main, tree = _body(points, node_of) if body is None else body
    length = _length(piece_nodes, piece_edges)
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    best = None
    for p, r, own, gaps, near in _end_gaps(padj, piece_radii, piece_labels, piece_points, tree):
        gap = float(gaps.min())
        axis, _ = _end_axis(piece_nodes, padj, piece_radii, p)
        rim = points[main[np.unique(near[gaps <= gap + r])]]
        cos = _cos(axis, rim.mean(0) - piece_nodes[p])
        b0 = int(node_of[main[near[int(np.argmin(gaps))]]])
        inner = _inner_cos(piece_nodes, padj, piece_radii, p, rim.mean(0))
        if gap < attach_factor * r and max(cos, inner) >= np.cos(LIMB_CONE):
            b0 = _tip_end(nodes, adj, radii, b0, piece_nodes[p])
        else:
            hit = main[tree.query(piece_nodes[p])[1]]
            readings = [(cos, b0, gap), (_cos(axis, points[hit] - piece_nodes[p]), int(node_of[hit]), gap)]
            ahead = _axis_hit(points[main], tree, piece_nodes[p], axis)
            if ahead is not None:
                wide = float(np.linalg.norm(piece_points[own] - points[main[ahead]], axis=1).min())
                if wide >= attach_factor * r:
                    readings.append((1.0, int(node_of[main[ahead]]), wide))
            b0 = _first_reading(nodes, adj, deg, radii, readings, length, piece_nodes[p])
            if b0 < 0:
                continue
        if best is None or gap / r < best[0]:
            best = (gap / r, b0, p, gap)
    if best is None:
        return None
    _, b0, p, gap = best
    return Link(_snap(nodes, deg, radii, b0), p, gap)


def join_blob(node_of: np.ndarray, nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray,
              piece_points: np.ndarray, piece_nodes: np.ndarray, piece_edges: np.ndarray,
              piece_radii: np.ndarray, attach_factor: float, body: tuple[np.ndarray, cKDTree]) -> Link | None:
    """Where a piece with no axis of its own, that neither continues an end nor joins as a
    limb, joins the main skeleton: the tip of a limb whose whole stalk a hole took.

    A piece whose skeleton is a path shorter than its radius r (the larger radius of an end
    node and its neighbour) has no axis to face the body with, so `join_limb` cannot read
    what it faces, and `attach_piece` takes it only within `attach_factor` r of an end
    (that end's lost tip). When a hole takes a limb's stalk down to the root, no end is
    left to continue: the piece is joined to the main node that owns the body point
    nearest its points (snapped to a node of valence ≠ 2 within twice that node's radius,
    `_snap`: the junction of the limbs that meet there) when that gap is below
    `attach_factor` r, at the piece's end node nearest that point. Asked only when
    neither of the others offers a link for the piece: the nearest body point may lie on
    another limb (T pose with 10 % missing, seed 48: a 110-point piece of the left shin,
    4 mm long, lies 20.8 mm from the right shin and 21.1 mm below the left thigh's end,
    whose tip `attach_piece` reads it as; joined to the right shin, 6 ends).

    Measured (bench figures, 20k points, 10 % missing): wave seed 50, a hole round the
    neck cut the head off (1869 points, two nodes 6 mm apart across it, r = 17.4 mm), the
    chest's points 14.1 mm (0.81 r) away, the body's neck stub gone: left out, 4 ends and
    the head's end 26.5 % of the height off; joined at the chest, 5 ends, 2 branch nodes,
    head end 3.0 % (the top of the head is in the hole too: its nearest point 3.4 %).

    Parameters
    ----------
    node_of : (n,) main skeleton node of each point (−1 none)
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm, the main skeleton
    piece_points : (m, 3) mm ; piece_nodes : (M, 3) mm ; piece_edges : (F, 2) ;
    piece_radii : (M,) mm, the piece's skeleton
    attach_factor : float, largest gap in units of r
    body : the rows of `points` with a node and their k-d tree (`_body`)

    Returns
    -------
    Link (main node, piece end node, gap mm), or None.
    """
    m = len(piece_nodes)
    if not _is_path(m, piece_edges) or m < 2:
        return None
    padj = adjacency_sets(m, piece_edges)
    ends = [v for v in range(m) if len(padj[v]) == 1]
    r = float(max(max(piece_radii[e], piece_radii[next(iter(padj[e]))]) for e in ends))
    length = _length(piece_nodes, piece_edges)
    main, tree = body
    gaps, near = tree.query(piece_points)
    i = int(np.argmin(gaps))
    if not (length < r and gaps[i] < attach_factor * r):
        return None
    nearest = tree.data[near[i]]
    p = min(ends, key=lambda e: float(np.linalg.norm(piece_nodes[e] - nearest)))
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    return Link(_snap(nodes, deg, radii, int(node_of[main[near[i]]])), p, float(gaps[i]))


def _inner_cos(nodes: np.ndarray, adj: list[set[int]], radii: np.ndarray, end: int,
               target: np.ndarray) -> float:
    """Cosine of the angle between the axis of an end node's branch read without the end node
    (from the node ≈ 2 r back of its neighbour q to q, `_end_axis` on the branch cut at q)
    and the way from q to `target` (3,) mm; −1 when q is the branch's only other node or
    has other neighbours."""
    q = next(iter(adj[end]))
    if len(adj[q]) != 2:
        return -1.0
    cut = [set(a) for a in adj]
    cut[q].discard(end)
    cut[end] = set()
    axis, _ = _end_axis(nodes, cut, radii, q)
    return _cos(axis, target - nodes[q])


def _axis_hit(body: np.ndarray, tree: cKDTree, end: np.ndarray, axis: np.ndarray) -> int | None:
    """Row of `body` (m, 3) mm (`tree` over it) nearest the point `end` (3,) mm among those
    within `ATTACH_CONE` of `axis` (3,) from it: where a limb's axis meets the body; None
    when no body point lies in that cone, or when that point is where the cone's rim
    grazes a surface that runs alongside the axis (`_grazes`)."""
    way = body - end
    dist = np.linalg.norm(way, axis=1)
    inside = np.nonzero(way @ axis >= np.cos(ATTACH_CONE) * dist * np.linalg.norm(axis))[0]
    if len(inside) == 0:
        return None
    hit = int(inside[np.argmin(dist[inside])])
    return None if _grazes(body, tree, hit, end, axis) else hit


def _grazes(body: np.ndarray, tree: cKDTree, hit: int, end: np.ndarray, axis: np.ndarray) -> bool:
    """Whether the body point `hit` nearest `end` within `ATTACH_CONE` of `axis` lies where
    the cone's rim meets a surface alongside the axis: the surface there (the plane of its
    `GRAZE_NEIGHBOURS` nearest points) is more than `LIMB_CONE` off square to the axis, and
    the point lies within one point spacing there (their median distance) of the rim. A
    surface alongside the axis is met at the rim whatever the cone's width: the body runs
    beside the piece there, the axis does not point at it. A stump round the axis (what a
    hole left of the piece's own limb) is met inside the cone, a surface across the axis
    faces it."""
    dist, near = tree.query(body[hit], GRAZE_NEIGHBOURS)
    patch = body[near] - body[near].mean(0)
    normal = np.linalg.eigh(patch.T @ patch)[1][:, 0]
    way = body[hit] - end
    reach = float(np.linalg.norm(way))
    angle = np.arccos(np.clip(_cos(way, axis), -1.0, 1.0))
    return bool(abs(_cos(normal, axis)) < np.cos(LIMB_CONE)
                and angle >= ATTACH_CONE - float(np.median(dist[1:])) / max(reach, 1e-12))


def _takes_end(nodes: np.ndarray, adj: list[set[int]], deg: np.ndarray, radii: np.ndarray, b0: int,
               tip: np.ndarray) -> bool:
    """Whether a limb joined at node b0 would be joined to an end of the body (`_snap`) that
    it does not continue: `tip` (mm), the limb's end, not beyond that end on its axis
    (`_stump`). Such a join takes the end's limb for the root of the new one."""
    b = _snap(nodes, deg, radii, b0)
    return bool(deg[b] == 1 and not _stump(nodes, adj, radii, b, tip)[0] > 0)


def _snap(nodes: np.ndarray, deg: np.ndarray, radii: np.ndarray, b0: int, mine: set[int] = frozenset()) -> int:
    """Where a limb joins the body at node b0 (`join_limb`, `join_stumps`): the nearest node
    of valence ≠ 2 (`deg`; not one of `mine`, the limb's own) when one lies within twice b0's
    radius (a diameter of the body there), else b0."""
    snap = np.array([v for v in np.nonzero(deg != 2)[0] if v not in mine], np.int64)
    if len(snap):
        d = np.linalg.norm(nodes[snap] - nodes[b0], axis=1)
        if d.min() <= 2 * radii[b0]:
            return int(snap[np.argmin(d)])
    return b0


def join_facing_ends(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
                     radii: np.ndarray) -> np.ndarray:
    """Edges of a skeleton with each pair of ends that a hole cut apart joined again.

    A hole across a limb that lies on a loop of the shape (the hand-on-hip's forearm, whose
    hand closes the loop at the hip) leaves D in one piece, so no piece is joined
    (`attach_piece`, `join_limb`): the skeleton has two ends facing each other across the
    hole and the loop is lost. An end e is joined to another end b when the way from e to
    the nearest of b's points (those of b and its neighbour) is within `ATTACH_CONE` of e's
    axis (from the node ≈ 2 r back to e) and the gap, from e's points (e and its
    neighbour) to b's, is shorter than e's branch (end to the first node of valence ≠ 2),
    the second case of `attach_piece`. b's own axis is not asked for: a hole at an elbow
    leaves the upper arm's end pointing along the upper arm, at right angles to the
    forearm. Nor is b joined when another part of the skeleton lies nearer in front of e
    (`_blocked`: a point of neither e's branch nor b and its neighbour, within the gap of
    e's points and the cone of its axis): then e points at that part, not at b (hand_on_hip
    with 10 % missing, seeds 7-9: a hole at the left shoulder left the arm's stump pointing
    up past the chest at the head's end; without the test it was joined to it, the head
    lost its end and the end error went from 1.1-1.2 to 51-62 %). Ends are taken in order,
    each at most once. Run on the skeleton with its
    pieces joined (the end of a stump that a piece continues is no end any more: run before,
    rest and hand_on_hip with 10 % missing, seeds 1 and 3, joined such a stump to another
    end instead, end errors 1.2 -> 10-11 %). Bench: topology held-out seeds 4-6 62 -> 63
    of 63 (that case alone changes), seeds 1-3 unchanged (62).

    Measured (bench figures, 20k points): hand_on_hip with 10 % missing, seed 6, a hole took
    the left forearm's 20 mm below the elbow: the forearm's end saw the elbow's 14 degrees
    off its axis across a 21.7 mm gap (3.3 r) on a 56 mm branch; joined, the skeleton has the
    figure's 4 ends, 3 branch nodes and 1 cycle (it had 6 ends, no cycle). Over seeds 1-3
    (63 clouds) no other pair of ends comes within 54 degrees of an axis (the smallest: the
    waving hand and the head, 72 mm apart at 54 degrees); the crouch's feet, 1.6-2.7 r
    apart, and the dog's paws, 3.7-4.5 r, see each other 86-142 degrees off.

    Parameters
    ----------
    points : (n, 3) mm ; labels : (n,) node of each point
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm

    Returns
    -------
    edges : (E', 2), with one edge per pair joined
    """
    adj = adjacency_sets(len(nodes), edges)
    ends = [v for v in range(len(nodes)) if len(adj[v]) == 1]
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(nodes) + 1))
    own = {e: _end_members(order, bounds, adj, e) for e in ends}
    trees = {e: cKDTree(points[own[e]]) for e in ends if len(own[e])}
    tree = cKDTree(points[labels >= 0])
    joined: set[int] = set()
    new = []
    for e in ends:
        r = float(max(radii[e], radii[next(iter(adj[e]))]))
        if e in joined or len(own[e]) == 0 or not r > 0:
            continue
        axis, length = _end_axis(nodes, adj, radii, e)
        for b in ends:
            if b == e or b in joined or len(own[b]) == 0:
                continue
            gaps, near = trees[b].query(points[own[e]], distance_upper_bound=length)
            gap = float(gaps.min())
            if not gap < length:
                continue
            to_b = points[own[b][near[int(np.argmin(gaps))]]] - nodes[e]
            if _cos(axis, to_b) >= np.cos(ATTACH_CONE) and not _blocked(points, labels, nodes, adj, e, b, own, gap, axis, tree):
                new.append((e, b))
                joined.update((e, b))
                break
    return np.vstack([edges, np.array(new, np.int64).reshape(-1, 2)]) if new else edges


def _blocked(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, adj: list[set[int]], e: int,
             b: int, own: dict, gap: float, axis: np.ndarray, tree: cKDTree) -> bool:
    """Whether, for end e facing end b across `gap` mm along `axis`, a point of another part
    of the skeleton (neither e's branch nor b and its neighbour) lies nearer in front of e:
    within `gap` of e's points and within `ATTACH_CONE` of the axis (`tree` over the points
    with a node, `labels` >= 0)."""
    mine = set(walk_branch(adj, e, next(iter(adj[e])))[:-1]) | {b, next(iter(adj[b]))}
    rows = np.nonzero(labels >= 0)[0]
    hits = np.unique(np.concatenate(tree.query_ball_point(points[own[e]], gap)))
    if len(hits) == 0:
        return False
    hits = rows[hits.astype(np.int64)]
    hits = hits[~np.isin(labels[hits], list(mine))]
    way = points[hits] - nodes[e]
    cos = way @ axis / np.maximum(np.linalg.norm(way, axis=1) * np.linalg.norm(axis), 1e-12)
    return bool((cos >= np.cos(ATTACH_CONE)).any())


def join_bent_ends(nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray, attach_factor: float) -> np.ndarray:
    """Edges of a skeleton with each pair of ends that a hole at a bent joint cut apart
    joined again: the two stumps of one limb (the upper arm's and the forearm's), each
    ending at the hole's rim, whose axes run on to the joint in the hole.

    An end e and an end b (r_e, r_b the larger radius of each end and its neighbour, the
    axes as `_end_axis` reads them) are joined when their axis lines meet in front of both:
    the points of closest approach lie s mm on along e's axis and t mm on along b's, with
    -r_e <= s < 2 `attach_factor` r_e and -r_b <= t < 2 `attach_factor` r_b (the joint is
    in front of each end, or inside its tip, and a hole spans a few radii of the limb it
    cuts: `join_cut`'s bound), and they pass within min(r_e, r_b) of each other (within the
    thinner limb's cross-section). A straight limb cut across is `join_facing_ends`' case
    (its axes are parallel, their lines meet nowhere); ends side by side point the same way
    and their lines never meet in front of both (the feet: 34 mm apart, parallel), ends of
    two limbs that leave one junction meet behind both (the head's and a shoulder stub's:
    s, t -46 to -57 mm). Ends are taken in order, each at most once.

    The readings of the other joins see the far stump off the end's axis by the joint's
    bend: hand on hip with 10 % missing, a hole at the left elbow (the arm bends by 99
    degrees there), seeds 29, 66, 88, 92, 143, 149: the end nodes of the upper arm and the
    forearm 18.4-39.7 mm apart, one seeing the other 1-42 degrees off its axis and the other
    95-99 degrees off (`_faces_back` asks for less than 90 both ways; at seed 88
    `join_facing_ends` was blocked by the upper arm's own nodes): 6 ends and no cycle. Their
    axes met -0.2-17.2 mm in front of one end and 18.2-59.9 mm in front of the other (at
    most 6.1 r), 0.1-2.1 mm apart. The pairs `_faces_back` joins (seeds 17, 62, 72) meet
    10-13.7 mm in front of both. Hand on hip with 10 % missing, seeds 1-150: topology 131
    -> 136 of 150 (all but seed 149, whose hip stays fused into the pelvis: 4 ends, 2
    branch nodes and the loop), junctions within 2 % 107 -> 109, no case worse. Over the
    bench's seeds 76-82 (147 clouds, all figures and conditions) the 80 other pairs of ends
    within `attach_factor` r of each other (the feet, a foot and the other leg's end at the
    ankle, the walk's head and a hand) all pass 3.8-35 mm apart, and the 5 within 8 mm
    meet 339-4912 mm from the ends.

    Parameters
    ----------
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm
    attach_factor : float, a hole's span in units of r is twice it

    Returns
    -------
    edges : (E', 2), with one edge per pair joined
    """
    adj = adjacency_sets(len(nodes), edges)
    ends = [v for v in range(len(nodes)) if len(adj[v]) == 1]
    rad = {e: float(max(radii[e], radii[next(iter(adj[e]))])) for e in ends}
    axes = {e: _end_axis(nodes, adj, radii, e)[0] for e in ends if rad[e] > 0}
    joined: set[int] = set()
    new = []
    for i, e in enumerate(ends):
        for b in ends[i + 1:]:
            if e in joined or b in joined or e not in axes or b not in axes:
                continue
            meet = _axes_meet(nodes[e], axes[e], nodes[b], axes[b])
            if meet is None:
                continue
            s, t, miss = meet
            if (-rad[e] <= s < 2 * attach_factor * rad[e] and -rad[b] <= t < 2 * attach_factor * rad[b]
                    and miss <= min(rad[e], rad[b])):
                new.append((e, b))
                joined.update((e, b))
    return np.vstack([edges, np.array(new, np.int64).reshape(-1, 2)]) if new else edges


def _axes_meet(a: np.ndarray, u: np.ndarray, b: np.ndarray, w: np.ndarray) -> tuple[float, float, float] | None:
    """Closest approach of the lines a + s u and b + t w (points (3,) mm, directions (3,)):
    s and t in mm along the unit directions, and the lines' distance there, mm; None when
    the lines are parallel (their directions within 10⁻⁶ of it)."""
    u = u / np.linalg.norm(u)
    w = w / np.linalg.norm(w)
    c = float(u @ w)
    den = 1.0 - c * c
    if den < 1e-6:
        return None
    d = b - a
    s = (float(d @ u) - c * float(d @ w)) / den
    t = (c * float(d @ u) - float(d @ w)) / den
    return s, t, float(np.linalg.norm(a + s * u - b - t * w))


def join_stumps(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
                radii: np.ndarray, attach_factor: float, junction_reach: float = 3.0) -> np.ndarray:
    """Edges of a skeleton with each limb that a hole cut off at its root, but that the
    shape still holds on a loop, joined to the part of the body it faces.

    The hand on the hip closes a loop through the arm: a hole across the shoulder or the
    elbow leaves D in one piece (the arm hangs from the hip), so `join_limb` never sees the
    limb, and the skeleton has an end at the cut facing the chest, the loop lost. An end e is
    such a stump when it faces another part of the skeleton as `join_limb`'s first case
    faces a piece to the body: the gap between the points of e and its neighbour and those
    of any node off e's branch (end to the first node of valence ≠ 2) is below
    `attach_factor` × r (r the larger radius of e and its neighbour), and those points
    within gap + r of e's lie in front of it, their centroid within `LIMB_CONE` of e's axis
    (from the node ≈ 2 r back); or, as in `attach_piece`'s and `join_limb`'s second case
    (a wide hole across a straight limb), the gap is shorter than e's branch and that
    centroid lies within `ATTACH_CONE` of the axis (hand_on_hip with 10 % missing, seed
    47: a hole took the left forearm's lower half, the hand still on the hip; the forearm's
    end faced the trunk at the hip 24.8 mm = 3.70 r away, 5 degrees off its axis, on a
    112 mm branch: 5 ends and no cycle; joined, 4 ends and the loop, the hip still fused
    into the pelvis). e is joined to the node owning the point nearest the gap, or
    to the nearest node of valence ≠ 2 within twice its radius (`_snap`): the chest's
    junction, or the end across the cut. Ends are taken in order; an end joined to is no
    end any more.

    An end that faces back is read as well: when the nearest part is an end b (after
    `_snap`) that sees e's points in front of it too (`_faces_back`), e is joined to b
    across any gap below `attach_factor` × r, with their points less than 90 degrees off
    either axis. That is a limb cut at a bent joint, its two stumps facing each other
    obliquely: hand on hip with 10 % missing, seeds 62 and 72, a hole at the left elbow
    (the arm bends by 100 degrees there) left the upper arm's end and the forearm's 6.1
    and 7.7 mm apart (1.0-1.5 r), each seeing the other 60-67 degrees off its axis, past
    `LIMB_CONE`: 6 ends, no cycle; joined, the figure's 4, 3 and 1. Ends side by side do
    not see each other in front both ways (the crouch's feet, the hands beside the
    thighs: 86-142 degrees off, `join_facing_ends`).

    Where none of these takes e, the body is read where e's axis points, as `join_limb`
    reads a piece's (`_axis_hit`: the body point nearest e within `ATTACH_CONE` of the
    axis, not where the cone's rim grazes a surface alongside it): e is joined there when
    the gap from its points to that point is at least `attach_factor` × r and shorter than
    its branch and than 2 × `attach_factor` × r (the bound of `join_cut`: a hole spans a few
    radii of the limb it cut), and that point's node (after `_snap`) is no end (a limb
    joined to an end from the side takes that end's tip, `_takes_end`). A hole that took the
    hand on the hip leaves the forearm's end at the wrist facing the hip across the
    hand's length, the body points nearest it beside the waist: hand on hip with 10 %
    missing, seeds 8, 42,
    99, 18.4-20.9 mm (3.8-4.4 r) away, 50-71 degrees off the axis, which meets the hip
    24.3-24.5 mm on (gap 20.2-21.3 mm): 5 ends, no cycle; joined, 4 ends and the loop, and
    at seeds 8 and 99 the hip its own branch node (1.9 and 0.8 mm from the joint; seed 42
    keeps it fused into the pelvis). Hand on hip with 10 % missing, seeds 1-105 (with the
    other readings): topology 89 -> 93 of 105 (seeds 8, 25, 44, 99), junctions within 2 %
    69 -> 74, ends and p95 unchanged, no case worse (seed 100: 6 ends and no cycle -> 5,
    4 branch nodes and the loop). Over the bench's seeds 61-63 (63 clouds, all figures
    and conditions) no other end reads so, and on the bench's seeds 61-63, 73-75 and
    76-78 (189 cases) it changes none. Without the bound of 2 × `attach_factor` × r, a
    head with noise joined its chest: hand on hip with 0.3 % noise, seed 116, the head's
    tip node of radius 1.8 mm read its axis over 3.6 mm, pointing down, and the chest 39.9
    mm (22 r) away met it (3 ends and 2 cycles, the head end 62 % of the height off); the
    stumps that this reading joins at seeds 8, 25, 44 and 99 are 4.2-5.3 r from the body.

    When that node lies more than its radius off e's axis, the join goes through a new
    node where the axis meets the far side of the hole (`_far_rim`, `_bridge`): the limb
    runs straight on across the hole, as its stump points, and meets the body there, not
    at the body's node. Joined straight to the pelvis, the hand on the hip's forearm
    stump (a hole took the forearm's lower half; the hand, still on the hip, is the body's
    points there) bent off its axis by 20-26 mm at the pelvis node, 1.3-1.7 of that node's
    radius: `split_junctions` then read the hand's axis over the elbow's bend, it passed
    through the pelvis node, and the hip stayed fused into the pelvis (seeds 26, 30, 39,
    47, 101: two branch nodes, the hip 5.6-6.7 % of the height from the nearest). Through
    the node at the far rim (at the wrist, 23-28 mm from e) the hand's axis is the
    forearm's and meets the left leg's at the hip: each gets the figure's 3 branch nodes,
    the hip 0.7-4.2 % off. Hand on hip with 10 % missing, seeds 1-60: topology 49 -> 53 of
    60, junctions within 2 % 41 -> 43, no case worse; the stumps at the shoulder (seeds 7,
    9: the chest's node 27-32 mm off the arm's axis) get the node at the chest's side and
    keep their figures. Where the far rim lies in the hole itself (no body point within
    the stump's radius of it) and beyond the body node's junction (more than
    `junction_reach` × its radius from it), the new node goes to the body node's points
    beyond its radius on the stump's side, the rest of the limb folded into it
    (`_folded_part`).

    Measured (bench clouds, 20k points, 10 % missing): hand_on_hip seed 7, a hole at the
    left shoulder left the arm's end 8.1 mm (1.23 r) from the chest, 32 degrees off its
    axis (5 ends, 3 branch nodes, no cycle; joined, the figure's 4, 3 and 1); seed 17, a
    hole at the left elbow left the upper arm's end and the forearm's 8.2 mm apart, the
    first 1.24 r from the second, 57 degrees off its axis (6 ends; joined, 4, 3 and 1);
    seed 9, the arm's end at the shoulder 1.82 r from the chest, its nearest point 25
    degrees off (the loop comes back; its hip junction is still lost into the pelvis).
    Over seeds 1-7 and 16-21
    in all three conditions (273 clouds, /tmp/h38/stumpsurv.py) every other end within
    3.5 r of another part saw it 90 degrees or more off its axis (the crouch's feet, the
    hands beside the thighs), the nearest part as well as the centroid; on seeds 7-15
    helper-36's survey of the nearest part found the arm stumps of seeds 7 and 9 alone
    within 89 degrees.

    Parameters
    ----------
    points : (n, 3) mm ; labels : (n,) node of each point (−1 none)
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm
    attach_factor : float, largest gap in units of the end's radius
    junction_reach : float, extent of a junction round its node, in units of its radius
        (`SimplificationParams.junction_reach`)

    Returns
    -------
    labels : (n,) ; nodes : (N', 3) mm ; edges : (E', 2) ; radii : (N',) mm, with one
    edge per stump joined straight and two, through a new node appended, per stump joined
    through the far rim
    """
    adj = adjacency_sets(len(nodes), edges)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(nodes) + 1))
    rows = np.nonzero(labels >= 0)[0]
    tree = cKDTree(points[rows])
    new = []
    for e in [v for v in range(len(nodes)) if len(adj[v]) == 1]:
        if len(adj[e]) != 1:
            continue
        nb = next(iter(adj[e]))
        r = float(max(radii[e], radii[nb]))
        own = _end_members(order, bounds, adj, e)
        if len(own) == 0 or not r > 0:
            continue
        mine = set(walk_branch(adj, e, nb)[:-1])
        axis, length = _end_axis(nodes, adj, radii, e)
        reach = float(np.linalg.norm(points[own] - nodes[e], axis=1).max()) + max(attach_factor * r, length)
        other = rows[np.asarray(tree.query_ball_point(nodes[e], reach), np.int64)]
        other = other[~np.isin(labels[other], list(mine))]
        if len(other) == 0:
            continue
        sub = cKDTree(points[other])
        gaps, near = sub.query(points[own])
        gap = float(gaps.min())
        rim = points[other[np.unique(near[gaps <= gap + r])]]
        cos = _cos(axis, rim.mean(0) - nodes[e])
        deg = np.array([len(a) for a in adj])
        b = _snap(nodes, deg, radii, int(labels[other[near[int(np.argmin(gaps))]]]), mine | {e})
        if not (gap < attach_factor * r and cos >= np.cos(LIMB_CONE)
                or gap < length and cos >= np.cos(ATTACH_CONE)
                or gap < attach_factor * r and cos > 0 and _faces_back(points, order, bounds, nodes, adj, radii, b,
                                                                        points[own])):
            hit = _axis_hit(points[other], sub, nodes[e], axis)
            if hit is None:
                continue
            wide = float(np.linalg.norm(points[own] - points[other[hit]], axis=1).min())
            b = _snap(nodes, deg, radii, int(labels[other[hit]]), mine | {e})
            if not (attach_factor * r <= wide < min(2 * attach_factor * r, length) and deg[b] != 1):
                continue
            rim = points[other[hit]][None]
        new.append((e, b, _far_rim(nodes, radii, e, b, axis, rim), r, mine | {e}))
        adj[e].add(b)
        adj[b].add(e)
    return _bridge(points, labels, nodes, edges, radii, new, junction_reach)


def _faces_back(points: np.ndarray, order: np.ndarray, bounds: np.ndarray, nodes: np.ndarray,
                adj: list[set[int]], radii: np.ndarray, b: int, facing: np.ndarray) -> bool:
    """Whether node b is an end that sees the points `facing` ((m, 3) mm, a stump's, in
    front of whose end b lies) in front of it too: the centroid of those within its gap +
    r of b's points (b and its neighbour; r the larger radius of the two) less than 90
    degrees off b's axis. `order`, `bounds`: the points of each node (`join_stumps`)."""
    if len(adj[b]) != 1:
        return False
    nb = next(iter(adj[b]))
    own = _end_members(order, bounds, adj, b)
    if len(own) == 0:
        return False
    gaps = cKDTree(points[own]).query(facing)[0]
    rim = facing[gaps <= gaps.min() + max(radii[b], radii[nb])]
    return _cos(_end_axis(nodes, adj, radii, b)[0], rim.mean(0) - nodes[b]) > 0


def _end_members(order: np.ndarray, bounds: np.ndarray, adj: list[set[int]], e: int) -> np.ndarray:
    """Rows of the points of the end node e and of its neighbour; `order` sorts the points
    by node and `bounds[v]:bounds[v + 1]` is node v's run in it."""
    return np.concatenate([order[bounds[v]:bounds[v + 1]] for v in (e, next(iter(adj[e])))])


def _far_rim(nodes: np.ndarray, radii: np.ndarray, e: int, b: int, axis: np.ndarray,
             rim: np.ndarray) -> np.ndarray | None:
    """Where a stump e's limb meets the body across the hole (`join_stumps`), when that is
    not at the body node b it joins: the point of e's axis (3,) level with the centroid of
    the body points facing the gap (`rim`, (m, 3) mm), the far side of the cut; None when b
    lies within its own radius of the axis (the limb runs into b's cross-section)."""
    u = axis / np.linalg.norm(axis)
    w = nodes[b] - nodes[e]
    if np.linalg.norm(w - (w @ u) * u) <= radii[b]:
        return None
    return nodes[e] + u * float((rim.mean(0) - nodes[e]) @ u)


def _bridge(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray,
            joins: list, junction_reach: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The stumps' joins (`join_stumps`: end, body node, far rim or None, radius mm, the
    stump's own nodes) as edges; a join with a far rim x goes through a new node there,
    which takes the body points within the stump's radius of x (none of the stump's own)
    and has that radius. Where x lies in the hole (no body point within that radius), the
    limb's far part may still be in the body node b, folded into it by the collapse
    (`_folded_part`, beyond `junction_reach` × b's radius): then the new node is at those
    points' centroid and takes them. Without either (nothing there) the end is joined
    straight to the body node."""
    labels = labels.copy()
    out = []
    for e, b, x, r, mine in joins:
        take = np.zeros(0, np.int64)
        if x is not None:
            rows = np.nonzero(labels >= 0)[0]
            rows = rows[~np.isin(labels[rows], list(mine))]
            take = rows[np.linalg.norm(points[rows] - x, axis=1) < r]
            if len(take) == 0:
                take = _folded_part(points, labels, nodes, radii, b, x, junction_reach)
                if len(take):
                    x = points[take].mean(0)
        if len(take) == 0:
            out.append((e, b))
            continue
        labels[take] = len(nodes)
        out += [(e, len(nodes)), (len(nodes), b)]
        nodes = np.vstack([nodes, x])
        radii = np.append(radii, r)
    return labels, nodes, np.vstack([edges, np.array(out, np.int64).reshape(-1, 2)]) if out else edges, radii


def _folded_part(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, radii: np.ndarray, b: int,
                 x: np.ndarray, reach: float) -> np.ndarray:
    """Rows of the points of body node b that lie outside its cross-section on the side of
    x ((3,) mm, a stump's far rim, `_far_rim`): farther than b's radius from b, and nearer
    to x than to b; none when x lies within `reach` × b's radius of b, in b's own junction,
    or when they are fewer than `MIN_POINTS`.
    Beyond it, they are a part of the shape that the collapse put into b though it is no
    part of b's junction: the rest of a limb cut by a hole, still resting on the body.

    Hand on hip with 10 % missing, seeds 158 and 166 (dev): a hole took the left forearm
    between the elbow and the wrist; the wrist and hand, resting on the hip, were in the
    pelvis node (radius 15.3 and 16.8 mm). The upper arm's stump pointed across the hole,
    its far rim in the hole itself (no point within the stump's radius of it), so the stump
    was joined straight to the pelvis and the hip stayed fused into it (two branch nodes,
    the junctions 6.47 and 6.58 % of the height from the truth). The pelvis node's points
    beyond its radius on the stump's side are 151 and 178 of them, centred 0.9 and 11.4 mm
    from the wrist joint: through a node there, the hand's axis is the hand's and meets the
    left leg's at the hip (three branch nodes; the junctions 2.38 and 1.79 %). Their far
    rims lie 4.17 and 3.69 radii from the pelvis node. With no bound on that, the rule
    also took the hip's own points from the pelvis node where a stump faces the hip across
    the hand's place (seed 8, far rim 1.47 radii from the node, 511 points, the junction
    1.81 -> 2.35 % of the height), and the shoulders' from the chest node (seeds 7 and 9,
    2.25 and 2.23 radii); `reach` (`SimplificationParams.junction_reach`, 3) keeps those.
    Fewer than `MIN_POINTS` points are no part of the shape (seed 136: a single point 3.6
    radii from the pelvis node became the new node, on the surface: node error p95 0.33 ->
    0.59 % of the height).

    Returns
    -------
    rows : (m,) int64, indices into `points`, possibly empty
    """
    if np.linalg.norm(x - nodes[b]) <= reach * radii[b]:
        return np.zeros(0, np.int64)
    own = np.nonzero(labels == b)[0]
    from_b = np.linalg.norm(points[own] - nodes[b], axis=1)
    folded = own[(from_b > radii[b]) & (np.linalg.norm(points[own] - x, axis=1) < from_b)]
    return folded if len(folded) >= MIN_POINTS else np.zeros(0, np.int64)


def _drop_stubs(nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray, labels: np.ndarray,
                cres: ContractionResult) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, ContractionResult]:
    """A piece's skeleton (as `_component` returns it) without the leaves that lie inside a
    branch node's cross-section: a leaf nearer to its neighbour, of valence 3 or more, than
    that neighbour's radius is no limb but a bump of its surface, and its points go to the
    neighbour. The joins take only pieces whose skeleton is a path (`_is_path`), and such a
    stub made the piece a Y (the crouch with 10 % missing, seed 63: the left shin and foot
    cut off below the knee, 1220 points, a leaf at the heel 3.2 mm from the ankle's node
    of radius 6.3 mm; left out, the left foot's end lost, 14.6 % of the height off)."""
    if len(edges) == 0:
        return nodes, edges, radii, labels, cres
    labels = labels.copy()
    adj = adjacency_sets(len(nodes), edges)
    for v in range(len(nodes)):
        if len(adj[v]) == 1:
            u = next(iter(adj[v]))
            if len(adj[u]) > 2 and np.linalg.norm(nodes[v] - nodes[u]) < radii[u]:
                labels[labels == v] = u
                adj[u].discard(v)
                adj[v] = set()
    if len(np.unique(labels)) == len(nodes):
        return nodes, edges, radii, labels, cres
    kept = np.unique(labels)
    labels, edges, _ = _compact(labels, edges)
    return nodes[kept], edges, radii[kept], labels, cres


def _fragment(points: np.ndarray, normals: np.ndarray,
              anchor_weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, ContractionResult]:
    """A one-node skeleton of a fragment too small to contract (the same tuple as
    `_component`): the point nearest its points' normal lines, pulled to their centroid
    where the normals leave a direction free (`refine_embedding`), with the points' mean
    distance to it as the radius. On the round tip of a limb the normal lines meet at the
    centre of the tip, as `refine_ends` places an end; on a piece of a tube they meet on
    its axis, at the centroid along it. Only `attach_piece` joins one (a one-node skeleton
    has no end for `join_limb`'s test). Measured: the dog with 10 % missing, seed 3, holes
    took its tail from 32 to 44 mm along its 60 mm and its last 8 mm (the nearest point
    left 10 mm = 5.6 % of the height from the tail's end); the 22 points between were left
    out and the tail ended at the hole's near side, 17.9 % of the height from its true end;
    joined, 7.3 % (at their centroid: 7.0 %, but the centroid of a round tip's shell lies
    beyond the tip's centre: 24 mm at the Y's 30 mm arm in the tests, 2.7 mm at the
    normals' meeting point). No other bench cloud over seeds 1-6 has such a fragment
    beyond an end (crouch/missing seed 4's 43 toe points lie behind an end at the heel)."""
    labels = np.zeros(len(points), np.int64)
    node = refine_embedding(points, normals, labels, points.mean(0)[None], anchor_weight)
    radius = float(np.linalg.norm(points - node[0], axis=1).mean())
    cres = ContractionResult(positions=np.repeat(node, len(points), 0), iterations=0, stop_reason="fragment")
    return node, np.zeros((0, 2), np.int64), np.array([radius]), labels, cres


def _end_gaps(adj: list[set[int]], radii: np.ndarray, labels: np.ndarray, points: np.ndarray,
              tree: cKDTree, nodes: np.ndarray | None = None
              ) -> Iterator[tuple[int, float, np.ndarray, np.ndarray, np.ndarray]]:
    """Per end node e of a skeleton (`adj`, `radii`; `labels` the node of each of its
    `points`): r, the larger radius of e and its neighbour nb, the rows of `points` of e and
    nb (with `nodes` (N, 3) mm given, of the nodes of e's tip, `_tip_nodes`), and the
    distance from each of them to the nearest point of the other part (`tree`) with that
    point's index. Ends without points or radius are skipped."""
    for e in [v for v in range(len(adj)) if len(adj[v]) == 1]:
        nb = next(iter(adj[e]))
        r = float(max(radii[e], radii[nb]))
        tip = [e, nb] if nodes is None else [nb, *_tip_nodes(nodes, adj, e, r)]
        own = np.nonzero(np.isin(labels, tip))[0]
        if len(own) == 0 or not r > 0:
            continue
        gaps, near = tree.query(points[own])
        yield e, r, own, gaps, near


def _tip_nodes(nodes: np.ndarray, adj: list[set[int]], e: int, reach: float) -> list[int]:
    """The nodes of end e's tip: e and the nodes of its branch back to the first one at
    least `reach` mm from e along it (`attach_piece`: the end's radius r), but for the
    branch's last node, of valence ≠ 2: a junction is no part of the limb's tip (with it,
    the head's tip, r = 16 mm over a 5 mm first edge, took in the chest's node and its
    points at the shoulder: hand on hip with 10 % missing, seed 120, a 58-point piece of the
    right upper arm was taken for the head's tip). Where the
    branch's first edge is shorter than r, e and its neighbour are a part of the tip only:
    a piece with no axis joined to the end (`attach_piece`), the limb's lost tip, adds an
    edge shorter than its radius, and the end's points are then that piece's alone (the
    crouch with 10 % missing, seed 75: the right ankle, 125 points 0.7 mm long, joined to
    the shin's end; the right toes, 75 points, lay 25.9 mm from it but 18.6 mm from the
    shin's end beside it and 25.0 mm from the left foot's end, whose continuation they
    were taken for: the left foot's end lost, 14.5 % of the height)."""
    path = walk_branch(adj, e, next(iter(adj[e])))
    along = np.cumsum(np.linalg.norm(np.diff(nodes[path], axis=0), axis=1))
    return path[:min(2 + int(np.searchsorted(along, reach)), len(path) - 1)]


def _stump(nodes: np.ndarray, adj: list[set[int]], radii: np.ndarray, v: int,
           tip: np.ndarray) -> tuple[float, int]:
    """Length (mm) of the branch of the end that node v is or is next to, and that end, when
    `tip` (mm) lies beyond that end on its axis (from the node ≈ 2 r back, as `attach_piece`
    reads it); (0, −1) otherwise."""
    for e in [v, *sorted(adj[v])]:
        if len(adj[e]) == 1:
            axis, length = _end_axis(nodes, adj, radii, e)
            return (length, e) if (tip - nodes[e]) @ axis > 0 else (0.0, -1)
    return 0.0, -1


def _tip_end(nodes: np.ndarray, adj: list[set[int]], radii: np.ndarray, b0: int, tip: np.ndarray) -> int:
    """The end whose tip node b0 is part of, when `tip` (3,) mm, a piece's end node, lies
    beyond that end on its axis; else b0. A node is part of an end's tip when it lies on
    the end's branch no farther back than the node the axis is read from (`_end_axis`:
    the first node ≈ 2 r back), and is not the branch's junction (`_tip_nodes` over 2 r).
    `join_limb` joins a piece whose points face a limb's tip
    there, to that end: joined at b0 beside it, the end stays a spur (hand on hip with
    10 % missing, seed 100: the left foot, 314 points, cut off below the ankle, faced the
    shin's points 15.6 mm away, nearest at a shin node 11.5 mm = 2.1 of its radii above
    the shin's end, past `_snap`'s two; joined there, 5 ends and a fourth branch node; the
    crouch with 10 % missing, seed 103, the right toes the same way at the ankle: 6 ends
    and a branch node at the ankle -> 5 and none there, its chest still lost into the
    pelvis). With `_tip_nodes` and `SIDE_COS`, over the holes clouds of the bench's seeds
    70-129 (420) and hand on hip's 1-225 (225; its s70-99 are the bench's): topology
    401 -> 402 and 210 -> 211, structure 395 -> 397 and 207 -> 209, ends within 2 %
    313 -> 315 and 183 -> 184; 4 clouds change (crouch s75, s103, hand on hip s95, s100),
    no figure of any other; on seeds 1-3 in all conditions (63) none changes."""
    for e in [v for v in range(len(adj)) if len(adj[v]) == 1]:
        nb = next(iter(adj[e]))
        span = _tip_nodes(nodes, adj, e, 2 * float(max(radii[e], radii[nb])))
        if b0 in span and (tip - nodes[e]) @ _end_axis(nodes, adj, radii, e)[0] > 0:
            return e
    return b0


def _first_reading(nodes: np.ndarray, adj: list[set[int]], deg: np.ndarray, radii: np.ndarray,
                   readings: list[tuple[float, int, float]], length: float, tip: np.ndarray) -> int:
    """The body node where `join_limb`'s in-line case joins a piece whose end node is at
    `tip` (mm), from the first of its `readings` (cosine to the axis, body node, gap mm)
    within `ATTACH_CONE`, nearer than the piece is long (`length`, mm) or than the stump it
    continues (`_stump`), and taking no end (`_takes_end`); −1 when none does. Taken
    because it continues a stump (the gap at least the piece's length), the piece joins
    that stump's end, as `attach_piece` joins the continuation of an end: joined at the
    node beside it, the end stays a spur (wave with 10 % missing, seed 46: the left toes,
    187 points, read at a shin node 14 mm above the ankle's end across 23.5 mm: 6 ends
    and 3 branch nodes)."""
    for c, b, g in readings:
        stump, end = _stump(nodes, adj, radii, b, tip)
        if c >= np.cos(ATTACH_CONE) and g < max(length, stump) and not _takes_end(nodes, adj, deg, radii, b, tip):
            return b if g < length else end
    return -1


def _length(nodes: np.ndarray, edges: np.ndarray) -> float:
    """Total length (mm) of the edges (E, 2) between `nodes` (N, 3) mm."""
    return float(np.linalg.norm(np.diff(nodes[edges], axis=1), axis=2).sum())


def _is_path(count: int, edges: np.ndarray) -> bool:
    """Whether a graph of `count` nodes is one simple path (a single node counts)."""
    deg = np.bincount(edges.ravel(), minlength=count) if len(edges) else np.zeros(count, int)
    g = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(count, count))
    return connected_components(g, directed=False)[0] == 1 and deg.max() <= 2 and len(edges) == count - 1


def _end_axis(nodes: np.ndarray, adj: list[set[int]], radii: np.ndarray, end: int) -> tuple[np.ndarray, float]:
    """The axis of an end node's branch (3,) mm: from the first node at least 2 r back along
    it (r the larger radius of the end and its neighbour; or from the branch's last node, of
    valence ≠ 2, when the branch is shorter) to the end; and the branch's length to that
    last node, mm."""
    path = walk_branch(adj, end, next(iter(adj[end])))
    reach = 2 * float(max(radii[end], radii[path[1]]))
    along = np.cumsum(np.linalg.norm(np.diff(nodes[path], axis=0), axis=1))
    far = np.nonzero(along >= reach)[0]
    back = path[1 + int(far[0])] if len(far) else path[-1]
    return nodes[end] - nodes[back], float(along[-1])


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine of the angle between the vectors `a` and `b` (3,)."""
    return float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12)


def _prune(P: np.ndarray, normals: np.ndarray, C: np.ndarray, labels: np.ndarray, edges: np.ndarray,
           count: int, sparams: SimplificationParams) -> tuple[np.ndarray, np.ndarray, int]:
    """Remove spurious short branches (`prune_short_branches`) and renumber. Pruning sees the
    nodes where the contraction put them (means of the contracted positions `C`); the
    radii, and the cycles that `zip_spurious_cycles` may close, come from the refined
    embedding (the zip's own view), which is computed again after pruning. A ring's score
    moves with the radii that pruning leaves (the sitting cat2 of TOSCA: 2.76 before,
    2.38 after pruning, 2.58 with a leg kept, across `cycle_factor` 2.5), so the rings
    taken are those below `RING_MARGIN` × `cycle_factor`."""
    anchors = node_means(C, labels, count)
    refined = refine_embedding(P, normals, labels, anchors, sparams.anchor_weight)
    radii = _radii(P, labels, refined, edges, count)
    rings = narrow_cycle_nodes(refined, edges, radii, RING_MARGIN * sparams.cycle_factor)
    labels, edges = prune_short_branches(anchors, edges, radii, labels, sparams.prune_factor,
                                         sparams.support_fraction, sparams.keep_factor,
                                         sparams.keep_share, rings, P)
    return _compact(labels, edges)


def centre_branch_nodes(points: np.ndarray, normals: np.ndarray, labels: np.ndarray, nodes: np.ndarray,
                        edges: np.ndarray, anchor_weight: float, passes: int = BRANCH_PASSES) -> np.ndarray:
    """Nodes inside a branch (valence 2) moved to the point nearest their points' normal lines.

    `refine_embedding` pulls each node to its anchor, the mean of its contracted positions,
    for the directions the normals leave free; across a tube, where the normals do fix the
    centre, the pull still moves the node by μ/(½ + μ) ≈ 9 % (μ = `anchor_weight` = 0.05) of
    the anchor's offset. The contraction's last iterations can carry whole parts away while
    their cross-sections are already thin: on the crouched humanoid (clean, 20k points),
    iterations 4–6 draw the torso's contracted points 22 mm forward, out of the body (61 % of
    all contracted points end outside it), and the spine nodes sat 3.2–3.6 mm in front of the
    spine, whose cross-sections are centred on it (< 0.01 mm, measured on 300k points).
    Each of `passes` further passes of `refine_embedding` takes the previous result as the
    anchor (a proximal-point iteration towards the point nearest the normal lines): it divides
    the pull across a tube by ≈ 11 and keeps the anchor where the normals leave a direction
    free. Junction nodes and ends are left where they are: their points' normal lines do not
    meet at one point, and the junction and end rules place them. Bench, 21 cases at 20k
    points: node error mean 0.267 → 0.177 % (every case better), p95 0.829 → 0.688 %
    (crouch clean 0.49 / 1.56 → 0.22 / 1.13 %, quadruped clean 0.56 / 1.99 → 0.35 / 1.94 %,
    noise 0.77 / 2.19 → 0.44 / 2.07 %; worst change tpose/missing p95 0.62 → 0.65 %),
    junction and end errors unchanged (±0.02 %); 2 and 9 passes measured the same to 0.01 %.
    Applied to junction nodes too, the junction figures moved both ways (crouch clean 2.86 →
    1.21 %, quadruped noise 0.98 → 2.74 %).

    Parameters
    ----------
    points : (n, 3) mm ; normals : (n, 3) unit ; labels : (n,) node of each point
    nodes : (N, 3) mm ; edges : (E, 2)
    anchor_weight : float, μ of `refine_embedding`
    passes : int

    Returns
    -------
    nodes : (N, 3) mm, valence-2 nodes moved
    """
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    inner = deg == 2
    out = nodes.copy()
    for _ in range(passes):
        out = refine_embedding(points, normals, labels, out, anchor_weight)
    return np.where(inner[:, None], out, nodes)


def _compact(labels: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Drop nodes left without points and renumber."""
    used = np.unique(labels)
    remap = np.full(max(int(labels.max()), int(edges.max()) if len(edges) else 0) + 1, -1, np.int64)
    remap[used] = np.arange(len(used))
    edges = remap[edges].reshape(-1, 2)
    return remap[labels], edges[(edges >= 0).all(1)], len(used)


def _radii(P: np.ndarray, labels: np.ndarray, nodes: np.ndarray, edges: np.ndarray, count: int) -> np.ndarray:
    """Mean distance of each node's points to the skeleton edges at that node, mm."""
    d = point_to_skeleton_distances(P, labels, nodes, edges)
    return np.bincount(labels, d, count) / np.maximum(np.bincount(labels, minlength=count), 1)


def _choose_root(nodes: np.ndarray, edges: np.ndarray, pts: np.ndarray) -> int:
    if len(nodes) == 0:
        return 0
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    cand = np.nonzero(deg > 2)[0]
    if len(cand) == 0:
        cand = np.arange(len(nodes))
    d = np.linalg.norm(nodes[cand] - pts.mean(0), axis=1)
    return int(cand[np.argmin(d)])
