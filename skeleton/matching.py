"""Skeleton matching by branch-node valence and topological-branch lengths (Algorithms 1–4).

Two skeletons are matched without any vertex correspondence: both are collapsed into graphs
of key nodes (`skeleton.branches.collapse`), then a backtracking search assigns every key
node of the first graph either to a key node of the second or to nothing (`match_graphs`,
Algorithm 2) under the two constraints of `can_match` (Algorithm 3). Each complete assignment
is rated by `evaluate` (Algorithm 4); the assignments within a tolerance of the best are
re-sorted by the Euclidean distance between matched nodes (`geometry_sort`, step 6 of
Algorithm 1) and returned best first.

The rating, per branch of the first graph (the paper rates per node, each node carrying the
branch to its parent; per branch is the same sum on a tree and is also defined on cycles),
in percent of each skeleton's totals, so that a sparse ground-truth skeleton and a dense
extracted one can be compared (the paper compares raw node counts, which only works between
skeletons sampled alike):

- both ends matched and joined in the second graph by an unused branch:
  ``100 · (w_n |m_A/M_A − m_B/M_B| + w_l |l_A/L_A − l_B/L_B|)``,
- otherwise ``100 · (w_n m_A/M_A + w_l l_A/L_A) + 1``,

with m a branch's segment count (former nodes + 1), M the skeleton's total, l a branch's
length, L the skeleton's total length, w_n = 1 − `length_weight`, w_l = `length_weight`. The
"+1" makes leaving a branch unmatched cost more than an exact match, also for tiny branches.

The search is exponential in the worst case. It is pruned by branch and bound: the error of
the branches already decided is a lower bound on the final error, and a partial assignment
whose bound exceeds the best complete one found so far plus the tolerance cannot contribute.
Key nodes of the first graph are visited breadth first from its root, so that every node
after the root has an already-matched neighbour and `can_match` leaves it only the
neighbours of that neighbour's image as candidates. ``exhaustive=True`` turns the bound off
(the paper's plain search, for benchmarks).

References
----------
The paper in ``../shared/paper``, section 5.2 and Algorithms 1–4 of its appendix.
"""
from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skeleton.branches import (CollapsedGraph, break_cycle, central_key_node, collapse, cycle_branches,
                               merge_junctions, prune_detail)

UNMATCHED = -1


@dataclass(frozen=True)
class Solution:
    """One complete assignment of the first graph's key nodes.

    Attributes
    ----------
    assignment : tuple of int
        For each key node of A, the key-node index in B or `UNMATCHED`.
    branch_pairs : tuple of (int, int)
        (branch of A, branch of B) index pairs for the matched branches.
    error : float
        Topological error (Algorithm 4), percent (see the module docstring).
    geometry : float
        Mean distance between matched key nodes after aligning their centroids, mm
        (``inf`` until `geometry_sort` has run).
    """

    assignment: tuple[int, ...]
    branch_pairs: tuple[tuple[int, int], ...]
    error: float
    geometry: float = math.inf


@dataclass
class Match:
    """The result of `match_skeletons`: the best solution and the next-best ones."""

    a: CollapsedGraph
    b: CollapsedGraph
    solutions: list[Solution]
    root_a: int
    root_b: int
    searched: int = 0  # partial assignments visited
    # False when a search ran out of its budget (`match_graphs`' max_visits): the best
    # solution is the best found, not necessarily the best there is.
    complete: bool = True
    # Cycles of B broken into a tree (`match_skeletons`' `break_cycles`): id of each
    # duplicated node in ``b.nodes`` → id of its twin.
    twins: dict[int, int] = field(default_factory=dict)

    @property
    def best(self) -> Solution:
        return self.solutions[0]

    def node_pairs(self, solution: Solution | None = None) -> list[tuple[int, int]]:
        """Matched key nodes as (original id in A, original id in B)."""
        s = solution or self.best
        return [(int(self.a.key_nodes[i]), int(self.b.key_nodes[j]))
                for i, j in enumerate(s.assignment) if j != UNMATCHED]

    def to_json(self) -> dict:
        """scanrig.match/v1: node ids are those of the inputs, but for the duplicates that
        broke B's cycles (ids from B's node count on), each listed in ``twins_b`` as
        [duplicate, the node it duplicates]."""
        def one(s: Solution) -> dict:
            return {
                "error": float(s.error),
                "geometry_mm": float(s.geometry),
                "node_pairs": [list(p) for p in self.node_pairs(s)],
                "branch_pairs": [{"a": [int(n) for n in self.a.branches[i].path],
                                  "b": [int(n) for n in self.b.branches[j].path]}
                                 for i, j in s.branch_pairs],
                "unmatched_a": [int(self.a.key_nodes[i])
                                for i, j in enumerate(s.assignment) if j == UNMATCHED],
            }
        best, *rest = self.solutions
        return {"format": "scanrig.match/v1", "units": "mm",
                "root_a": int(self.a.key_nodes[self.root_a]),
                "root_b": int(self.b.key_nodes[self.root_b]),
                **one(best), "alternatives": [one(s) for s in rest], "complete": self.complete,
                "twins_b": [[int(d), int(t)] for d, t in sorted(self.twins.items())]}

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))


