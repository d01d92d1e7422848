"""Topological branches and the collapsed skeleton graph (the preprocessing of Algorithm 1).

A *key node* is a node whose valence is not two: a leaf (valence 1) or a branch node
(valence > 2). A *topological branch* is the skeleton path between two key nodes through
nodes of valence two. Collapsing each branch into one edge that remembers the removed path's
length and node count turns a skeleton of hundreds of nodes into a small graph on which
matching is cheap (the paper's section 5.2 and Figure 3).

A cycle with no key node at all (a ring) keeps one arbitrary node as its key node, so every
skeleton collapses to a non-empty graph.

A cycle (a hand resting on a hip closes one) is broken into a tree as the issue defines it:
one edge of the cycle is broken by duplicating its node at the same position, the duplicate
keeping a pointer to its twin (`break_cycle`; `cycle_branches` lists where it may be broken).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Branch:
    """One topological branch of the original skeleton.

    Attributes
    ----------
    ends : (int, int)
        Indices into `CollapsedGraph.key_nodes` of the branch's two ends (equal for a loop).
    path : tuple of int
        Original node ids from the first end to the second, both included.
    length : float
        Length of the path along the skeleton, mm.
    """

    ends: tuple[int, int]
    path: tuple[int, ...]
    length: float

    @property
    def former_nodes(self) -> int:
        """Number of valence-two nodes the collapse removed from this branch."""
        return len(self.path) - 2


@dataclass(frozen=True)
class CollapsedGraph:
    """A skeleton with every topological branch collapsed into one edge.

    Attributes
    ----------
    key_nodes : (K,) int ndarray
        Original ids of the key nodes.
    xyz : (K, 3) float ndarray
        Their positions, mm.
    branches : list of Branch
        Edges of the collapsed graph; several may join the same two key nodes.
    neighbours : list of frozenset of int
        Key-node indices adjacent to each key node.
    valence : (K,) int ndarray
        Valence of each key node in the original skeleton.
    incident : list of tuple of int
        Indices into `branches` of the branches touching each key node.
    nodes : (N, 3) float ndarray
        Positions of all the original skeleton's nodes (branch paths index into it), mm.
    """

    key_nodes: np.ndarray
    xyz: np.ndarray
    branches: list[Branch]
    neighbours: list[frozenset[int]]
    valence: np.ndarray
    incident: list[tuple[int, ...]]
    nodes: np.ndarray

    def branch_points(self, i: int, t: np.ndarray, reverse: bool = False) -> np.ndarray:
        """Points at normalised arc positions `t` along branch `i` (from its second end
        when `reverse`), mm."""
        p = self.nodes[list(self.branches[i].path)]
        if reverse:
            p = p[::-1]
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        s = s / s[-1] if s[-1] > 0 else np.linspace(0.0, 1.0, len(p))
        return np.stack([np.interp(t, s, p[:, c]) for c in range(3)], axis=-1)

    @property
    def total_length(self) -> float:
        return float(sum(b.length for b in self.branches))

    def index_of(self, node_id: int) -> int:
        """Key-node index of original node `node_id` (ValueError if it is not a key node)."""
        hits = np.flatnonzero(self.key_nodes == node_id)
        if hits.size == 0:
            raise ValueError(f"node {node_id} is not a key node (its valence is two)")
        return int(hits[0])


def adjacency(n_nodes: int, edges: np.ndarray) -> list[list[int]]:
    """Neighbour lists of an undirected graph given as an (E, 2) edge array."""
    adj: list[list[int]] = [[] for _ in range(n_nodes)]
    for a, b in np.asarray(edges, int).reshape(-1, 2):
        adj[a].append(b)
        adj[b].append(a)
    return adj


def collapse(nodes: np.ndarray, edges: np.ndarray) -> CollapsedGraph:
    """Collapse every topological branch of a skeleton into one edge.

    Parameters
    ----------
    nodes : (N, 3) float ndarray
        Node positions, mm.
    edges : (E, 2) int ndarray
        Undirected edges; cycles allowed, self-edges and duplicates are not.

    Returns
    -------
    CollapsedGraph
    """
    nodes = np.asarray(nodes, float)
    edges = np.asarray(edges, int).reshape(-1, 2)
    if len(nodes) == 0:
        raise ValueError("cannot collapse an empty skeleton")
    if np.any(edges[:, 0] == edges[:, 1]):
        raise ValueError("skeleton has a self-edge")
    adj = adjacency(len(nodes), edges)
    valence = np.array([len(a) for a in adj])
    is_key = valence != 2
    if len(edges):
        is_key &= valence > 0  # nodes left without edges (merged away) are not part of it
    # A ring has no key node: promote one of its nodes per ring-only component.
    seen = np.zeros(len(nodes), bool)
    for start in range(len(nodes)):
        if seen[start]:
            continue
        comp, stack = [], [start]
        seen[start] = True
        while stack:
            u = stack.pop()
            comp.append(u)
            for w in adj[u]:
                if not seen[w]:
                    seen[w] = True
                    stack.append(w)
        if len(edges) and len(comp) == 1 and valence[comp[0]] == 0:
            continue  # a node merged away
        if not is_key[comp].any():
            is_key[min(comp)] = True
    key_nodes = np.flatnonzero(is_key)
    key_index = {int(k): i for i, k in enumerate(key_nodes)}

    branches: list[Branch] = []
    used_edges: set[tuple[int, int]] = set()
    for k in key_nodes:
        for first in adj[k]:
            if (min(k, first), max(k, first)) in used_edges:
                continue
            path, prev, cur = [int(k)], int(k), int(first)
            used_edges.add((min(prev, cur), max(prev, cur)))
            while not is_key[cur]:
                path.append(cur)
                nxt = adj[cur][0] if adj[cur][0] != prev else adj[cur][1]
                prev, cur = cur, nxt
                used_edges.add((min(prev, cur), max(prev, cur)))
            path.append(cur)
            p = nodes[path]
            length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
            branches.append(Branch((key_index[int(k)], key_index[cur]), tuple(path), length))

    neighbours: list[set[int]] = [set() for _ in key_nodes]
    incident: list[list[int]] = [[] for _ in key_nodes]
    for i, b in enumerate(branches):
        a, c = b.ends
        neighbours[a].add(c)
        neighbours[c].add(a)
        incident[a].append(i)
        if c != a:
            incident[c].append(i)
    return CollapsedGraph(key_nodes, nodes[key_nodes], branches,
                          [frozenset(s) for s in neighbours], valence[key_nodes],
                          [tuple(s) for s in incident], nodes)


def cycle_branches(graph: CollapsedGraph) -> list[int]:
    """Indices of the branches that lie on a cycle of the collapsed graph: a loop, a branch
    with a parallel one, or one whose ends stay connected without it (not a bridge)."""
    out = []
    for i, br in enumerate(graph.branches):
        u, v = br.ends
        if u == v:
            out.append(i)
            continue
        seen, stack = {u}, [u]
        while stack and v not in seen:
            x = stack.pop()
            for j in graph.incident[x]:
                if j == i:
                    continue
                a, b = graph.branches[j].ends
                y = b if a == x else a
                if y not in seen:
                    seen.add(y)
                    stack.append(y)
        if v in seen:
            out.append(i)
    return out


def break_cycle(nodes: np.ndarray, edges: np.ndarray, graph: CollapsedGraph, branch: int,
                end: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Break a cycle at one end of a branch that lies on it (see `cycle_branches`).

    The branch's edge at key node ``graph.branches[branch].ends[end]`` is detached from that
    node and attached to a duplicate of it at the same position, appended to the nodes: the
    branch now ends in a leaf there.

    Parameters
    ----------
    nodes : (N, 3) float ndarray
        Node positions of the skeleton `graph` was collapsed from, mm.
    edges : (E, 2) int ndarray
        Its edges.
    graph : CollapsedGraph
        ``collapse(nodes, edges)``.
    branch : int
        Index into ``graph.branches``.
    end : {0, 1}
        Which end of the branch is duplicated.

    Returns
    -------
    nodes : (N + 1, 3) float ndarray
    edges : (E, 2) int ndarray
    twin : (int, int)
        (id of the duplicate, id of the node it duplicates).
    """
    if end not in (0, 1):
        raise ValueError(f"end={end!r}: expected 0 or 1")
    if not 0 <= branch < len(graph.branches):
        raise ValueError(f"branch={branch}: the skeleton has {len(graph.branches)} branches")
    path = graph.branches[branch].path
    key, inner = (path[0], path[1]) if end == 0 else (path[-1], path[-2])
    edges = np.asarray(edges, int).reshape(-1, 2).copy()
    hit = np.flatnonzero(((edges[:, 0] == key) & (edges[:, 1] == inner))
                         | ((edges[:, 0] == inner) & (edges[:, 1] == key)))
    if hit.size != 1:
        raise ValueError(f"branch {branch}: no single edge {key}-{inner} in the skeleton")
    dup = len(nodes)
    edges[hit[0]] = (dup, inner)
    return np.vstack([np.asarray(nodes, float), np.asarray(nodes, float)[key]]), edges, (dup, int(key))


