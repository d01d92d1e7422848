"""From contracted points to a curve skeleton: simplification of the global triangulation D.

Paper section 4.1: once the cloud is contracted, the skeleton is built by simplifying the
global triangulation D (the union of local one-ring Delaunay edges) with a modified QEM
edge collapse (Au et al. 2008, section 5), rather than by grouping contracted points by
Euclidean distance as Cao et al. (2010) do, so that branches which lie close together but
are not connected on the surface stay apart. The steps:

1. `cluster_contracted` — contracted points coincide in large numbers, so they are first
   merged per grid cell of the contracted space, and within a cell only along edges of D
   (a cell never joins points that D does not connect inside it). This is the part of the
   collapse whose cost is ~0 (edges of near-zero length) done in bulk, so that the
   sequential collapse runs on a few thousand nodes instead of n.
2. `collapse_to_skeleton` — Au et al.'s collapse on the clustered graph: the cost of
   collapsing i into j is  w_a F_a + w_b F_b  with the shape cost F_a = p_jᵀ (Q_i + Q_j) p_j
   (Q_i the sum of the line quadrics KᵀK of the edges at i) and the sampling cost
   F_b = ‖p_i − p_j‖ Σ_k ‖p_i − p_k‖; only edges that belong to a triangle (three mutually
   connected nodes) may collapse, and collapsing stops when no triangle remains.
3. `refine_embedding` — each node moves to the point closest (least squares) to the normal
   lines of the input points it stands for, weakly held at their contracted mean. The normals of a
   tube meet on its axis and those of an end cap at its centre, so this centres a node even
   when part of the cross-section is missing, where a plain centroid is pulled towards the
   sampled side. (Au et al. shift nodes towards the centre of their local cross-section;
   this is our way of finding that centre on a cloud.) Two more corrections follow at the
   places where the cross-sections are not tubes (`skeleton.junctions`, `skeleton.ends`):
   `refine_junctions` puts each branch node
   where the axes of its branches meet, then `centre_junctions` at the centre of the
   largest ball inscribed in the junction (found along the skeleton near it) where that is
   clearly deeper, and `refine_ends` puts each end node at the centre of its tip's cap,
   where the normal lines of the cap's points meet. Last, `extract.centre_branch_nodes`
   gives the nodes inside branches (valence 2) further embedding passes, each anchored at
   the last result rather than at the contracted mean (the contraction's last iterations
   can carry a whole torso off its axis).
4. Clean-up rules, all scale free (lengths compared with the local radius):
   `prune_short_branches` removes a leaf branch (leaf to the first node of valence ≠ 2)
   shorter than `prune_factor` × the local radius at its junction (`keep_factor` × it
   when the branch holds `keep_share` of the points but less than the median of the
   other leaf branches:
   a head that a hole or the noise shortened; its length plus its end's radius against
   `prune_factor` × it when its points stick out beyond the junction's), or holding fewer
   than `support_fraction` × the median points of the leaf branches, and gives its points
   to the junction; then a round part holding `keep_share` of the points that lies in a
   node beyond all its branches (a head the collapse folded into the chest junction) gets
   a leaf of its own. Lengths are measured between the nodes' contracted positions (a strip
   of surface that the collapse left hanging sits on the axis there, but on the surface
   once refined); the local radius is the largest radius among the junction and its other
   neighbours. `zip_spurious_cycles` closes up a
   cycle whose own radius is below `cycle_factor` × the radius of the body around it (the
   ring that a hole in the sampling contracts to) by merging its two sides into the path
   down its middle. `merge_close_branch_nodes` merges branch nodes closer than
   `merge_factor` × their radius along the skeleton (one junction split in two), and
   `split_junctions` does the converse where the collapse fused two junctions: a node of
   valence ≥ 4 two of whose branches' axes meet each other beside it, in a part of the
   shape thinner than the node and away from its other branches' axes (a hand resting on
   the hip, run into the pelvis), gives those two branches to a new node there. It runs
   before `refine_junctions`.

References
----------
Au et al., "Skeleton extraction by mesh contraction", SIGGRAPH 2008, sections 5–6.
Garland, M., Heckbert, P. "Surface simplification using quadric error metrics", 1997.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class SimplificationParams:
    """Parameters of the skeleton-building steps.

    Attributes
    ----------
    cell_factor : float
        Grid cell of step 1, in units of the median distance the points moved during
        contraction (≈ the local radius of the shape).
    min_cell_spacings : float
        Lower bound of that cell, in mean nearest-neighbour spacings of the input.
    w_shape, w_sampling : float
        Au et al.'s weights w_a, w_b of the collapse cost (1.0 and 0.1 in their paper).
    anchor_weight : float
        Pull of a node to its contracted position in step 3, relative to its normal lines.
    prune_factor : float
        A leaf branch shorter than this × the junction's radius is removed (step 4).
    support_fraction : float
        A leaf branch holding fewer than this × the median points of the leaf branches is
        removed (step 4).
    keep_factor, keep_share : float
        A leaf branch holding at least `keep_share` of the component's points (and fewer than
        the median of the other leaf branches) is removed only when shorter than
        `keep_factor` × the junction's radius, if its junction is on no cycle that `zip_spurious_cycles` may
        close (step 4, `prune_short_branches`).
    merge_factor : float
        Branch nodes closer than this × their larger radius along the skeleton are merged.
        On the bench's figures the two halves of a split chest or hip junction lie 1.0–2.4
        radii apart, distinct junctions (pelvis and chest of a crouching humanoid) 3.5 or
        more.
    cycle_factor : float
        A cycle whose radius is below this × the mean radius of its nodes is zipped closed.
    junction_reach : float
        A branch node is centred in its junction within this × its radius (step 3).
    junction_tolerance : float
        ... unless its depth is within this fraction of the deepest point's (step 3).
    keep_open_rings : bool
        For shapes with handles (genus > 0): `collapse_to_skeleton` collapses only the
        one-ring faces of D, and `zip_spurious_cycles` keeps a cycle that goes round empty
        space (`ring_is_open`) however narrow. Off by default: holes in the sampling and
        touching parts make such rings too (docstrings of those two functions).
    attach_factor : float
        A small piece of the cloud cut off by a hole is joined to an end of the main
        skeleton whose points come within this × the end's radius of it
        (`skeleton.extract.attach_piece`). On the bench's figures with 10 % missing, the
        toes and the shin cut off lie 2.2–2.9 radii from their foot's end, a toe 3.9 radii
        from the other foot's (where only the nearest end is chosen anyway).
    """

    cell_factor: float = 0.4
    min_cell_spacings: float = 2.0
    w_shape: float = 1.0
    w_sampling: float = 0.1
    anchor_weight: float = 0.05
    prune_factor: float = 2.0
    support_fraction: float = 0.1
    keep_factor: float = 1.4
    keep_share: float = 0.03
    merge_factor: float = 2.5
    cycle_factor: float = 2.5
    junction_reach: float = 3.0
    junction_tolerance: float = 0.05
    keep_open_rings: bool = False
    attach_factor: float = 3.5


#: Cycles scoring below this × `cycle_factor` before pruning may be zipped after it
#: (`prune_short_branches`' rings): the radii that pruning leaves move a score by ~10 %.
RING_MARGIN = 1.25

#: A part hidden in a node is round when the smallest principal spread (standard deviation)
#: of its points is at least this × the largest (`_hidden_leaves`): a hemispherical shell
#: gives 0.5, the hidden heads measured 0.61-0.76, a dog's ear 0.16.
ROUND_SPREAD = 0.5

#: A node hides a part only when its branches leave it on one side: the mean of their unit
#: directions is at least this long (two branches at most 106 degrees apart;
#: `_hidden_leaves`).
ONE_SIDE = 0.6

#: Half-width of the segments from a cycle's centre to its nodes that look for the shape's
#: wall (`ring_is_open`), in mean nearest-neighbour distances.
RING_BAND = 3.0


# --------------------------------------------------------------------------------------
# 1. clustering of coincident contracted points
# --------------------------------------------------------------------------------------
def cluster_contracted(contracted: np.ndarray, edges: np.ndarray, cell: float) -> np.ndarray:
    """Label contracted points by (grid cell, D-connected piece inside the cell).

    Parameters
    ----------
    contracted : (n, 3) float64, mm
    edges : (E, 2) int64, edges of D
    cell : float, mm, grid cell side

    Returns
    -------
    labels : (n,) int64 in 0..m-1
    """
    n = len(contracted)
    ijk = np.floor((contracted - contracted.min(0)) / cell).astype(np.int64)
    _, cell_id = np.unique(ijk, axis=0, return_inverse=True)
    cell_id = cell_id.ravel()
    same = cell_id[edges[:, 0]] == cell_id[edges[:, 1]]
    e = edges[same]
    g = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    return labels.astype(np.int64)


# --------------------------------------------------------------------------------------
# 2. QEM collapse (Au et al. 2008, section 5)
# --------------------------------------------------------------------------------------
def _edge_quadric(pi: np.ndarray, pj: np.ndarray) -> np.ndarray:
    """4×4 quadric KᵀK of the line through pi, pj: pᵀKᵀKp = squared distance of p to it."""
    a = pj - pi
    length = np.linalg.norm(a)
    if length == 0:
        return np.zeros((4, 4))
    a = a / length
    b = np.cross(a, pi)
    K = np.array([[0.0, -a[2], a[1], -b[0]],
                  [a[2], 0.0, -a[0], -b[1]],
                  [-a[1], a[0], 0.0, -b[2]]])
    return K.T @ K


def collapse_to_skeleton(positions: np.ndarray, edges: np.ndarray,
                         params: SimplificationParams = SimplificationParams(),
                         faces: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Collapse edges of a graph until it has no triangle left.

    Without `faces`, every three mutually connected nodes are a triangle, so a ring round
    a hole in the shape that has been shortened to three nodes collapses like a face: the
    plate with nine holes of Cao et al. (9HandleTorus, 9392 points) comes out of the
    collapse with 5 cycles. With `faces` (the one-ring triangles of D over the nodes), the
    triangles are those faces, as in Au et al.'s surgery on a mesh: an edge may collapse
    while a face holds it, a face is gone once two of its corners merge, and collapsing
    stops when no face is left; the plate keeps 8 of its 9 rings. Rings round holes in the
    sampling are then kept too (9 on the quadruped with 10 % missing, where zipping them
    loses its chest junction), so faces are for shapes known to have handles
    (`SimplificationParams.keep_open_rings`).

    Parameters
    ----------
    positions : (m, 3) float64, mm, node positions (clustered contracted points)
    edges : (E, 2) int64, undirected
    faces : (F, 3) int64, optional, triangles over the nodes, each edge of which is in
        `edges` (rows with a repeated node are ignored)

    Returns
    -------
    owner : (m,) int64
        For every input node, the surviving node it was collapsed into.
    kept_edges : (F, 2) int64
        Edges between surviving nodes (indices into the input nodes).
    kept : (S,) int64
        The surviving nodes, ascending.
    """
    m = len(positions)
    P = positions
    nbrs: list[set[int]] = [set() for _ in range(m)]
    for a, b in edges.tolist():
        if a != b:
            nbrs[a].add(b)
            nbrs[b].add(a)
    Q = np.zeros((m, 4, 4))
    for a, b in edges.tolist():
        if a != b:
            q = _edge_quadric(P[a], P[b])
            Q[a] += q
            Q[b] += q
    homog = np.column_stack([P, np.ones(m)])
    alive = np.ones(m, bool)
    owner = np.arange(m)
    version = np.zeros(m, np.int64)
    spread = np.zeros(m)           # Σ_k ‖p_i − p_k‖ over the current neighbours k of i
    wa, wb = params.w_shape, params.w_sampling
    heap: list[tuple[float, int, int, int, int]] = []

    on: list[set[int]] | None = None           # live faces at each node
    if faces is not None:
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        corners = np.unique(np.sort(f, 1), axis=0).tolist()
        on = [set() for _ in range(m)]
        for fid, tri in enumerate(corners):
            for v in tri:
                on[v].add(fid)

    def in_triangle(i: int, j: int) -> bool:
        a, b = (on[i], on[j]) if on is not None else (nbrs[i], nbrs[j])
        small, large = (a, b) if len(a) < len(b) else (b, a)
        return any(x in large for x in small)

    def move_faces(i: int, j: int) -> None:
        """The faces at i get their corner at j; those that had j as well are gone."""
        for fid in on[i]:
            tri = corners[fid]
            if j in tri:
                for v in tri:
                    if v != i:
                        on[v].discard(fid)
            else:
                tri[tri.index(i)] = j
                on[j].add(fid)
        on[i] = set()

    def refresh_spread(nodes: list[int]) -> None:
        src = [t for t in nodes for _ in nbrs[t]]
        if not src:
            return
        dst = [k for t in nodes for k in nbrs[t]]
        d = np.linalg.norm(P[src] - P[dst], axis=1)
        spread[nodes] = 0.0
        np.add.at(spread, src, d)

    def push(pairs: list[tuple[int, int]]) -> None:
        """Queue the collapses i → j of `pairs` with their current cost."""
        if not pairs:
            return
        ij = np.asarray(pairs, np.int64)
        i, j = ij[:, 0], ij[:, 1]
        hj = homog[j]
        fa = np.einsum("ni,nij,nj->n", hj, Q[i] + Q[j], hj)
        fb = np.linalg.norm(P[i] - P[j], axis=1) * spread[i]
        for (a, b), c in zip(pairs, (wa * fa + wb * fb).tolist()):
            heapq.heappush(heap, (c, a, b, int(version[a]), int(version[b])))

    refresh_spread(list(range(m)))
    push([(a, b) for a in range(m) for b in nbrs[a] if in_triangle(a, b)])
    while heap:
        _, i, j, vi, vj = heapq.heappop(heap)
        if vi != version[i] or vj != version[j] or not (alive[i] and alive[j]) or j not in nbrs[i]:
            continue
        if not in_triangle(i, j):
            continue
        alive[i] = False
        owner[i] = j
        if on is not None:
            move_faces(i, j)
        for k in nbrs[i]:
            nbrs[k].discard(i)
            if k != j:
                nbrs[k].add(j)
                nbrs[j].add(k)
        nbrs[i] = set()
        Q[j] += Q[i]
        # j's quadric and neighbours changed, and so did the neighbour sets (hence spreads
        # and triangles) of all of j's neighbours: re-queue every edge at those nodes.
        touched = [j, *nbrs[j]]
        version[touched] += 1
        refresh_spread(touched)
        tset = set(touched)
        pairs = []
        for t in touched:
            for k in nbrs[t]:
                if in_triangle(t, k):
                    pairs.append((t, k))
                    if k not in tset:
                        pairs.append((k, t))
        push(pairs)
    # resolve chains of owners
    for i in range(m):
        r = i
        while owner[r] != r:
            r = owner[r]
        owner[i] = r
    kept = np.nonzero(alive)[0]
    kept_edges = np.array(sorted({(min(a, b), max(a, b)) for a in kept.tolist() for b in nbrs[a]}),
                          np.int64).reshape(-1, 2)
    return owner, kept_edges, kept