def can_match(b: CollapsedGraph, a: CollapsedGraph, node_a: int, node_b: int,
              assignment: list[int], used_b: set[int]) -> bool:
    """Algorithm 3 (CanMatch): may key node `node_a` of A be matched onto `node_b` of B?

    `node_b` must be free, have at least `node_a`'s valence, and be adjacent to the image
    of every already-matched neighbour of `node_a`."""
    if node_b in used_b:
        return False
    if a.valence[node_a] > b.valence[node_b]:
        return False
    for n in a.neighbours[node_a]:
        m = assignment[n]
        if n != node_a and m >= 0 and node_b not in b.neighbours[m]:
            return False
    return True


class _Rater:
    """Per-branch costs of Algorithm 4, with the B branches available between node pairs."""

    def __init__(self, a: CollapsedGraph, b: CollapsedGraph, length_weight: float,
                 loose_b: frozenset[int] = frozenset()) -> None:
        if not 0.0 <= length_weight <= 1.0:
            raise ValueError(f"length_weight must lie in [0, 1], got {length_weight}")
        self.w_l, self.w_n = 100.0 * length_weight, 100.0 * (1.0 - length_weight)
        self.a, self.b = a, b
        self.loose_b = loose_b
        self.seg_a, self.len_a = self._shares(a)
        self.seg_b, self.len_b = self._shares(b)
        self.between: dict[tuple[int, int], list[int]] = {}
        for j, br in enumerate(b.branches):
            self.between.setdefault(tuple(sorted(br.ends)), []).append(j)

    @staticmethod
    def _shares(g: CollapsedGraph) -> tuple[np.ndarray, np.ndarray]:
        seg = np.array([len(br.path) - 1 for br in g.branches], float)
        length = np.array([br.length for br in g.branches], float)
        return seg / max(seg.sum(), 1.0), length / max(length.sum(), 1e-12)

    def unmatched(self, i: int) -> float:
        return self.w_n * self.seg_a[i] + self.w_l * self.len_a[i] + 1.0

    def pair(self, i: int, j: int) -> float:
        if j in self.loose_b:
            return 0.0
        return (self.w_n * abs(self.seg_a[i] - self.seg_b[j])
                + self.w_l * abs(self.len_a[i] - self.len_b[j]))

    def decide(self, branches_a: list[int], ends_b: tuple[int, int],
               used: set[int]) -> tuple[float, list[tuple[int, int]]]:
        """Best pairing of the A branches that join one pair of matched nodes with the free B
        branches joining their images (greedy by cost: these groups have one or two members)."""
        free = [j for j in self.between.get(tuple(sorted(ends_b)), []) if j not in used]
        options = sorted((self.pair(i, j), i, j) for i in branches_a for j in free)
        cost, pairs, done_a, done_b = 0.0, [], set(), set()
        for c, i, j in options:
            if i not in done_a and j not in done_b:
                cost += c
                pairs.append((i, j))
                done_a.add(i)
                done_b.add(j)
        cost += sum(self.unmatched(i) for i in branches_a if i not in done_a)
        return cost, pairs