def central_key_node(graph: CollapsedGraph) -> int:
    """The most central branch node: least eccentricity (longest distance along branches to
    any key node), ties broken by the smaller sum of distances. Used as the matching root,
    so that two skeletons of one figure choose corresponding roots. Falls back on all key
    nodes when there is no branch node (a single path or ring)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    k = len(graph.key_nodes)
    if k == 1:
        return 0
    rows = [b.ends[0] for b in graph.branches] + [b.ends[1] for b in graph.branches]
    cols = [b.ends[1] for b in graph.branches] + [b.ends[0] for b in graph.branches]
    w = [max(b.length, 1e-9) for b in graph.branches] * 2
    dist = shortest_path(coo_matrix((w, (rows, cols)), shape=(k, k)).tocsr(), directed=False)
    dist[~np.isfinite(dist)] = 0.0  # other components do not decide centrality
    candidates = np.flatnonzero(graph.valence > 2)
    if candidates.size == 0:
        candidates = np.arange(k)
    ecc, total = dist[candidates].max(axis=1), dist[candidates].sum(axis=1)
    order = np.lexsort((total, ecc))
    return int(candidates[order[0]])


def merge_junctions(nodes: np.ndarray, edges: np.ndarray, max_length: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge branch nodes joined by a topological branch shorter than `max_length` (mm).

    Curve-skeleton extraction often splits one junction into two close ones (the chest, where
    both arms and the neck leave the spine, becomes two valence-3 nodes a few centimetres
    apart in one pose and one valence-4 node in another). Matching requires equal or higher
    valence, so such a pair would never match its single counterpart. Each short
    junction-to-junction path, shortest first, is contracted into its first node, moved to
    the path's centroid. Node ids are kept: the other nodes of the path are left without
    edges, and `collapse` ignores such nodes.
    """
    nodes = np.asarray(nodes, float).copy()
    edges = np.asarray(edges, int).reshape(-1, 2)
    while True:
        g = collapse(nodes, edges)
        short = [b for b in g.branches if b.ends[0] != b.ends[1] and b.length < max_length
                 and g.valence[b.ends[0]] > 2 and g.valence[b.ends[1]] > 2]
        if not short:
            return nodes, edges
        b = min(short, key=lambda x: x.length)
        group = np.array(b.path)
        nodes[group[0]] = nodes[group].mean(axis=0)
        remap = np.arange(len(nodes))
        remap[group] = group[0]
        e = remap[edges]
        edges = np.unique(np.sort(e[e[:, 0] != e[:, 1]], axis=1), axis=0)


