"""Helper points that fill the holes of a scanned surface before it is skeletonised.

A hole in the scan (a patch of the surface with no points) lets the Laplacian contraction
pull the points round its rim apart, and a hole across a limb cuts the cloud in pieces.
`fill_points` closes the surface once, before the neighbourhoods:

1. hole probes (`hole_probes`): from every point, `HOLE_SPACINGS` mean point spacings along
   eight directions of its tangent plane; a probe farther than that less one spacing from
   every input point, and on the plane of its nearest points, is the centre of an empty disc
   of the surface too wide to be a gap between samples (on a uniform sample of 20k points
   the widest empty disc is about 3.6 spacings in radius). Fewer than `PROBE_MIN` probes, no
   hole: the cloud is returned unfilled and the skeleton is the one
   without this step;
2. a screened Poisson surface (Kazhdan & Hoppe 2013, open3d) of the cloud with its normals
   oriented over the tangent-plane graph (`_orient`);
3. of its vertices, those farther than `GAP_SPACINGS` local spacings (`local_spacing`:
   the spacing of the input points around each vertex, so that the sparse parts of an
   unevenly sampled surface are no holes) from every input point, in the connected parts
   of the mesh (over its edges between such vertices) that reach `HOLE_SPACINGS` local
   spacings from it: the patches that close a hole, not the gaps between samples; their
   triangles resampled at the cloud's density (`_resample`).

Local spacing (`local_spacing`) in place of the mean spacing in step 3, bench seeds 43-51
(63 clouds with 10 % missing) against the skeletons without the fill: topology 55 -> 60,
node p95 60 -> 62, junctions within 2 % 34 -> 43, ends within 2 % 49 -> 51; against the
fill in mean spacings (seeds 43-48): topology 40 -> 39 (crouch s47 loses its head's end:
the 22 fill points that differ lie at patch margins, none near the head), p95 40 -> 41,
junctions 28 and node mean unchanged, ends 36 -> 35.

Measured (20k points, bench seeds 34-42, the 63 clouds with 10 % missing, against the
skeletons without the fill): topology 58 -> 62, node p95 59 -> 61, junctions within 2 % 32
-> 43, ends within 2 % 47 -> 55, node mean 63 unchanged. Octree depth 6 (p95 59 -> 55, ends
-> 50) and depth 8 unresampled (its vertices 4 times the cloud's density: topology -> 60,
p95 -> 59) did less. Cost: about 2 s per holes cloud on a shared machine (normals and
probes 0.3 s, orientation 0.2 s, Poisson the rest); a cloud with fewer than `PROBE_MIN`
probes (every clean and noisy bench cloud of seeds 34-42) pays only the probes.

The fill points are helpers only: the caller skeletonises them with the cloud, but no
skeleton node lists them among its points.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from skeleton.neighbourhood import tangent_frames

#: A Poisson vertex farther than this many local point spacings (`local_spacing`) from
#: every input point lies in a hole (if its part of the mesh reaches `HOLE_SPACINGS`).
GAP_SPACINGS = 2.5

#: Radius of the empty disc that makes a hole: in mean point spacings for the probes, in
#: local spacings for the Poisson vertices.
HOLE_SPACINGS = 6.0

#: Directions of the probes in each point's tangent plane.
PROBE_DIRECTIONS = 8

#: Fewest probes that make a hole: the rim of an empty disc `HOLE_SPACINGS` spacings wide
#: gives dozens (bench clouds with 10 % missing, seeds 1-2 and 34-42: 32-92 per cloud); the
#: noisy ones of 34-42 give 0-4, the clean ones none.
PROBE_MIN = 8

#: Largest distance of a probe from the plane of its nearest points, in spacings.
PROBE_PLANE = 0.5

#: Octree depth of the Poisson surface (its cells 1/64 of the cloud's extent; the fill is
#: resampled to the cloud's density, `_resample`).
POISSON_DEPTH = 7

#: Edge of the fill's triangular grid, in mean point spacings: a uniform random sample whose
#: mean nearest-neighbour distance is s has 1 / (4 s²) points per unit area, a triangular
#: grid of edge g has 2 / (√3 g²), equal at g = √(8 / √3) s = 2.15 s.
GRID_SPACINGS = 2.15

#: Input points whose mean nearest-neighbour distance is the local spacing (`local_spacing`):
#: at the points of a uniform sample (rest, 20k, seed 40) 64 of them put it at 0.85-1.15 of
#: the mean spacing (5th to 95th percentile), 16 at 0.72-1.29 (and with 10 % missing put a
#: fill point outside the holes).
LOCAL_NEIGHBOURS = 64

#: Neighbours of the normal estimate and of the orientation graph.
NORMAL_NEIGHBOURS = 16


def fill_points(points: np.ndarray) -> np.ndarray:
    """Points on the closed surface of `points` ((n, 3) float64, mm) where the cloud has
    holes: (m, 3) float64, mm, same frame; empty when no hole is found. The probes' distances
    are in units of the mean distance from a point to its nearest neighbour (the spacing),
    the Poisson vertices' in units of the local spacing around each (`local_spacing`)."""
    centred = points - points.mean(0)
    extent = np.linalg.svd(centred, compute_uv=False)
    if extent[1] <= 1e-9 * extent[0]:
        return np.empty((0, 3))  # collinear: no surface, no hole
    tree = cKDTree(points)
    gaps = tree.query(points, 2)[0][:, 1]
    spacing = float(gaps.mean())
    neighbours, normals, frames = _plane_frames(points, tree, NORMAL_NEIGHBOURS)
    if len(hole_probes(points, frames, tree, spacing)) < PROBE_MIN:
        return np.empty((0, 3))
    verts, tris = _poisson(points, _orient(points, neighbours, normals))
    dist = tree.query(verts)[0]
    keep = _deep_parts(tris, dist / local_spacing(verts, tree, gaps))
    return _resample(verts, tris[keep[tris].all(axis=1)], spacing)