# --------------------------------------------------------------------------------------
# 3. embedding refinement and radii
# --------------------------------------------------------------------------------------
def refine_embedding(points: np.ndarray, normals: np.ndarray, labels: np.ndarray, anchors: np.ndarray,
                     anchor_weight: float) -> np.ndarray:
    """Centre of the input points of each node (see module docstring, step 3).

    Minimises Σ_p ‖(I − n_p n_pᵀ)(x − p)‖² + μ N ‖x − a‖² over the N points p of a node,
    i.e. the squared distances of x to the points' normal lines, plus a weak pull to the
    node's anchor a (the mean of its contracted positions) for the directions the normals
    leave free (a flat patch, or a narrow strip of a tube whose normals are nearly parallel).

    Parameters
    ----------
    points : (n, 3) float64, mm, input points
    normals : (n, 3) float64, unit (sign irrelevant)
    labels : (n,) int64, node of each point in 0..N-1 (every node has ≥ 1 point)
    anchors : (N, 3) float64, mm
    anchor_weight : float, μ

    Returns
    -------
    centres : (N, 3) float64, mm
    """
    count = len(anchors)
    sizes = np.bincount(labels, minlength=count).astype(np.float64)
    proj = np.eye(3)[None] - normals[:, :, None] * normals[:, None, :]        # (n, 3, 3)
    A = np.zeros((count, 3, 3))
    np.add.at(A, labels, proj)
    b = np.zeros((count, 3))
    np.add.at(b, labels, np.einsum("nij,nj->ni", proj, points))
    reg = anchor_weight * sizes
    A += reg[:, None, None] * np.eye(3)[None]
    b += reg[:, None] * anchors
    return np.linalg.solve(A, b[..., None])[..., 0]