def evaluate(a: CollapsedGraph, b: CollapsedGraph, assignment: list[int],
             length_weight: float = 0.5, loose_b: frozenset[int] = frozenset()) -> tuple[float, list[tuple[int, int]]]:
    """Algorithm 4 (Evaluate): topological error of a complete assignment, and the branch
    pairs it implies. Defined on its own so a reader can hold it against the paper; the
    search computes the same sum incrementally."""
    rater = _Rater(a, b, length_weight, loose_b)
    groups: dict[tuple[int, int], list[int]] = {}
    for i, br in enumerate(a.branches):
        groups.setdefault(tuple(sorted(br.ends)), []).append(i)
    error, pairs, used = 0.0, [], set()
    for (u, v), members in groups.items():
        mu, mv = assignment[u], assignment[v]
        if mu == UNMATCHED or mv == UNMATCHED:
            error += sum(rater.unmatched(i) for i in members)
            continue
        cost, p = rater.decide(members, (mu, mv), used)
        used.update(j for _, j in p)
        error += cost
        pairs += p
    return error, pairs


def _bfs_order(a: CollapsedGraph, root: int) -> list[int]:
    order, seen = [], set()
    for start in [root] + list(range(len(a.key_nodes))):
        if start in seen:
            continue
        seen.add(start)
        queue = deque([start])
        while queue:
            u = queue.popleft()
            order.append(u)
            # Widest subtrees first: they constrain the search most.
            for w in sorted(a.neighbours[u], key=lambda n: -a.valence[n]):
                if w not in seen:
                    seen.add(w)
                    queue.append(w)
    return order


#: Default budget of `match_graphs` (about 6 s): humanoid skeletons take 10²–10⁴ visits, the
#: 20-branch-node benchmark pair ~10⁵ with the bound.
MAX_VISITS = 500_000


def _budget(max_visits: int | None, exhaustive: bool) -> float:
    """Partial assignments `match_graphs` may visit (no limit for an exhaustive search)."""
    return math.inf if exhaustive or max_visits is None else max_visits


class _Exhausted(Exception):
    """The search's budget is spent (or the greedy descent reached its solution)."""