def local_spacing(at: np.ndarray, tree: cKDTree, gaps: np.ndarray) -> np.ndarray:
    """(m,) mm: the mean nearest-neighbour distance (`gaps` (n,) mm, of the points in `tree`)
    of the `LOCAL_NEIGHBOURS` input points nearest each position of `at` (m, 3) mm. A mesh's
    vertices are not a uniform sample (TOSCA's, 20k of them: nearest-neighbour distances
    0.13-1.28 mm from the 5th to the 95th percentile in dog0): in units of the mean spacing
    the Poisson surface between its sparse vertices was "deep" in a hole; in the local unit
    the fill of the four david poses goes from 7981-15972 points to 2065-5406, of the four
    victoria poses from 461-5605 to 95-3443 (an ellipsoid sampled 0.18-2.71 of the mean
    spacing apart, no hole: 700 fill points to none, tests/test_skeleton_holes.py)."""
    return gaps[tree.query(at, LOCAL_NEIGHBOURS)[1]].mean(axis=1)


def hole_probes(points: np.ndarray, frames: np.ndarray, tree: cKDTree, spacing: float) -> np.ndarray:
    """Probe positions (h, 3) mm that lie in holes: `HOLE_SPACINGS` spacings from a point along
    a direction of its tangent plane (`frames` (n, 2, 3): two unit tangents per point),
    farther than that less one spacing from every point, and on the surface: within
    `PROBE_PLANE` spacings of the plane of its `NORMAL_NEIGHBOURS` nearest points. A probe
    that is empty only because it left the surface (a tangent plane tilted by noise, or
    running past a thin part) is none. Bench clouds of seeds 1-2 (42): empty probes clean
    0-16 per cloud, with 0.3 % noise 12-243, with 10 % missing 270-739; of them on the
    surface 0, 0-1 and 37-92."""
    angles = np.linspace(0.0, 2 * np.pi, PROBE_DIRECTIONS, endpoint=False)
    dirs = np.cos(angles)[None, :, None] * frames[:, None, 0] + np.sin(angles)[None, :, None] * frames[:, None, 1]
    probes = (points[:, None, :] + HOLE_SPACINGS * spacing * dirs).reshape(-1, 3)
    probes = probes[tree.query(probes, distance_upper_bound=(HOLE_SPACINGS - 1.0) * spacing)[0] == np.inf]
    if len(probes) == 0:
        return probes
    near = points[tree.query(probes, NORMAL_NEIGHBOURS)[1]]
    centre = near.mean(1)
    q = near - centre[:, None]
    normal = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))[1][:, :, 0]
    return probes[np.abs(np.einsum("ij,ij->i", probes - centre, normal)) < PROBE_PLANE * spacing]