def node_means(values: np.ndarray, labels: np.ndarray, count: int) -> np.ndarray:
    """Mean of `values` (n, 3) over the points of each node, (count, 3)."""
    sizes = np.maximum(np.bincount(labels, minlength=count), 1).astype(np.float64)
    return np.stack([np.bincount(labels, values[:, c], count) for c in range(3)], 1) / sizes[:, None]


def point_to_skeleton_distances(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray,
                                edges: np.ndarray) -> np.ndarray:
    """Distance of every input point to the skeleton edges at its node (or to the node).

    Returns
    -------
    (n,) float64, mm
    """
    dist = np.linalg.norm(points - nodes[labels], axis=1)
    if len(edges) == 0:
        return dist
    # (point, incident edge) pairs: the points of each node against each of its edges
    e2 = np.concatenate([edges, edges[:, ::-1]])                 # directed (node, other)
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(len(nodes) + 1))
    per_node = np.diff(starts)
    reps = per_node[e2[:, 0]]
    pair_edge = np.repeat(np.arange(len(e2)), reps)
    offs = np.arange(len(pair_edge)) - np.repeat(np.cumsum(reps) - reps, reps)
    pair_pt = order[starts[e2[pair_edge, 0]] + offs]
    a = nodes[e2[pair_edge, 0]]
    ab = nodes[e2[pair_edge, 1]] - a
    t = np.clip(((points[pair_pt] - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0.0, 1.0)
    d = np.linalg.norm(points[pair_pt] - (a + t[:, None] * ab), axis=1)
    np.minimum.at(dist, pair_pt, d)
    return dist


# --------------------------------------------------------------------------------------
# 4. pruning of spurious branches, merging of split junctions
# --------------------------------------------------------------------------------------
def adjacency_sets(count: int, edges: np.ndarray) -> list[set[int]]:
    adj: list[set[int]] = [set() for _ in range(count)]
    for a, b in edges.tolist():
        adj[a].add(b)
        adj[b].add(a)
    return adj


def adjacency_edges(adj: list[set[int]]) -> np.ndarray:
    """(E, 2) int64 edges of an adjacency (`adjacency_sets`), each once as (low, high),
    sorted."""
    return np.array(sorted({(min(a, b), max(a, b)) for a in range(len(adj)) for b in adj[a]}),
                    np.int64).reshape(-1, 2)


def cycle_count(count: int, edges: np.ndarray) -> int:
    """Independent cycles of the graph of `count` nodes and `edges` (E, 2): E − V + its
    connected components (isolated nodes count)."""
    g = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(count, count))
    return int(len(edges) - count + connected_components(g, directed=False)[0])


def walk_branch(adj: list[set[int]], start: int, first: int) -> list[int]:
    """The branch that leaves node `start` by its neighbour `first`: the nodes from `start`
    through nodes of valence 2 to the first node of valence ≠ 2 (`start` first, that node
    last; back at `start` when the branch is a loop)."""
    path, prev, cur = [start, first], start, first
    while len(adj[cur]) == 2 and cur != start:
        prev, cur = cur, next(x for x in adj[cur] if x != prev)
        path.append(cur)
    return path


def path_length(x: np.ndarray) -> float:
    """Length of the polyline through the rows of `x` (k, 3), mm."""
    return float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum())