def match_graphs(a: CollapsedGraph, b: CollapsedGraph, root_a: int | None = None,
                 root_b: int | None = None, *, length_weight: float = 0.5,
                 tolerance: float = 1.0, exhaustive: bool = False,
                 max_solutions: int = 64, loose_b: frozenset[int] = frozenset(),
                 max_visits: int | None = MAX_VISITS) -> tuple[list[Solution], int]:
    """Algorithm 2 (MatchGraphs): all assignments of A's key nodes within `tolerance` of the
    best, sorted by error.

    Parameters
    ----------
    a, b : CollapsedGraph
    root_a : int, optional
        Key node of A visited first. `root_b`, if given, forces its image.
    length_weight : float
        Weight in [0, 1] of the branch-length difference; the segment-count difference gets
        the rest.
    tolerance : float
        Keep solutions whose error is at most best + tolerance (percent, as the error).
    exhaustive : bool
        Visit every assignment (no bound), as the paper's plain backtracking does.
    max_solutions : int
        At most this many solutions are returned.
    max_visits : int or None
        Budget of partial assignments (not for `exhaustive`). The bound prunes well when the
        best assignment is near the admissible floor; two skeletons that match poorly leave
        it loose and the search exponential. Past the budget the solutions found so far are
        returned, or, when there are none, the one the cheapest-first descent reaches
        without a bound; ``visited > max_visits`` tells the caller.
    loose_b : frozenset of int
        Branches of B that end where a cycle was broken (`match_skeletons`' break_cycles):
        paired with any branch of A at no cost. Such a branch ends where the limb touched
        the body, not at its tip, so its length and node count say nothing about which limb
        it is, and geometry (`geometry_sort`) decides.

    Returns
    -------
    solutions, visited
        Solutions best first, and the number of partial assignments visited.
    """
    rater = _Rater(a, b, length_weight, loose_b)
    order = _bfs_order(a, central_key_node(a) if root_a is None else root_a)
    position = {u: k for k, u in enumerate(order)}
    # The A branches decided when node order[k] is assigned, grouped by their end pair.
    decided_at: list[dict[tuple[int, int], list[int]]] = [{} for _ in order]
    for i, br in enumerate(a.branches):
        u, v = br.ends
        k = max(position[u], position[v])
        decided_at[k].setdefault(tuple(sorted((u, v))), []).append(i)

    assignment = [UNMATCHED] * len(order)
    used_nodes: set[int] = set()
    used_branches: set[int] = set()
    pairs: list[tuple[int, int]] = []
    found: list[tuple[float, tuple[int, ...], tuple[tuple[int, int], ...]]] = []
    best = [math.inf]
    limit = [math.inf]
    visited = [0]

    def step_cost(k: int) -> tuple[float, list[tuple[int, int]]]:
        cost, new_pairs = 0.0, []
        for (u, v), members in decided_at[k].items():
            mu, mv = assignment[u], assignment[v]
            if mu == UNMATCHED or mv == UNMATCHED:
                cost += sum(rater.unmatched(i) for i in members)
            else:
                c, p = rater.decide(members, (mu, mv), used_branches | {j for _, j in new_pairs})
                cost += c
                new_pairs += p
        return cost, new_pairs

    # Admissible bound on what the branches decided from step k on will still cost.
    floor = [min([rater.unmatched(i)] + [rater.pair(i, j) for j in range(len(b.branches))])
             for i in range(len(a.branches))]
    still = np.zeros(len(order) + 1)
    for k in range(len(order) - 1, -1, -1):
        still[k] = still[k + 1] + sum(floor[i] for group in decided_at[k].values() for i in group)

    greedy = [False]
    budget = _budget(max_visits, exhaustive)

    def recurse(k: int, error: float) -> None:
        visited[0] += 1
        if visited[0] > budget and not greedy[0]:
            raise _Exhausted
        if k == len(order):
            found.append((error, tuple(assignment), tuple(pairs)))
            best[0] = min(best[0], error)
            if greedy[0]:
                raise _Exhausted
            return
        u = order[k]
        if k == 0 and root_b is not None:
            candidates = [root_b]
        else:
            matched_nb = [assignment[n] for n in a.neighbours[u] if assignment[n] >= 0]
            pool = b.neighbours[matched_nb[0]] if matched_nb else range(len(b.key_nodes))
            candidates = [c for c in pool if can_match(b, a, u, c, assignment, used_nodes)]
            candidates.append(UNMATCHED)
        # Cheapest first, so that a good complete solution tightens the bound early.
        options = []
        for c in candidates:
            assignment[u] = c
            cost, new_pairs = step_cost(k)
            options.append((cost, c != UNMATCHED, c, new_pairs))
        assignment[u] = UNMATCHED
        options.sort(key=lambda o: (o[0], not o[1]))
        for cost, _, c, new_pairs in options:
            if not exhaustive and error + cost + still[k + 1] > min(limit[0], best[0] + tolerance):
                break  # sorted: every later option is dearer
            assignment[u] = c
            if c != UNMATCHED:
                used_nodes.add(c)
            used_branches.update(j for _, j in new_pairs)
            pairs.extend(new_pairs)
            recurse(k + 1, error + cost)
            del pairs[len(pairs) - len(new_pairs):]
            used_branches.difference_update(j for _, j in new_pairs)
            used_nodes.discard(c)
            assignment[u] = UNMATCHED

    def search(bound: float) -> None:
        found.clear()
        best[0], limit[0] = math.inf, bound
        recurse(0, 0.0)

    if exhaustive:
        search(math.inf)
        best[0] = min((f[0] for f in found), default=math.inf)
    else:
        # Iterative deepening on the error bound: a pass with a tight bound prunes almost
        # everything; widen it until some assignment fits, then make sure every solution
        # within the tolerance of the best was inside the last bound.
        bound = still[0] + tolerance
        previous: list = []
        try:
            while True:
                search(bound)
                if found:
                    break
                bound = 2.0 * bound + 1.0
            if best[0] + tolerance > bound:
                previous = list(found)
                search(best[0] + tolerance)
        except _Exhausted:
            if not found and previous:  # the widened pass ran out: keep what the last one found
                found.extend(previous)
            if not found:
                greedy[0] = True
                try:
                    search(math.inf)
                except _Exhausted:
                    pass
            best[0] = min(f[0] for f in found)
    found.sort(key=lambda s: s[0])
    keep = [Solution(asg, bp, err) for err, asg, bp in found if err <= best[0] + tolerance]
    return keep[:max_solutions], visited[0]


def _depths(g: CollapsedGraph, root: int) -> np.ndarray:
    """Breadth-first depth of each key node from `root` (unreachable: large)."""
    depth = np.full(len(g.key_nodes), 1 << 30)
    depth[root] = 0
    queue = deque([root])
    while queue:
        u = queue.popleft()
        for w in g.neighbours[u]:
            if depth[w] > depth[u] + 1:
                depth[w] = depth[u] + 1
                queue.append(w)
    return depth