def oriented_normals(points: np.ndarray, tree: cKDTree, k: int = NORMAL_NEIGHBOURS
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (n, 3) of `points`, oriented consistently (Hoppe 1992) and outward, and
    the two unit tangents (n, 2, 3) of each point's plane (`_plane_frames`, `_orient`)."""
    neighbours, normals, frames = _plane_frames(points, tree, k)
    return _orient(points, neighbours, normals), frames


def _plane_frames(points: np.ndarray, tree: cKDTree, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k nearest neighbours (n, k + 1) of each point (itself first; `points` hold no
    duplicates), and by PCA of them (`neighbourhood.tangent_frames`) its unit normal (n, 3),
    sign arbitrary, and two unit tangents (n, 2, 3)."""
    nb = tree.query(points, k + 1)[1]
    frames = tangent_frames(points, nb[:, 1:])
    return nb, frames[:, 2], frames[:, :2]


def _orient(points: np.ndarray, nb: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """`normals` (n, 3) with signs propagated over the minimum spanning tree of the k-NN
    graph (`nb` (n, k + 1)) weighted 1 − |n_i · n_j|, and each connected component of that
    graph turned outward as a whole (most normals pointing away from its own centroid).
    Per component: a limb that a hole cut off the body is a graph of its own, and one sign
    for the whole cloud (open3d's orient_normals_consistent_tangent_plane, then a flip) left
    such an arm inside out (rest, 10 % missing, seed 40: its Poisson surface a sheet up to
    20 mm off the body, 1633 vertices outside every hole)."""
    n, k = len(points), nb.shape[1] - 1
    rows, cols = np.repeat(np.arange(n), k), nb[:, 1:].ravel()
    weight = 1.0 + 1e-9 - np.abs(np.einsum("ij,ij->i", normals[rows], normals[cols]))
    graph = sp.csr_matrix((weight, (rows, cols)), shape=(n, n))
    tree_graph = minimum_spanning_tree(graph.maximum(graph.T))
    tree_graph = tree_graph.maximum(tree_graph.T)
    n_comp, comp = connected_components(tree_graph, directed=False)
    sign = np.ones(n)
    for c in range(n_comp):
        order, pred = breadth_first_order(tree_graph, int(np.argmax(comp == c)), directed=False)
        child = order[1:]
        step = np.where(np.einsum("ij,ij->i", normals[child], normals[pred[child]]) >= 0, 1.0, -1.0)
        for i, parent, s in zip(child.tolist(), pred[child].tolist(), step.tolist()):
            sign[i] = sign[parent] * s
        out = np.einsum("ij,ij->i", normals[order] * sign[order, None], points[order] - points[order].mean(0))
        if np.sum(out > 0) < 0.5 * len(order):
            sign[order] = -sign[order]
    return normals * sign[:, None]


def _poisson(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) mm and triangles (T, 3) of the screened Poisson surface of `points`."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    # One thread: on more, two meshes of one cloud differ.
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=POISSON_DEPTH, n_threads=1)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def _resample(verts: np.ndarray, tris: np.ndarray, spacing: float) -> np.ndarray:
    """Points (m, 3) mm on the triangles `tris` of `verts` at about the cloud's density: the
    nodes of a regular barycentric grid of each triangle, m steps a side with m the mean edge
    length over `GRID_SPACINGS` spacings (rounded, at least 1), shared nodes once."""
    if len(tris) == 0:
        return np.empty((0, 3))
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    edge = float(np.mean(np.linalg.norm(np.vstack([b - a, c - b, a - c]), axis=1)))
    steps = max(1, int(round(edge / (GRID_SPACINGS * spacing))))
    grid = np.array([(i, j, steps - i - j) for i in range(steps + 1) for j in range(steps + 1 - i)], float) / steps
    pts = np.einsum("gk,tkd->tgd", grid, np.stack([a, b, c], axis=1)).reshape(-1, 3)
    return np.unique(np.round(pts, 6), axis=0)


def _deep_parts(tris: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(V,) bool: the vertices farther than `GAP_SPACINGS` from the cloud (`depth` (V,): their
    distance in local spacings) whose connected part of the mesh (over edges between such
    vertices) has a vertex farther than `HOLE_SPACINGS`: a hole, not a gap between samples."""
    far = depth > GAP_SPACINGS
    e = np.vstack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    e = e[far[e[:, 0]] & far[e[:, 1]]]
    nv = len(depth)
    _, part = connected_components(sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv)),
                                   directed=False)
    deep = np.zeros(part.max() + 1, bool)
    deep[part[depth > HOLE_SPACINGS]] = True
    return far & deep[part]
