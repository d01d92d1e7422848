"""Topological mapping and the union skeleton (the paper's section 5.3 and Algorithm 5).

The skeletons of one figure scanned in several poses are brought to one topology: the input
with the fewest nodes is the reference (among those of the most common topology, see
`_reference`); it is matched with every other input
(`skeleton.matching.match_skeletons`); then every input is added into the union
(`add_skeleton`), walking each matched pair of topological branches from the end nearer the
root by distance along the branch and inserting a union node wherever an input has a node
that no union node covers within a threshold. Branches of an input that match nothing in the
reference (an extra limb) are added as new union branches. An input that lacks part of the
reference and matches it far worse than the others do (a scan whose skeleton lost a limb)
is left out rather than allowed to cut that part out of the intersection
(`UnionSkeleton.excluded`).

Algorithm 5 walks the two trees node by node with absolute distances along the branches. Here
each branch is parametrised by its normalised arc length (0 at the end nearer the root, 1 at
the other), which is the same walk with the two branches' lengths made equal; it keeps the
union's nodes in step when a limb is longer in one scan (a straightened knee) than in
another. The threshold is then a fraction of the branch (`merge_threshold`). Limbs may
instead be registered from their leaf end in mm (``registration="leaf"``).

After the union, every input has a position for every union node of the branches it shares
with the reference, so the rotations of the union's bones can be compared between poses
(`skeleton.joints`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skeleton.branches import CollapsedGraph, central_key_node, collapse, cycle_branches, merge_junctions
from skeleton.matching import UNMATCHED, Match, match_skeletons


@dataclass
class UnionSkeleton:
    """One topology for several skeletons of the same figure.

    Attributes
    ----------
    positions : (P, N, 3) float ndarray
        Position of every union node in every input pose, mm; NaN where the input lacks the
        branch the node lies on.
    edges : (E, 2) int ndarray
        Union edges.
    root : int
        Union node of the reference's central branch node.
    reference : int
        Index of the reference input (the one with the fewest nodes among the inputs of
        the most common topology).
    branch : (N,) int ndarray
        Union branch each node lies on (key nodes: -1).
    arc : (N,) float ndarray
        Normalised arc position of the node on its branch (key nodes: 0).
    matches : list of Match or None
        The reference's match with each input (None for the reference itself).
    excluded : (P,) bool ndarray or None
        Inputs left out of the union (see `union_skeleton`'s `outlier_factor`): all their
        positions are NaN and `shared` does not look at them. None: none left out.
    """

    positions: np.ndarray
    edges: np.ndarray
    root: int
    reference: int
    branch: np.ndarray
    arc: np.ndarray
    matches: list[Match | None] = field(default_factory=list)
    excluded: np.ndarray | None = None

    @property
    def n_poses(self) -> int:
        return self.positions.shape[0]

    @property
    def used(self) -> np.ndarray:
        """(P,) bool: the inputs the union was built from (all but the excluded ones)."""
        return np.ones(self.n_poses, bool) if self.excluded is None else ~self.excluded

    def shared(self) -> np.ndarray:
        """(N,) bool: nodes present in every used pose (the intersection skeleton)."""
        return np.isfinite(self.positions[self.used]).all(axis=(0, 2))

    def to_json(self, pose: int | None = None) -> dict:
        """scanrig.skeleton/v1 of the union, embedded in `pose` (default the reference)."""
        p = self.positions[self.reference if pose is None else pose]
        shared = self.shared()
        return {"format": "scanrig.skeleton/v1", "units": "mm", "root": int(self.root),
                "nodes": [{"id": i, "xyz": [float(c) for c in p[i]] if np.isfinite(p[i]).all() else None,
                           "shared": bool(shared[i])} for i in range(len(p))],
                "edges": self.edges.tolist()}


@dataclass
class _UnionBranch:
    """A branch of the union: its key-node ends, the interior nodes' arc positions and how
    the inputs' paths are registered onto it."""

    ends: tuple[int, int]              # union node ids
    arcs: list[float]                  # interior arc positions (normalised on the reference), sorted
    length: float                      # the reference's branch length, mm
    anchor: int | None                 # end (0 or 1) that is a leaf in the reference, if one is
    # For each input: that input's branch path oriented from ends[0], or None.
    paths: dict[int, np.ndarray] = field(default_factory=dict)

    def to_union(self, path: np.ndarray) -> np.ndarray:
        """Union arc positions of the vertices of an input's `path` (oriented from ends[0])."""
        s = _arc_lengths(path)
        if self.anchor is None or self.length <= 0:
            return _arc_params(path)
        if self.anchor == 1:
            return 1.0 - (s[-1] - s) / self.length
        return s / self.length

    def from_union(self, path: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Points of an input's `path` at union arc positions `t`."""
        s = _arc_lengths(path)
        if self.anchor is None or self.length <= 0:
            return _at(path, t)
        if self.anchor == 1:
            target = s[-1] - (1.0 - t) * self.length
        else:
            target = t * self.length
        return np.stack([np.interp(target, s, path[:, c]) for c in range(3)], axis=-1)


def _arc_lengths(xyz: np.ndarray) -> np.ndarray:
    """Cumulative arc length of a polyline's vertices, mm."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])


def _arc_params(xyz: np.ndarray) -> np.ndarray:
    """Normalised cumulative arc length of a polyline's vertices (0 … 1)."""
    s = _arc_lengths(xyz)
    return s / s[-1] if s[-1] > 0 else np.linspace(0.0, 1.0, len(xyz))


def _at(xyz: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points at normalised arc positions `t` along polyline `xyz`."""
    s = _arc_params(xyz)
    return np.stack([np.interp(t, s, xyz[:, c]) for c in range(3)], axis=-1)


def _merge(arcs: list[float], new: np.ndarray, threshold: float) -> list[float]:
    """Insert each of `new` into sorted `arcs` unless an existing position is within
    `threshold` (the node-merging test of Algorithm 5)."""
    out = list(arcs)
    for t in new:
        if 0.0 < t < 1.0 and (not out or np.min(np.abs(np.asarray(out) - t)) >= threshold):
            out.append(float(t))
    return sorted(out)


def _fill(arcs: list[float], gap: float) -> list[float]:
    """`arcs` with evenly spaced positions added in every interval of (0, 1) longer than
    `gap`."""
    knots = [0.0] + list(arcs) + [1.0]
    out = list(arcs)
    for a, b in zip(knots[:-1], knots[1:]):
        k = int(np.ceil((b - a) / gap)) if gap > 0 else 1
        out += list(np.linspace(a, b, k + 1)[1:-1]) if k > 1 else []
    return sorted(out)


def add_skeleton(branches: list[_UnionBranch], key_images: dict[int, int], index: int,
                 graph: CollapsedGraph, nodes: np.ndarray, match: Match | None,
                 key_of_ref: dict[int, int], threshold: float,
                 extra: list[tuple[int, np.ndarray]]) -> None:
    """Algorithm 5 (AddSkeleton), in branch-parametrised form: add input `index` into the
    union branches (see the module docstring).

    Parameters
    ----------
    branches : list of _UnionBranch
        The union's branches, indexed like the reference's branches; updated in place.
    key_images : dict
        Unused for the reference; for another input, reference key index → its key index.
    graph, nodes : CollapsedGraph, (N, 3) ndarray
        The input's collapsed graph and node positions.
    match : Match or None
        The reference's match onto this input (None when adding the reference itself).
    key_of_ref : dict
        Reference key-node index → union node id.
    threshold : float
        Merge threshold on the normalised arc.
    extra : list
        Receives (union node id it hangs from, path positions) for this input's unmatched
        branches.
    """
    if match is None:
        pairs = [(j, j) for j in range(len(graph.branches))]
    else:
        pairs = list(match.best.branch_pairs)
    used = set()
    for j, k in pairs:
        ub = branches[j]
        br = graph.branches[k]
        path = nodes[list(br.path)]
        start_ref = match.a.branches[j].ends[0] if match is not None else br.ends[0]
        # Orient the input's path so that it starts at the image of the union branch's start.
        image = key_images.get(start_ref, start_ref)
        if br.ends[0] != image:
            path = path[::-1]
        ub.paths[index] = path
        ub.arcs = _merge(ub.arcs, ub.to_union(path)[1:-1], threshold)
        used.add(k)
    if match is None:
        return
    inverse = {v: u for u, v in key_images.items()}
    for k, br in enumerate(graph.branches):
        if k in used:
            continue
        for end, other in ((br.ends[0], False), (br.ends[1], True)):
            if end in inverse:
                path = nodes[list(br.path)]
                extra.append((key_of_ref[inverse[end]], path[::-1] if other else path))
                break


def _leaf_anchor(leaf: np.ndarray, ends: tuple[int, int]) -> int | None:
    """The end of a branch that inputs are registered from: its only leaf end, if it has one."""
    a, b = bool(leaf[ends[0]]), bool(leaf[ends[1]])
    return 0 if a and not b else 1 if b and not a else None


def _reference(skeletons: list[tuple[np.ndarray, np.ndarray]]) -> int:
    """The reference input: the one with the fewest nodes (section 5.3) among those whose
    topology (sorted key-node valences) is the most common, so that one scan whose
    extraction lost a limb does not impose its topology on the others; and among the inputs
    without a cycle, when there are any. A scan whose limbs touch (a hand on the hip) closes
    a loop the figure does not have, which the other inputs' trees cannot match; the
    matching breaks the other inputs' cycles to fit the reference (`match_skeletons`'
    `break_cycles`), not the reference's. Walk and hand on hip (20k points, seeds 1 and 2)
    made the looped skeleton, the one with fewer nodes, the reference."""
    graphs = [collapse(np.asarray(n, float), e) for n, e in skeletons]
    trees = [i for i, g in enumerate(graphs) if not cycle_branches(g)] or list(range(len(skeletons)))
    shapes = {i: tuple(sorted(graphs[i].valence.tolist())) for i in trees}
    counts = list(shapes.values())
    common = max(set(counts), key=lambda t: (counts.count(t), -min(len(skeletons[i][0]) for i, x in shapes.items() if x == t)))
    return min((i for i, t in shapes.items() if t == common), key=lambda i: len(skeletons[i][0]))


def folds_back(nodes: np.ndarray, edges: np.ndarray, bone: float, fold_deg: float) -> bool:
    """Whether a skeleton doubles back somewhere along a topological branch: at some
    vertex with at least `bone` mm of the branch on both sides, the chords `bone` back and
    ahead turn by more than `fold_deg`.

    No limb folds back onto itself in a scan pose (a crouch turns the skeleton's knees by
    about 110 degrees); an extraction can, where it misplaces a junction: on the simulated
    humanoid (20k points, seed 4) a crouch whose pelvis junction sits 25 mm below the
    pelvis turns its leg by 180 degrees just past it."""
    graph = collapse(np.asarray(nodes, float), edges)
    for br in graph.branches:
        xyz = np.asarray(nodes, float)[list(br.path)]
        s = _arc_lengths(xyz)
        at = s[(s >= bone) & (s <= s[-1] - bone)]
        if not at.size:
            continue
        here = np.stack([np.interp(at, s, xyz[:, c]) for c in range(3)], axis=-1)
        back = np.stack([np.interp(at - bone, s, xyz[:, c]) for c in range(3)], axis=-1)
        ahead = np.stack([np.interp(at + bone, s, xyz[:, c]) for c in range(3)], axis=-1)
        u, v = here - back, ahead - here
        cos = np.einsum("ij,ij->i", u, v) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1), 1e-12)
        if (cos < np.cos(np.radians(fold_deg))).any():
            return True
    return False


def union_skeleton(skeletons: list[tuple[np.ndarray, np.ndarray]], *,
                   merge_threshold: float = 0.02, junction_merge: float | None = 0.15,
                   registration: str = "arc", node_spacing: float | None = 0.01,
                   outlier_factor: float | None = 3.0, reference: int | None = None,
                   fold_deg: float | None = 150.0, fold_bone: float = 0.055,
                   **match_options) -> UnionSkeleton:
    """Bring several skeletons of one figure to one topology (section 5.3).

    Parameters
    ----------
    skeletons : list of (nodes (N, 3) mm, edges (E, 2))
        The same figure in different poses, in a common world frame.
    merge_threshold : float
        Two nodes closer than this fraction of their branch's length are one union node.
    junction_merge : float or None
        Branch nodes closer along the skeleton than this fraction of the reference's largest
        extent are merged first (`skeleton.branches.merge_junctions`), so that a junction
        split in one scan matches its single counterpart in another. None turns it off.
    node_spacing : float or None
        Union branches get extra nodes wherever their nodes would be further apart than
        this fraction of the largest extent. None keeps only the inputs' nodes.
    registration : {"arc", "leaf"}
        How an input's branch is laid onto the reference's: ``"arc"`` by normalised arc
        length (both ends anchored); ``"leaf"`` by distance in mm from the branch's leaf end
        for branches with one leaf end (a limb), so that a junction that moves between
        poses (arms close to the body) does not stretch the limb's registration. On the
        simulated humanoid the hands end within a millimetre of the true hand ends and the
        elbows lie 69–70 mm from them in every pose, but a crouching figure's feet end near
        the ankles, 26 mm short, which "leaf" cannot absorb (see bench/bench_joints.py).
    outlier_factor : float or None
        With at least two inputs besides the reference, an input onto which some key node
        of the reference does not map and whose match error is more than this many times
        the median of the other inputs' errors is left out of the union
        (`UnionSkeleton.excluded`): on the simulated humanoid a crouch skeleton that lost a
        limb, or a nod skeleton with a split chest junction, rated 5-6 times the others'
        median (the others within 1.4 times it). The median is of the others only, so that
        it holds with two of them: walk, wave, crouch at 20k points, seed 3, the crouch lost
        an arm and rated 61.6 against the walk's 9.8 (the median of all three, 35.7, kept it,
        and it cut both arms out of the union: found 0.22 -> 0.56; over seeds 0-7 0.847 ->
        0.889, false 0.5 unchanged). None keeps every input.
    reference : int or None
        Index of the input to take as the reference instead of the paper's rule (`_reference`:
        the fewest nodes, among the inputs of the most common topology). On the simulated
        humanoid (nod, walk, wave, crouch) the rule picks the crouch, whose skeleton cuts the
        folded corners most. With the joints of 9a2bdf1 walk measured better (found 0.972 /
        false 0.875 over seeds 0-7 at 20k points against 0.958 / 1.125; extraction of
        4fc4d7d); since the rules for folded skeletons and lost limb ends (`fold_deg`
        here, `skeleton.joints.detect_joints`) the crouch does better: 0.986 / 0.125 (walk
        0.986 / 0.375) at 20k, 0.972 / 0.75 over seeds 0-3 at 10k (walk 0.944 / 1.0), so
        the default stays the paper's (bench/bench_joints.py --reference).
    fold_deg, fold_bone : float or None, float
        An input whose skeleton doubles back on a branch (`folds_back`: chords of
        `fold_bone` times the largest extent turn by more than `fold_deg` degrees) is left
        out of the union (`UnionSkeleton.excluded`) and not taken as the reference, when at
        least two inputs that do not fold remain (and it is not the given `reference`). On the
        simulated humanoid this is a crouch with a pelvis junction 25 mm low, which made
        both hips miss and five false joints (20k points, seed 4); without it the other
        three poses find all nine joints. Two remaining are enough: walk, wave and that
        crouch found 0.78 with one false joint, walk and wave alone 1.00 and none (seeds 0-7
        of that pose set: found 0.889 -> 0.917, false 0.5 -> 0.375; it took three before).
        None keeps every input.
    match_options
        Passed to `match_skeletons`. Its `tolerance` defaults here to 10 (percent) rather
        than 1: the two arms of one extracted skeleton differ in length by up to 8 mm, enough
        for the left/right-swapped assignment to rate best topologically, and only a wider
        shortlist lets the geometry sort tell left from right (on the simulated humanoid
        5 cut the inconsistently labelled limb ends from 29 to 9 of 112; since
        `geometry_sort` puts the solutions that pair the most branches first, 10 cuts them
        from 4 to 0 of 340 over the scan sets of nod, walk, wave and crouch at 20k and 10k
        points, of hand on hip and of rest, walk, wave, crouch: a walk's arms 161 and 155 mm
        long, a wave's 151 and 162, put the correct pairing 9 points above the swapped one,
        at 10k points, seed 2, without changing the joint figures).

    Returns
    -------
    UnionSkeleton
    """
    if len(skeletons) < 1:
        raise ValueError("union_skeleton needs at least one skeleton")
    if registration not in ("arc", "leaf"):
        raise ValueError(f"registration={registration!r}: expected 'arc' or 'leaf'")
    extent = max(float(np.ptp(np.asarray(n, float), axis=0).max()) for n, _ in skeletons)
    if junction_merge is not None:
        skeletons = [merge_junctions(n, e, junction_merge * extent) for n, e in skeletons]
    match_options.setdefault("tolerance", 10.0)
    if reference is not None and not 0 <= reference < len(skeletons):
        raise ValueError(f"reference={reference}: expected an input index in 0..{len(skeletons) - 1}")
    folded = np.zeros(len(skeletons), bool)
    if fold_deg is not None:
        folded = np.array([folds_back(n, e, fold_bone * extent, fold_deg) for n, e in skeletons])
        if (~folded).sum() < 2:
            folded[:] = False
        if reference is not None:
            folded[reference] = False
    if reference is None:
        kept = np.flatnonzero(~folded)
        ref = int(kept[_reference([skeletons[i] for i in kept])])
    else:
        ref = reference
    ref_nodes, ref_edges = (np.asarray(x) for x in skeletons[ref])
    ref_graph = collapse(ref_nodes, ref_edges)
    matches: list[Match | None] = []
    graphs: list[CollapsedGraph] = []
    for i, (n, e) in enumerate(skeletons):
        if i == ref:
            matches.append(None)
            graphs.append(ref_graph)
        else:
            m = match_skeletons(ref_nodes, ref_edges, np.asarray(n), np.asarray(e), **match_options)
            matches.append(m)
            graphs.append(m.b)

    # Union key nodes: the reference's key nodes, numbered first.
    key_of_ref = {u: u for u in range(len(ref_graph.key_nodes))}
    leaf = ref_graph.valence == 1
    branches = [_UnionBranch(br.ends, [], br.length,
                             _leaf_anchor(leaf, br.ends) if registration == "leaf" else None)
                for br in ref_graph.branches]
    extras: list[tuple[int, int, np.ndarray]] = []
    # A scan that lacks part of the reference (it lost a limb, or split a junction the
    # others have whole) and matches it far worse than the others do would cut its limbs
    # out of the intersection, or swap them: it is left out.
    excluded = np.zeros(len(skeletons), bool)
    errors = {i: float(m.best.error) for i, m in enumerate(matches) if m is not None}
    if outlier_factor is not None and len(errors) >= 2:
        for i, error in errors.items():
            typical = float(np.median([e for k, e in errors.items() if k != i]))
            partial = UNMATCHED in matches[i].best.assignment
            excluded[i] = partial and error > outlier_factor * typical
    excluded |= folded
    for i, (n, _) in enumerate(skeletons):
        if excluded[i]:
            continue
        m = matches[i]
        images = {} if m is None else {u: v for u, v in enumerate(m.best.assignment) if v != UNMATCHED}
        found: list[tuple[int, np.ndarray]] = []
        add_skeleton(branches, images, i, graphs[i], graphs[i].nodes, m, key_of_ref,
                     merge_threshold, found)
        extras += [(i, hang, path) for hang, path in found]

    if node_spacing is not None:
        # An extracted skeleton spans a smooth stretch (the neck) with one long edge; the
        # union needs nodes there to carry a joint.
        gap = node_spacing * extent
        for ub in branches:
            ub.arcs = _fill(ub.arcs, gap / ub.length if ub.length > 0 else 1.0)
    n_key = len(ref_graph.key_nodes)
    P = len(skeletons)
    pos: list[np.ndarray] = [np.full((P, 3), np.nan) for _ in range(n_key)]
    branch_of, arc_of = [-1] * n_key, [0.0] * n_key
    for i in range(P):
        if excluded[i]:
            continue
        m = matches[i]
        for u in range(n_key):
            v = u if m is None else m.best.assignment[u]
            if v != UNMATCHED:
                pos[u][i] = graphs[i].xyz[v]
    edges: list[tuple[int, int]] = []
    for j, ub in enumerate(branches):
        t = np.asarray(ub.arcs)
        ids = []
        for tk in t:
            ids.append(len(pos))
            p = np.full((P, 3), np.nan)
            for i, path in ub.paths.items():
                p[i] = ub.from_union(path, np.array([tk]))[0]
            pos.append(p)
            branch_of.append(j)
            arc_of.append(float(tk))
        chain = [ub.ends[0]] + ids + [ub.ends[1]]
        edges += list(zip(chain[:-1], chain[1:]))
    for i, hang, path in extras:
        prev = hang
        for q in path[1:]:
            p = np.full((P, 3), np.nan)
            p[i] = q
            pos.append(p)
            branch_of.append(len(branches))
            arc_of.append(0.0)
            edges.append((prev, len(pos) - 1))
            prev = len(pos) - 1
    positions = np.stack(pos, axis=1)
    return UnionSkeleton(positions, np.array(edges, int).reshape(-1, 2),
                         central_key_node(ref_graph), ref, np.array(branch_of), np.array(arc_of),
                         matches, excluded)