def geometry_sort(a: CollapsedGraph, b: CollapsedGraph, solutions: list[Solution],
                  root_a: int | None = None, samples: int = 9) -> list[Solution]:
    """Step 6 of Algorithm 1 (GeometrySort): order solutions by the mean Euclidean distance
    between matched parts, after moving both skeletons' matched parts to a common centroid.

    The paper compares matched nodes; key nodes alone cannot tell left from right when the
    two scans bend opposite knees (the feet end up nearer their mirror images), so every
    matched branch is compared at `samples` points of equal normalised arc length, walked
    from the end nearer `root_a` (default A's central key node). No
    rotation is removed: both skeletons are in the rig's world frame, and removing it would
    let a 180° turn about the vertical swap left and right limbs.

    Solutions that pair fewer branches than others in the shortlist come after them: with a
    wide tolerance, a stick figure matched onto itself with one elbow bent by 90 degrees
    rated best, at 0.0 mm, the solution that leaves that arm unmatched."""
    depth_a = _depths(a, central_key_node(a) if root_a is None else root_a)
    t = np.linspace(0.0, 1.0, samples)
    # Poses move the far ends of limbs most; the parts next to a junction tell left from
    # right. Samples are weighted (1 − t)², t from the end nearer the root.
    w = (1.0 - t) ** 2 + 1e-3
    rated = []
    for s in solutions:
        pa, pb, ww = [], [], []
        for i, j in s.branch_pairs:
            ea = a.branches[i].ends
            flip = depth_a[ea[0]] > depth_a[ea[1]]
            start = ea[1] if flip else ea[0]
            pa.append(a.branch_points(i, t, reverse=flip))
            pb.append(b.branch_points(j, t, reverse=b.branches[j].ends[0] != s.assignment[start]))
            ww.append(w)
        if not pa:
            rated.append(Solution(s.assignment, s.branch_pairs, s.error, 0.0))
            continue
        pa, pb, ww = np.concatenate(pa), np.concatenate(pb), np.concatenate(ww)
        ca, cb = (ww[:, None] * pa).sum(0) / ww.sum(), (ww[:, None] * pb).sum(0) / ww.sum()
        g = float((ww * np.linalg.norm((pa - ca) - (pb - cb), axis=1)).sum() / ww.sum())
        rated.append(Solution(s.assignment, s.branch_pairs, s.error, g))
    # Topology decided the shortlist; geometry orders it among the solutions that pair the
    # most branches (a mean distance over fewer branches is no comparison: leaving out the
    # limb that moved most lowers it), topology breaks exact ties.
    return sorted(rated, key=lambda s: (-len(s.branch_pairs), round(s.geometry, 6), s.error))


def _solve(a: CollapsedGraph, root_a: int, b: CollapsedGraph, duplicates: set[int] = frozenset(),
           **options) -> tuple[list[Solution], int]:
    """Solutions of A onto B within the tolerance of the best, geometry-sorted, and the count
    of partial assignments visited; B's branches that end at a node of `duplicates` (original
    ids) are loose (`match_graphs`)."""
    loose = frozenset(j for j, br in enumerate(b.branches) if {br.path[0], br.path[-1]} & set(duplicates))
    solutions, visited = match_graphs(a, b, root_a, loose_b=loose, **options)
    return geometry_sort(a, b, solutions, root_a), visited


