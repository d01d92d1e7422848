"""The `Skeleton` data model and its ``scanrig.skeleton/v1`` JSON form.

A skeleton is an undirected graph embedded in 3D (millimetres, world frame): nodes,
edges, a root node, and for each node the indices of the input points it stands for and a
local radius, so later stages can go back to the surface. Cycles are allowed (a handle of
the shape); the paper's tree view with duplicated cycle nodes (section 5.1) is built on
top of this by the matching stage.

File format::

    {"format": "scanrig.skeleton/v1", "units": "mm", "root": 0,
     "nodes": [{"id": 0, "xyz": [x, y, z], "radius": r, "points": [i, ...]}, ...],
     "edges": [[0, 1], ...]}

Node ids must be 0..N-1 (any order in the file); ``radius`` and ``points`` are optional.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from skeleton.errors import FormatError

FORMAT = "scanrig.skeleton/v1"


@dataclass
class Skeleton:
    """A curve skeleton.

    Attributes
    ----------
    nodes : (N, 3) float64, mm
    edges : (E, 2) int64, undirected, i != j, no duplicates
    root : int, index of the root node (0 when N == 0)
    points : list of N int64 arrays, ids of the input points each node stands for
    radii : (N,) float64, mm, local radius of the shape at each node (NaN when unknown)
    """

    nodes: np.ndarray
    edges: np.ndarray
    root: int = 0
    points: list[np.ndarray] = field(default_factory=list)
    radii: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.nodes = np.asarray(self.nodes, np.float64).reshape(-1, 3)
        self.edges = np.asarray(self.edges, np.int64).reshape(-1, 2)
        n = len(self.nodes)
        if not self.points:
            self.points = [np.zeros(0, np.int64) for _ in range(n)]
        self.points = [np.asarray(p, np.int64).ravel() for p in self.points]
        self.radii = (np.full(n, np.nan) if self.radii is None
                      else np.asarray(self.radii, np.float64).ravel())
        self.validate()

    # -- checks ---------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise FormatError naming the first inconsistency."""
        n = len(self.nodes)
        if not np.isfinite(self.nodes).all():
            raise FormatError("skeleton: node coordinates must be finite")
        if len(self.points) != n:
            raise FormatError(f"skeleton: {len(self.points)} point lists for {n} nodes")
        if len(self.radii) != n:
            raise FormatError(f"skeleton: {len(self.radii)} radii for {n} nodes")
        if len(self.edges):
            if self.edges.min() < 0 or self.edges.max() >= n:
                bad = int(np.nonzero((self.edges < 0).any(1) | (self.edges >= n).any(1))[0][0])
                raise FormatError(f"skeleton: edge {bad} {self.edges[bad].tolist()} names a node outside 0..{n - 1}")
            loops = np.nonzero(self.edges[:, 0] == self.edges[:, 1])[0]
            if len(loops):
                raise FormatError(f"skeleton: edge {int(loops[0])} joins node {int(self.edges[loops[0], 0])} to itself")
            key = np.sort(self.edges, 1)
            if len(np.unique(key, axis=0)) != len(key):
                raise FormatError("skeleton: duplicate edges")
        if n and not 0 <= self.root < n:
            raise FormatError(f"skeleton: root {self.root} is not a node (0..{n - 1})")

    # -- topology -------------------------------------------------------------------------
    def adjacency(self) -> sp.csr_matrix:
        """(N, N) symmetric 0/1 adjacency matrix."""
        n = len(self.nodes)
        e = self.edges
        return sp.csr_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                             shape=(n, n))

    def degrees(self) -> np.ndarray:
        """(N,) int64 valence of every node."""
        return np.bincount(self.edges.ravel(), minlength=len(self.nodes)).astype(np.int64)

    def ends(self) -> np.ndarray:
        """Indices of the end nodes (valence 1)."""
        return np.nonzero(self.degrees() == 1)[0]

    def branch_nodes(self) -> np.ndarray:
        """Indices of the branch nodes (valence > 2, paper section 5.1)."""
        return np.nonzero(self.degrees() > 2)[0]

    def component_count(self) -> int:
        """Number of connected components (isolated nodes count)."""
        if len(self.nodes) == 0:
            return 0
        return int(connected_components(self.adjacency(), directed=False)[0])

    def cycle_count(self) -> int:
        """Number of independent cycles (cyclomatic number E − N + C)."""
        return int(len(self.edges) - len(self.nodes) + self.component_count())

    def edge_lengths(self) -> np.ndarray:
        """(E,) float64 edge lengths, mm."""
        return np.linalg.norm(self.nodes[self.edges[:, 0]] - self.nodes[self.edges[:, 1]], axis=1)

    # -- file form ------------------------------------------------------------------------
    def to_json(self) -> dict:
        """The ``scanrig.skeleton/v1`` document as a dict."""
        nodes = []
        for i in range(len(self.nodes)):
            node = {"id": i, "xyz": [float(v) for v in self.nodes[i]]}
            if np.isfinite(self.radii[i]):
                node["radius"] = float(self.radii[i])
            node["points"] = [int(v) for v in self.points[i]]
            nodes.append(node)
        return {"format": FORMAT, "units": "mm", "root": int(self.root), "nodes": nodes,
                "edges": [[int(a), int(b)] for a, b in self.edges]}

    def save(self, path: str | Path) -> None:
        """Write the skeleton as ``scanrig.skeleton/v1`` JSON."""
        Path(path).write_text(json.dumps(self.to_json()))

    @classmethod
    def from_json(cls, doc: object, source: str = "skeleton") -> "Skeleton":
        """Build a skeleton from a parsed ``scanrig.skeleton/v1`` document."""
        if not isinstance(doc, dict):
            raise FormatError(f"{source}: top level must be a JSON object")
        if doc.get("format") != FORMAT:
            raise FormatError(f"{source}: format is {doc.get('format')!r}, expected {FORMAT!r}")
        if doc.get("units") != "mm":
            raise FormatError(f"{source}: units is {doc.get('units')!r}, expected 'mm'")
        raw = doc.get("nodes")
        if not isinstance(raw, list):
            raise FormatError(f"{source}: 'nodes' must be a list")
        n = len(raw)
        xyz = np.zeros((n, 3))
        radii = np.full(n, np.nan)
        points: list[np.ndarray] = [np.zeros(0, np.int64)] * n
        seen = np.zeros(n, bool)
        for k, node in enumerate(raw):
            where = f"{source}: nodes[{k}]"
            if not isinstance(node, dict):
                raise FormatError(f"{where}: must be an object")
            i = node.get("id")
            if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < n:
                raise FormatError(f"{where}: id {i!r} must be an integer in 0..{n - 1}")
            if seen[i]:
                raise FormatError(f"{where}: id {i} appears twice")
            seen[i] = True
            p = node.get("xyz")
            if (not isinstance(p, list) or len(p) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)):
                raise FormatError(f"{where}: 'xyz' must be a list of 3 numbers")
            xyz[i] = p
            if "radius" in node:
                r = node["radius"]
                if not isinstance(r, (int, float)) or isinstance(r, bool) or not r >= 0:
                    raise FormatError(f"{where}: 'radius' must be a non-negative number")
                radii[i] = r
            if "points" in node:
                ids = node["points"]
                if not isinstance(ids, list) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                        and v >= 0 for v in ids):
                    raise FormatError(f"{where}: 'points' must be a list of non-negative integers")
                points[i] = np.asarray(ids, np.int64)
        edges = doc.get("edges", [])
        if not isinstance(edges, list) or not all(
                isinstance(e, list) and len(e) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in e)
                for e in edges):
            raise FormatError(f"{source}: 'edges' must be a list of [int, int] pairs")
        root = doc.get("root", 0)
        if not isinstance(root, int) or isinstance(root, bool):
            raise FormatError(f"{source}: 'root' must be an integer")
        try:
            return cls(nodes=xyz, edges=np.asarray(edges, np.int64).reshape(-1, 2), root=root,
                       points=points, radii=radii)
        except FormatError as exc:
            raise FormatError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> "Skeleton":
        """Read a ``scanrig.skeleton/v1`` JSON file."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise FormatError(f"{path}: not valid JSON: {exc}") from None
        return cls.from_json(doc, source=str(path))