def prune_detail(nodes: np.ndarray, edges: np.ndarray, max_length: float) -> np.ndarray:
    """Edges without the leaf branches shorter than `max_length` (mm) that leave a branch node.

    The matching compares limbs; details at their ends are resolved differently from scan to
    scan. The fingers of a scanned hand (TOSCA's david, 20k points) come out as 5 leaf
    branches in one pose and 4 in the next, of near-equal lengths: the hand junctions then
    differ in valence, cannot match (CanMatch), and the backtracking tries every way of
    pairing fingers and leaving them out (david0 onto david6: over 120 s; a stick humanoid
    with five fingers a hand against one with four: 74 s, 5.6 million partial assignments).
    Each removed branch is one pass over the skeleton's leaves (a hand whose fingers go
    becomes the arm's end; no second pass eats into the arm). Node ids are kept: the
    branch's nodes are left without edges, which `collapse` ignores.
    """
    edges = np.asarray(edges, int).reshape(-1, 2)
    if len(edges) == 0:
        return edges
    g = collapse(nodes, edges)
    drop: set[tuple[int, int]] = set()
    for br in g.branches:
        u, v = br.ends
        valences = (g.valence[u], g.valence[v])
        if br.length < max_length and min(valences) == 1 and max(valences) > 2:
            drop.update((min(p, q), max(p, q)) for p, q in zip(br.path[:-1], br.path[1:]))
    if not drop:
        return edges
    keep = np.array([(min(p, q), max(p, q)) not in drop for p, q in edges.tolist()], bool)
    return edges[keep]