def match_skeletons(nodes_a: np.ndarray, edges_a: np.ndarray, nodes_b: np.ndarray,
                    edges_b: np.ndarray, *, length_weight: float = 0.5, tolerance: float = 1.0,
                    exhaustive: bool = False, junction_merge: float | None = 0.15,
                    detail: float | None = 0.08, break_cycles: bool = True,
                    max_visits: int | None = MAX_VISITS) -> Match:
    """Algorithm 1 (MatchSkeletons): match skeleton A onto skeleton B.

    Parameters
    ----------
    nodes_a, nodes_b : (N, 3) float ndarray
        Node positions, mm, both in the same (world) frame.
    edges_a, edges_b : (E, 2) int ndarray
        Undirected edges.
    length_weight, tolerance, exhaustive, max_visits
        See `match_graphs` (the budget holds for each of its calls; ``match.complete`` says
        whether every one finished).
    junction_merge : float or None
        First merge branch nodes joined by a branch shorter than this fraction of the larger
        skeleton's largest extent (`skeleton.branches.merge_junctions`: a junction that
        extraction split in one skeleton matches its single counterpart in the other). Node
        ids stay those of the inputs; a merged junction sits at ``match.a.nodes[id]``. None
        turns it off.
    detail : float or None
        Then leave out of the match the leaf branches shorter than this fraction of that
        extent that leave a branch node (`skeleton.branches.prune_detail`: fingers, which
        scans resolve differently, made the search explode). They stay unmatched; node ids
        are kept. The procedural humanoid's shortest limb, the head, is 15–20 % of the
        height. None turns it off.
    break_cycles : bool
        Break B's cycles into a tree where that matches A better (the issue's definition:
        one edge of the cycle broken by duplicating its node, `skeleton.branches.break_cycle`).
        A scan whose limbs touch (a hand resting on the hip) closes a loop the figure does not
        have: its arm joins the pelvis junction, so neither that junction nor the arm can take
        the image of the other pose's hand, and the arm matches nothing. Every way of breaking
        one cycle (each branch on it, at either end) is matched, and so is B as it is; of the
        solutions of all of them within `tolerance` of the least error, the geometrically
        closest wins (the rule `geometry_sort` applies to one graph's solutions), and the next
        cycle is broken the same way until none is left or leaving it whole matches best. The branch
        a cut leaves ends where the limb touched the body, so its length and node count are
        not rated (``loose_b`` of `match_graphs`): rated, the broken arm, which runs on from
        the hand to the pelvis, fitted the other arm of the reference better than the arm did
        in two of four scan sets at 10k points (nod, walk, wave, hand on hip), and the
        correct assignment, 6 points dearer, fell out of the shortlist along with the
        correctly sided legs. On the simulated humanoid's hand on hip (20k points, seeds 0-3)
        the arm broken off the pelvis rates 6.6-9.1 against the wave pose (nod and walk
        4.6-11.2), where the whole loop rated 26-30. The duplicates are appended to
        ``match.b.nodes`` and listed in ``match.twins``.

    Returns
    -------
    Match
        Solutions best first; ``match.node_pairs()`` gives the key-node pairs.
    """
    extent = max(float(np.ptp(np.asarray(n, float), axis=0).max()) for n in (nodes_a, nodes_b))
    if detail is not None:
        edges_a = prune_detail(nodes_a, edges_a, detail * extent)
        edges_b = prune_detail(nodes_b, edges_b, detail * extent)
    if junction_merge is not None:
        nodes_a, edges_a = merge_junctions(nodes_a, edges_a, junction_merge * extent)
        nodes_b, edges_b = merge_junctions(nodes_b, edges_b, junction_merge * extent)
    options = dict(length_weight=length_weight, tolerance=tolerance, exhaustive=exhaustive,
                   max_visits=max_visits)
    budget = _budget(max_visits, exhaustive)
    a = collapse(nodes_a, edges_a)
    root_a = central_key_node(a)
    b = collapse(nodes_b, edges_b)
    solutions, visited = _solve(a, root_a, b, **options)
    complete = visited <= budget
    twins: dict[int, int] = {}
    while break_cycles:
        candidates = [(b, np.asarray(nodes_b, float), np.asarray(edges_b, int), None, solutions)]
        for i in cycle_branches(b):
            for end in (0, 1):
                nb, eb, twin = break_cycle(nodes_b, edges_b, b, i, end)
                cut = collapse(nb, eb)
                sols, seen = _solve(a, root_a, cut, set(twins) | {twin[0]}, **options)
                visited += seen
                complete &= seen <= budget
                candidates.append((cut, nb, eb, twin, sols))
        if len(candidates) == 1:
            break
        least = min(s.error for c in candidates for s in c[4])
        within = [(s.geometry, s.error, k) for k, c in enumerate(candidates) for s in c[4]
                  if s.error <= least + tolerance]
        k = min(within)[2]
        b, nodes_b, edges_b, twin, solutions = candidates[k]
        solutions = [s for s in solutions if s.error <= least + tolerance]
        if twin is None:
            break
        twins[twin[0]] = twins.get(twin[1], twin[1])
    root_b = solutions[0].assignment[root_a]
    if root_b == UNMATCHED:
        root_b = central_key_node(b)
    return Match(a, b, solutions, root_a, root_b, visited, twins=twins, complete=complete)