def _leaf_branches(adj: list[set[int]], alive: np.ndarray) -> list[list[int]]:
    """Paths from every leaf to the first node of valence ≠ 2 (that node last)."""
    return [walk_branch(adj, leaf, next(iter(adj[leaf])))
            for leaf in np.nonzero(alive)[0].tolist() if len(adj[leaf]) == 1]


def prune_short_branches(nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray, labels: np.ndarray,
                         prune_factor: float, support_fraction: float = 0.1, keep_factor: float = 0.0,
                         keep_share: float = 0.0, rings: np.ndarray | None = None,
                         points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Remove leaf branches shorter than `prune_factor` × the radius at their junction, or
    holding fewer than `support_fraction` × the median number of points of the leaf branches
    (a strip of surface left hanging, not a limb; counted when there are ≥ 3 leaf branches).

    A leaf branch holding at least `keep_share` of all the points, but fewer than the
    median leaf branch, is a part of the shape, not a bump of its surface, and is removed
    only when shorter than `keep_factor` (instead of `prune_factor`) radii, unless its
    junction is on one of the `rings`. A head on its thin neck is such a leaf, but when
    the collapse draws the chest junction up towards it (a shoulder and upper arm taken
    into the junction through a hole; the noise) it can come out shorter than 2 radii.
    Measured on bench_skeleton's figures at 20k points: the heads lost that way were
    1.67–1.98 r long and held 4.4–9.4 % of the points, 0.33–0.89 of the median leaf (wave
    with 10 % missing, seeds 2, 4, 6; tpose with 10 % missing, seed 6; wave with noise,
    seed 4; hand on hip with noise, seed 6), the other leaves removed by length over seeds
    1–3 at most 2.3 % (noise spurs, rims of holes, stubs of arms cut off at the shoulder,
    whose arm `extract.join_limb` joins, 1.5–2.2 %) but for an upper arm cut at the elbow
    (crouch with holes, seed 3; 1.88 r, 4.3 %; kept now, the case unchanged). Topology
    over seeds 1–3 58 → 58 of 63 (wave with holes, seed 2, has its head back, 3 → 4 ends,
    end error 77 → 24 %: its forearm stays a piece that `join_limb` refuses), held-out
    seeds 4–6 53 → 58, no case worse. A leaf holding more than the median leaf yet this
    short is a whole limb whose contracted points bunched up: the right leg of the crouch
    at 0.5 mm noise, seed 3 (bench_joints: 1.90 r, 15 % of the points, 1.51 × the median,
    in 3 nodes); kept, its pelvis node lay 17 mm off and the union of bench_joints' poses
    found none of the hips and knees (found 1.0 → 0.44, 3 false joints), so it is judged by
    `prune_factor` as before. On the real shapes (bench_real_shapes) the short leaves
    holding many points are the ears of Cao's horse_v1987 (a 2000-point cloud: 3.3 and
    4.6 % but 1.12–1.20 r long, hence `keep_factor` 1.4), fingers (< 0.9 %), dog ears
    (1.2–1.7 %), the legs of TOSCA's lying dog7 (1.57–2.27 × the median) and a leaf at
    the seat of the sitting victoria21 (10.7 %, 1.97 r, 1.72 × the median); of the 31
    shapes only dog7 changes, 3 → 4 ends (tips reached 0.33 → 0.5; its match from dog0
    maps 0 of 3 tips instead of 1 of 2). A head that a hole also made
    into a narrow loop (up the neck and back: rest and tpose with holes, seed 1; 1.86 and
    1.56 r) hangs from a ring that `zip_spurious_cycles` closes, which turns the ring's tip
    into the head's end; the leaf kept as well makes a third junction, so a leaf whose
    junction is on a ring that may be zipped (`rings`) is judged by `prune_factor` alone.

    Such a part's end node lies at the centre of its tip (a ball, the head, contracts to its
    centre), so the part reaches about that node's radius beyond it: given the input
    `points`, a leaf holding `keep_share` (as above) is also kept when its end node lies
    farther than its own radius from the junction (its ball does not hold the junction),
    its length plus that radius is at least `prune_factor` radii, and its points reach
    farther out, along the line from the junction's node to its end node, than the
    junction's own points do (`_sticks_out`: a part leaving the body there, not a fold of
    the body around the junction). The waving humanoid with noise, seed 16: the raised arm
    drew the junction up to the neck, and the head came out as one node 1.27 r from it, of
    radius 1.06 r, holding 8.6 % of the points, its points 44 mm out along it against the
    junction's 12 (removed: 4 ends, end error 26.5 %). Not kept: a leaf of the pelvis (tpose
    with 10 % missing, seed 17; 1.09 r, radius 1.11 r, 4.6 %), whose junction's points
    reach farther its way (51 against 39 mm), and in a cut-off foot (a piece of 1387
    points, hand on hip with 10 % missing, seed 5) a leaf 4 mm from its junction with a
    larger radius (kept, the piece was no longer a limb to join: end error 1.2 -> 11.4 %).
    Bench 20k, all 441 dev cases (seeds 1-21): wave with noise, seeds 16 and 20, keep their
    heads (4 -> 5 ends, end error 26.5 / 26.7 -> 0.46 / 0.57 %; in seed 20 the last
    contraction iterations carried the head's points to the left shoulder, where it was a
    leaf 1.09 r long), walk with 10 % missing, seed 9, node p95 0.65 -> 0.59 %; nothing else
    changes. On the 31 shapes of bench_real_shapes no leaf comes this far. Since the
    contraction stops before the drag that shortened those necks (`ContractionParams.
    max_spread`, c088339), seed 16 keeps its head without this rule; seed 20 does not (4
    ends, the head end 26.7 % away).

    "The median leaf" is the median of the other leaf branches: with an odd count the
    median of all of them is one leaf's own count, and that leaf could never be below it.
    The walking humanoid with 10 % missing, seed 83 (two holes over the left shoulder,
    the left arm joined to the neck): its head, 1.98 r long, held 11.0 % of the points,
    2200, the median of the five leaves (1714, 2169, 2200, 2922, 3519; of the other four
    2545.5). Removed, the neck node was left a bend of the arm into the chest, the head
    came back as a hidden leaf there (`_hidden_leaves`), and the arm and the head hung
    from one node 56 mm above the chest node (e5 b3, chest 5.38 % of the height off).
    Kept, the neck node has its three branches 1.96 r from the chest node, and
    `merge_close_branch_nodes` makes them one junction (e5 b2, chest 1.81 %). With an
    even count a leaf's side of the median is the same either way.

    What a leaf holds is the points of its nodes and, when its points reach farther out
    than the junction's own (`_sticks_out`), the junction's points that lie beyond the
    junction towards the leaf's end node by more than the local radius (`_beyond`): not the
    junction's cross-section but a part on the leaf's side whose bulk the collapse gave to
    the junction. `collapse_to_skeleton` weighs every cluster of contracted points as one
    node whatever it holds: the T-posed humanoid with 0.3 % noise, seed 85, has its head's
    ball in three clusters (1692 points) collapsed into the 128-point cluster below it and
    on down the neck into the neck's junction (4230 points, 21 % of the cloud), and only the
    top cluster (171 points, 1.75 r) left as the head's leaf, fewer than `keep_share` and
    than `support_fraction` × the median leaf: removed, 4 ends, head end 55.9 % of the
    height off. 1280 of the junction's points lie more than its radius (15.9 mm) above it;
    with them the leaf holds 1451 and is kept: 5 ends, head end 0.73 %. Without the
    `_sticks_out` condition, spurs whose junction holds a thick body on their side were kept
    as well, an end too many each (walk with 10 % missing, seed 89: a 15-point leaf whose
    junction's points reach 49 mm its way against its own 29; the dog with 10 % missing,
    seed 89: 12 points, 64 against 32 mm). The count only makes a leaf a part of the shape
    (`keep_share`); the support rule still reads the leaf's own points: counted there too,
    a shoulder stub 2.03 r long whose arm a hole cut off (hand on hip with 10 % missing,
    seed 70: 203 points and 289 of its junction's, 2.7 % of the cloud) was kept as an end
    too many. Bench 20k, dev seeds 76-81 and 85-90 (252 cases): topology 60 -> 61 of 63 on
    85-87 (that tpose), no other case changes a target; hand on hip 1-90, all three
    conditions, no case changes topology.

    Shortest first, one at a time, until none is left; the removed nodes' points go to the
    junction. A component that is a single path is never shortened.

    Last, given the `points` and a `keep_share`, a part of the shape that no leaf stands
    for gets one (`_hidden_leaves`): the points of a node that lie beyond it away from all
    its branches, when they hold `keep_share` of the points and are round (a head, not an
    ear). The collapse can fold a head into the junction below it, so that it is no leaf at
    all (the crouch, whose head sits just above its chest), or leave it a leaf that the
    rules above remove and whose points go to the junction (see `_hidden_leaves`).

    Parameters
    ----------
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm ; labels : (n,) node of each point
    prune_factor, support_fraction, keep_factor, keep_share : float (`SimplificationParams`;
        a `keep_share` of 0 turns the `keep_factor` rule off)
    rings : (N,) bool, optional, nodes on the cycles that `zip_spurious_cycles` may close
        (`narrow_cycle_nodes` with `RING_MARGIN` × `cycle_factor`); none when omitted
    points : (n, 3) mm, optional, the input points of `labels`; without them the end
        radius rule and the hidden leaves are off

    Returns
    -------
    labels : (n,) int64, node of each point after pruning (indices into the N nodes, and
        N, N + 1, ... for the leaves `_hidden_leaves` adds)
    edges : (E', 2) int64, remaining edges
    """
    n_nodes = len(nodes)
    adj = adjacency_sets(n_nodes, edges)
    alive = np.ones(n_nodes, bool)
    owner = np.arange(n_nodes)
    mass = np.bincount(labels, minlength=n_nodes).astype(np.float64)
    while True:
        best = None
        node_of = resolve_owners(owner)[labels] if points is not None else None
        branches = _leaf_branches(adj, alive)
        support = [float(mass[path[:-1]].sum()) for path in branches]
        typical = float(np.median(support)) if len(branches) >= 3 else 0.0
        for i, (path, held) in enumerate(zip(branches, support)):
            junction = path[-1]
            if len(adj[junction]) < 3:
                continue
            others = float(np.median(support[:i] + support[i + 1:])) if len(branches) >= 3 else 0.0
            length = path_length(nodes[path])
            # The junction's own radius can be tiny when it holds few points; its other
            # neighbours see the same cross-section.
            local = max(radii[junction], max(radii[x] for x in adj[junction] if x != path[-2]))
            part = held
            if (points is not None and keep_share > 0 and held < keep_share * len(labels)
                    and (length < prune_factor * local or held < support_fraction * typical)):
                if _sticks_out(points, node_of, nodes, path):
                    part = held + _beyond(points, node_of, nodes, path, local, adj[junction] - {path[-2]})
            kept = (keep_share > 0 and keep_share * len(labels) <= part < others
                    and not (rings is not None and rings[junction])
                    and (length >= keep_factor * local
                         or (points is not None and radii[path[0]] <= length
                             and length + radii[path[0]] >= prune_factor * local
                             and _sticks_out(points, node_of, nodes, path))))
            spurious = not kept and (length < prune_factor * local or held < support_fraction * typical)
            if spurious and (best is None or length < best[0]):
                best = (length, path)
        if best is None:
            break
        path = best[1]
        junction = path[-1]
        for v in path[:-1]:
            for x in adj[v]:
                adj[x].discard(v)
            adj[v] = set()
            alive[v] = False
            owner[v] = junction
            mass[junction] += mass[v]
            mass[v] = 0.0
    out = owner[labels]
    if points is not None and keep_share > 0:
        out = _hidden_leaves(nodes, adj, out, points, keep_share)
    return out, adjacency_edges(adj)


def _hidden_leaves(nodes: np.ndarray, adj: list[set[int]], node_of: np.ndarray, points: np.ndarray,
                   share: float) -> np.ndarray:
    """Give a part that the collapse folded into a node its own leaf.

    The points of node v that lie beyond it away from every one of its branches (their
    offset from v makes an angle of at least 90 degrees with the direction to each
    neighbour) are, where v is a junction or a bend, a few points of its cross-section on
    either side. When they hold at least `share` of all the points and are round
    (`_is_round`: they spread in all three directions) they are a part of the shape that no
    branch stands for, and they become a new leaf node of v (appended to `adj`, numbered
    from len(adj) on). Only where v's branches leave it on one side (the mean of their unit
    directions at least `ONE_SIDE` long), so that the space beyond is wide: the chest
    junction drawn up into the head has its arms and spine all below it, a node in a bent
    trunk has the trunk on two sides. A node next to an end is left alone: what lies beyond
    a limb's last stretch is its tip, which `skeleton.ends.refine_ends` finds.

    Measured on the nodes left after pruning (bench_skeleton, 20k points), the heads lost:
    the crouch with 0.3 % noise, seeds 73 and 75, where the collapse drew the chest junction
    into the head ball (the node holds 23 and 18 % of the points, 6.5 and 6.9 % of them
    beyond it, round 0.63 and 0.76) and no leaf stood for the head (4 ends, head end 78 % of
    the height away); the crouch with 10 % missing, seeds 46 and 65, and the rest pose with
    noise, seed 62, whose head leaves the rules above removed (1.97 r and 9.5 %; two leaves
    of 184 and 13 points; 1.9 r and 2.3 % beyond a neck node holding 15 %): 7.2, 6.1 and
    7.6 % beyond the node, round 0.61-0.68, branches to one side 0.74-0.88. All five get
    their head end (0.8-2.2 %, 5 ends, 2 branch nodes). No other node of those five clouds
    has 3 % beyond it. Not taken: a trunk node below the chest of the waving humanoid with
    10 % missing, seed 67 (3.2 %, round 0.55, its branches 117 degrees apart: 0.52), which
    made a sixth end. Of
    TOSCA's dog0 (20k of its vertices) an ear beside the neck holds 4.4 % (a flap, 0.16) and
    the head beside its 17-point end node 10 % (0.68); of the horse1 point set, 5.6 % (0.42)
    and, beside an end, 6.0 %; each of them, taken, is one end and one branch node too
    many (dog0 8 ends, 3 branch nodes; horse1 7 ends).

    Parameters
    ----------
    nodes : (N, 3) mm ; adj : adjacency of the N nodes, extended in place
    node_of : (n,) node of each point ; points : (n, 3) mm ; share : float

    Returns
    -------
    node_of : (n,) int64, with the new leaves' points relabelled
    """
    out = node_of.copy()
    mass = np.bincount(node_of, minlength=len(nodes))
    for v in np.nonzero(mass >= share * len(points))[0].tolist():
        if len(adj[v]) < 2 or any(len(adj[x]) == 1 for x in adj[v]):
            continue
        towards = np.array([nodes[x] - nodes[v] for x in sorted(adj[v])])
        unit = towards / np.maximum(np.linalg.norm(towards, axis=1), 1e-12)[:, None]
        if np.linalg.norm(unit.mean(0)) < ONE_SIDE:
            continue
        ids = np.nonzero(node_of == v)[0]
        beyond = ((points[ids] - nodes[v]) @ towards.T <= 0).all(1)
        if beyond.sum() >= share * len(points) and not beyond.all() and _is_round(points[ids[beyond]]):
            leaf = len(adj)
            adj.append({v})
            adj[v].add(leaf)
            out[ids[beyond]] = leaf
    return out


def _beyond(points: np.ndarray, node_of: np.ndarray, nodes: np.ndarray, path: list[int], radius: float,
            branches: set[int]) -> int:
    """How many points of the junction of the leaf branch `path` (leaf first, junction last)
    lie beyond it towards the leaf's end node by more than `radius` (mm), and farther that
    way than towards any of the junction's other neighbours `branches`: not its
    cross-section, which lies within about its radius of it, nor the root of another of its
    branches, but a part of the shape on the leaf's side that the collapse gave to the
    junction (`prune_short_branches`). Counted without the second condition, a spur 1.29 r
    long on the pelvis of the hand on hip with 10 % missing, seed 108, took the root of the
    right leg beside it (689 points, 3.7 % of the cloud, against 450 nearer its own way) and
    was kept as an end too many; the T pose's head (seed 85, with noise) keeps all 1280.

    Parameters
    ----------
    points : (n, 3) mm ; node_of : (n,) current node of each point ; nodes : (N, 3) mm
    path : node indices, leaf first, junction last ; radius : float, mm
    branches : the junction's neighbours other than the leaf branch's
    """
    j = path[-1]
    own = points[node_of == j] - nodes[j]
    u = nodes[path[0]] - nodes[j]
    along = own @ (u / max(float(np.linalg.norm(u)), 1e-12))
    ahead = along > radius
    for x in branches:
        w = nodes[x] - nodes[j]
        ahead &= along >= own @ (w / max(float(np.linalg.norm(w)), 1e-12))
    return int(ahead.sum())


def _is_round(points: np.ndarray) -> bool:
    """Whether `points` (m, 3) spread in all three directions: the smallest principal
    standard deviation at least `ROUND_SPREAD` × the largest."""
    spread = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(points.T)), 0.0))
    return bool(spread[0] >= ROUND_SPREAD * spread[-1])


def _sticks_out(points: np.ndarray, node_of: np.ndarray, nodes: np.ndarray, path: list[int]) -> bool:
    """Whether the points of the leaf branch `path` (leaf first, junction last) reach farther
    out, along the direction from the junction's node to the leaf's end node, than the
    junction's own points do: a part that leaves the body there (a head beyond its neck),
    not a fold of the body around the junction, which the junction's own points outreach.

    Parameters
    ----------
    points : (n, 3) mm ; node_of : (n,) current node of each point ; nodes : (N, 3) mm
    path : node indices, leaf first, junction last
    """
    u = nodes[path[0]] - nodes[path[-1]]
    t = (points - nodes[path[-1]]) @ (u / max(float(np.linalg.norm(u)), 1e-12))
    mine, own = np.isin(node_of, path[:-1]), node_of == path[-1]
    return bool(mine.any() and (not own.any() or t[mine].max() > t[own].max()))


def _cycle_score(ring: np.ndarray, ring_radii: np.ndarray) -> float:
    """A cycle's radius (mean distance of its nodes (m, 3) to their centroid) over the mean
    of its nodes' radii (m,): below `cycle_factor` the cycle is zipped."""
    loop_radius = float(np.linalg.norm(ring - ring.mean(0), axis=1).mean())
    return loop_radius / max(float(ring_radii.mean()), 1e-12)


def narrow_cycle_nodes(nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray,
                       cycle_factor: float) -> np.ndarray:
    """Nodes on a fundamental cycle that `zip_spurious_cycles` takes for spurious by its
    radius (`_cycle_score` below `cycle_factor`; `ring_is_open` is not asked, so with
    `keep_open_rings` a narrow handle counts too).

    Parameters
    ----------
    nodes : (N, 3) mm, refined positions ; edges : (E, 2) ; radii : (N,) mm

    Returns
    -------
    (N,) bool
    """
    out = np.zeros(len(nodes), bool)
    for cyc in _fundamental_cycles(len(nodes), adjacency_sets(len(nodes), edges)):
        if _cycle_score(nodes[cyc], radii[cyc]) < cycle_factor:
            out[cyc] = True
    return out


def _fundamental_cycles(count: int, adj: list[set[int]]) -> list[list[int]]:
    """Node lists of the fundamental cycles of a BFS spanning forest."""
    parent = np.full(count, -1)
    depth = np.full(count, -1)
    cycles = []
    seen_edges = set()
    for root in range(count):
        if depth[root] >= 0 or not adj[root]:
            continue
        depth[root] = 0
        queue = [root]
        for u in queue:
            for v in adj[u]:
                if depth[v] < 0:
                    depth[v], parent[v] = depth[u] + 1, u
                    queue.append(v)
        for u in queue:
            for v in adj[u]:
                e = (min(u, v), max(u, v))
                if parent[v] == u or parent[u] == v or e in seen_edges:
                    continue
                seen_edges.add(e)
                a, b, left, right = u, v, [u], [v]
                while a != b:
                    if depth[a] >= depth[b]:
                        a = parent[a]
                        left.append(a)
                    else:
                        b = parent[b]
                        right.append(b)
                cycles.append(left + right[-2::-1])
    return cycles


def zip_spurious_cycles(nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray, labels: np.ndarray,
                        cycle_factor: float, points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Close up the cycles that encircle a hole in the sampling rather than a hole in the shape.

    A surface patch with a hole in its sampling contracts to a ring around the hole, on
    the body's axis, as wide as the body is thick; a branch that a hole turned into a
    narrow loop (up the neck to the head and back) is such a ring too. A true handle (an arm
    resting on the hip) encloses empty space much wider than the limbs around it. A cycle
    is taken for spurious when its radius (mean distance of its nodes to their centroid) is
    below `cycle_factor` × the mean local radius of its nodes. Its two sides are then
    zipped together from its tip, the node farthest (along the cycle) from the cycle's
    branch nodes: the nodes at equal distance from the tip along either side are merged,
    up to the far point of the ring. The ring becomes the path down its middle, branches
    that left it on opposite sides (two arms around a hole in the chest) meet at one node,
    and the tip (the top of the head) is an end again. Repeated until no spurious cycle
    is left; positions of merged nodes are the means of their members.

    The radius alone does not tell a handle whose hole is narrow: the rings round the holes
    of Cao et al.'s plate with nine holes (9HandleTorus) score 1.4–2.2 and the arm rings of
    their fertility statue 1.8–3.0, while a spurious loop between a camel's legs scores 2.9.
    Given the input `points`, a cycle is zipped only if no wall of the shape lies between
    the ring's centre and its nodes (`ring_is_open`): a hole in the sampling is a hole in
    the body's surface, and the ring around it stays inside the body; a handle's ring goes
    round empty space. Measured (run_extraction with the points passed): the fertility
    statue (genus 4) has 4 cycles instead of 3 (fertility_4n), 2 (fertility_2n), 0 (its
    non-uniform sampling of 8862 points, a path before), and 3 as before on fertility_6n
    and 2 on fertility_1n (4018 points; the rings are lost earlier, in the collapse);
    9HandleTorus 2 → 5 of 9, and 8 of 9 when the collapse is given its faces as well
    (`collapse_to_skeleton`; fertility unchanged by that); bench_skeleton's 21 cases (seeds 1 and 2) unchanged to the
    last digit, the three rings it zips (walk, 10 % missing, seed 1) still zipped. But parts
    that touch close real rings of the sampled surface, as narrow (radius 1.8–2.4 of their
    nodes') and as open as those handles: the thighs of TOSCA's standing victoria0, the
    sitting cat2, the arms on the body of david12 and victoria1/21/25, the knees of Cao's
    camels; with the rule the 16 TOSCA poses have 8 cycles more (0 → 1 on victoria0) and
    the 2 camels 2 more. A cloud alone does not tell these from a handle, so the rule is taken only
    where the shape is known to have handles (`SimplificationParams.keep_open_rings`).

    Parameters
    ----------
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm ; labels : (n,) node of each point
    cycle_factor : float
    points : (n, 3) mm, optional, the input points

    Returns
    -------
    labels, edges : as in `prune_short_branches`
    """
    count = len(nodes)
    owner = np.arange(count)
    pos = nodes.copy()
    rad = radii.astype(np.float64).copy()
    e = edges
    spacing = None if points is None else float(cKDTree(points).query(points, 2)[0][:, 1].mean())
    while True:
        adj = adjacency_sets(count, e)
        worst = None
        for cyc in _fundamental_cycles(count, adj):
            p = pos[cyc]
            score = _cycle_score(p, rad[cyc])
            if score >= cycle_factor or (worst is not None and score >= worst[0]):
                continue
            if spacing is not None and ring_is_open(p, rad[cyc], points, spacing):
                continue
            worst = (score, cyc)
        if worst is None:
            break
        cyc = worst[1]
        ring = len(cyc)
        step = np.array([np.linalg.norm(pos[cyc[i]] - pos[cyc[(i + 1) % ring]]) for i in range(ring)])
        branch = [i for i in range(ring) if len(adj[cyc[i]]) > 2]
        far = np.full(ring, np.inf) if branch else np.zeros(ring)
        for b in branch:
            fwd = np.concatenate([[0.0], np.cumsum(step[[(b + t) % ring for t in range(ring - 1)]])])
            bwd = np.concatenate([[0.0], np.cumsum(step[[(b - t - 1) % ring for t in range(ring - 1)]])])
            idx_f = [(b + t) % ring for t in range(ring)]
            idx_b = [(b - t) % ring for t in range(ring)]
            far[idx_f] = np.minimum(far[idx_f], fwd)
            far[idx_b] = np.minimum(far[idx_b], bwd)
        tip = int(np.argmax(far)) if branch else int(np.argmax(step))
        total = float(step.sum())
        side_a = [(tip + t) % ring for t in range(1, ring)]
        side_b = [(tip - t) % ring for t in range(1, ring)]
        arc_a = np.cumsum(step[[(tip + t - 1) % ring for t in range(1, ring)]])
        arc_b = np.cumsum(step[[(tip - t) % ring for t in range(1, ring)]])
        keep_a, keep_b = arc_a <= 0.5 * total, arc_b < 0.5 * total
        a_nodes = [cyc[i] for i, k in zip(side_a, keep_a) if k]
        b_nodes = [cyc[i] for i, k in zip(side_b, keep_b) if k]
        if not a_nodes or not b_nodes:
            a_nodes, b_nodes = [cyc[side_a[0]]], [cyc[side_b[0]]]
        aa, bb = arc_a[keep_a] if keep_a.any() else arc_a[:1], arc_b[keep_b] if keep_b.any() else arc_b[:1]
        pairs = [(a, b_nodes[int(np.argmin(np.abs(bb - s)))]) for a, s in zip(a_nodes, aa)]
        pairs += [(a_nodes[int(np.argmin(np.abs(aa - s)))], b) for b, s in zip(b_nodes, bb)]
        for a, b in pairs:
            ra, rb = a, b
            while owner[ra] != ra:
                ra = owner[ra]
            while owner[rb] != rb:
                rb = owner[rb]
            if ra != rb:
                owner[rb] = ra
        owner = resolve_owners(owner)
        members = np.bincount(owner, minlength=count).astype(np.float64)
        pos = np.stack([np.bincount(owner, nodes[:, c], count) for c in range(3)], 1) / np.maximum(members, 1)[:, None]
        rad = np.bincount(owner, radii, count) / np.maximum(members, 1)
        e = owner[edges]
        e = np.unique(np.sort(e[e[:, 0] != e[:, 1]], axis=1), axis=0).reshape(-1, 2)
    return owner[labels], e


def ring_is_open(ring: np.ndarray, ring_radii: np.ndarray, points: np.ndarray, spacing: float) -> bool:
    """Whether the space a cycle goes round is open: a handle's hole, not the inside of a body.

    From the centre c of a handle's ring (in its hole) to each of its nodes x_i (on the axis
    of the tube round the hole), the segment crosses the tube's inner wall; from the centre
    of a ring round a hole in the sampling, or of a loop up a limb and back, it runs inside
    the body to the node. A segment meets the wall when an input point lies within
    w = `RING_BAND` × `spacing` of it, short of the last half radius r_i / 2 before x_i (a
    disc of radius w holds ~7 points of a random sampling whose mean nearest-neighbour
    distance is `spacing`, so a wall is not missed). The ring is open when most of its
    segments meet a wall. Measured: the 9 holes of Cao et al.'s plate (9HandleTorus) and
    the arm rings of their fertility statue are open, the rings round holes in the chest of
    the walking humanoid with 10 % missing (bench_skeleton, seed 1) are not: their planes
    face the holes front and back, so the line across the plane leaves the body too.

    Parameters
    ----------
    ring : (m, 3) mm, the cycle's nodes ; ring_radii : (m,) mm, their radii
    points : (n, 3) mm, input points
    spacing : float, mm, mean nearest-neighbour distance of `points`

    Returns
    -------
    bool
    """
    centre = ring.mean(0)
    seg = ring - centre                                                    # (m, 3)
    length = np.linalg.norm(seg, axis=1)
    u = seg / np.maximum(length, 1e-300)[:, None]
    d = points - centre                                                    # (n, 3)
    t = d @ u.T                                                            # (n, m)
    perp2 = (d * d).sum(1)[:, None] - t * t
    band = RING_BAND * spacing
    stop = length - 0.5 * ring_radii
    wall = ((perp2 < band * band) & (t >= 0) & (t < stop[None, :])).any(0)
    return bool(wall.mean() > 0.5)


def resolve_owners(owner: np.ndarray) -> np.ndarray:
    out = owner.copy()
    for _ in range(len(out)):
        nxt = out[out]
        if np.array_equal(nxt, out):
            break
        out = nxt
    return out


