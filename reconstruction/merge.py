"""Multi-view merge: partial clouds into one cloud of the object in the marker-field frame.

Steps (`merge_views`):

1. Each view's camera-frame cloud goes into the world (marker-field) frame by its pose prior:
   the marker-field pose where the field was seen, else the encoders'
   (`reconstruction.view_pose`).
2. The table (and the marker field printed on it) is removed: points below the known table
   top z = 0 plus a margin, and points near the plane RANSAC finds there
   (``segment_plane``) when it is close to horizontal and to z = 0 (a slightly tilted or
   offset table of a real rig).
3. ICP refinement: point-to-plane ICP (open3d ``registration_icp``) between each pair of
   views that overlap under the priors, coarse to fine; then a multiway pose graph (open3d
   ``PoseGraph`` + ``global_optimization``, Levenberg–Marquardt with line processes that
   prune inconsistent pairs) over one node per view plus a fixed anchor node, the world. Each
   view is tied to the anchor by an edge of its prior's information (encoders or marker pose
   uncertainty), so ICP aligns the views with each other while the marker / encoder frame
   holds the whole: the cloud cannot drift or turn as a body.
4. Fusion: the corrected views are concatenated, fused per voxel (quality- and
   incidence-weighted mean of positions, colours and of the normals, which each view
   orients towards its own sensor, hence outwards); statistical outliers and small pieces
   apart from the object (the table's rim) are removed.
5. Output: ``cloud.ply`` (points, normals, 8-bit colours and per-point ``quality`` and
   ``support`` attributes, mm, world = object frame), a PNG preview, optionally a Poisson mesh.

References
----------
Y. Chen, G. Medioni, "Object modelling by registration of multiple range images", 1992
(point-to-plane ICP). S. Choi, Q.-Y. Zhou, V. Koltun, "Robust reconstruction of indoor
scenes", CVPR 2015 (pose graph with line processes, as in open3d's multiway registration).
"""
from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from reconstruction.errors import ReconstructionError
from reconstruction.triangulate import TriangulatedCloud
from reconstruction.view_pose import ViewPose


class MergeError(ReconstructionError, ValueError):
    """The views cannot be merged (none done, no points left, bad options)."""


@dataclass(frozen=True)
class MergeOptions:
    """How views are merged (mm, degrees where named).

    Attributes
    ----------
    table_margin_mm : float
        Points below this height above the table plane are the table (or the markers).
    icp : bool
        Refine the poses by ICP + pose graph; False merges on the priors alone.
    icp_voxel_mm : float
        Voxel of the clouds ICP works on.
    icp_distances_mm : tuple of float
        Correspondence distances of the coarse-to-fine ICP passes.
    icp_iterations, icp_tolerance
        Per pass: most iterations, and the relative change of fitness and RMSE that ends it.
    min_overlap : float
        Fraction of a view's points (on a grid of twice `icp_voxel_mm`) within twice the
        last ICP distance of another view's (under the priors) for the pair to be registered.
    max_pairs_per_view : int
        Keep only each view's best-overlapping partners.
    encoder_sigma_deg, encoder_sigma_mm : float
        Uncertainty of an encoder pose (rotation about each world axis, camera centre along
        each), for its prior edge; a marker pose brings its own covariance.
    fuse_voxel_mm : float
        Voxel of the fusion; 0 keeps every point.
    outlier_neighbours, outlier_std_ratio
        Statistical outlier removal (`remove_outliers`): a point whose mean distance to its
        `outlier_neighbours` nearest points exceeds the median of those distances by more
        than `outlier_std_ratio` robust standard deviations (1.4826 x their MAD) is dropped.
    min_component_fraction, component_voxel_mm : float
        Pieces of the cloud not connected to the rest on a grid of `component_voxel_mm`
        and holding less than this fraction of the points are dropped (the table's rim).
    poisson_depth : int or None
        Octree depth of a Poisson mesh (``mesh.ply``); None for no mesh.
    """

    table_margin_mm: float = 1.0
    icp: bool = True
    icp_voxel_mm: float = 1.5
    icp_distances_mm: tuple[float, ...] = (3.0, 1.5)
    icp_iterations: int = 30
    icp_tolerance: float = 1e-4
    min_overlap: float = 0.1
    max_pairs_per_view: int = 4
    encoder_sigma_deg: float = 0.1
    encoder_sigma_mm: float = 0.5
    fuse_voxel_mm: float = 0.5
    outlier_neighbours: int = 20
    outlier_std_ratio: float = 8.0
    min_component_fraction: float = 0.01
    component_voxel_mm: float = 3.0
    poisson_depth: int | None = None

    def __post_init__(self) -> None:
        if not self.icp_distances_mm or any(d <= 0 for d in self.icp_distances_mm):
            raise MergeError(f"icp_distances_mm {self.icp_distances_mm} must be positive distances")
        for name in ("icp_voxel_mm", "encoder_sigma_deg", "encoder_sigma_mm"):
            if not getattr(self, name) > 0:
                raise MergeError(f"{name} = {getattr(self, name)} must be > 0")
        if self.fuse_voxel_mm < 0:
            raise MergeError(f"fuse_voxel_mm = {self.fuse_voxel_mm} must be >= 0")


@dataclass
class MergedCloud:
    """The merged cloud, world (object) frame, mm.

    Attributes
    ----------
    points, normals : (N, 3) float64
        Normals unit and outward.
    colours : (N, 3) float32 in [0, 1]
    quality : (N,) float32
        Weighted mean decoder quality of the points fused into each.
    support : (N,) int32
        How many view points were fused into each.
    """

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    quality: np.ndarray
    support: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    def save_ply(self, path: str | Path) -> Path:
        """Binary PLY with x y z, nx ny nz, 8-bit red green blue, float quality, int support."""
        import open3d as o3d

        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(self.points, np.float64)))
        pc.point.normals = o3d.core.Tensor(np.ascontiguousarray(self.normals, np.float64))
        pc.point.colors = o3d.core.Tensor(np.clip(np.rint(self.colours * 255), 0, 255).astype(np.uint8))
        pc.point.quality = o3d.core.Tensor(self.quality.astype(np.float32).reshape(-1, 1))
        pc.point.support = o3d.core.Tensor(self.support.astype(np.int32).reshape(-1, 1))
        path = Path(path)
        if not o3d.t.io.write_point_cloud(str(path), pc, write_ascii=False):
            raise MergeError(f"{path}: could not write the merged cloud")
        return path

    def to_open3d(self):
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        pcd.normals = o3d.utility.Vector3dVector(self.normals)
        pcd.colors = o3d.utility.Vector3dVector(self.colours.astype(np.float64))
        return pcd


@dataclass
class MergeResult:
    """What `merge_views` made and how.

    Attributes
    ----------
    cloud : MergedCloud
    world_from_camera : list of (4, 4) float64
        Each view's refined pose (the prior when ICP is off).
    corrections : list of dict
        Per view: rotation (degrees) and translation (mm) of the refinement.
    pairs : list of dict
        Registered pairs: views, overlap, ICP fitness and inlier RMSE (mm), kept by the graph.
    timings_s : dict
    """

    cloud: MergedCloud
    world_from_camera: list[np.ndarray]
    corrections: list[dict[str, float]]
    pairs: list[dict[str, Any]] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)


# -- reproducibility --------------------------------------------------------------------------

_SERIAL_LOCK = threading.RLock()


@contextmanager
def serial_open3d() -> Iterator[None]:
    """Run open3d on one thread inside the block, so that its results are the same to the bit.

    open3d (0.20, TBB) sums its parallel reductions in the order its threads finish (ICP's
    normal equations: the same pair registered 20 times on 2 cores gave transforms up to
    6e-15 apart in 9 of them) and its RANSAC threads draw from one shared generator
    (``segment_plane`` with a fixed seed found a view's table plane 0.03-0.1 mm off in 37
    of 100 calls), so two merges of one session kept different table points and differed
    by up to 0.03 mm in pose. On one thread both are the same every call.

    The limit is process-wide (``o3d.utility.set_max_threads``): open3d calls of other
    threads also run on one thread meanwhile; the lock keeps two merges from lifting each
    other's limit. The previous limit is restored on exit. Also a decorator
    (``@serial_open3d()``)."""
    import open3d as o3d

    with _SERIAL_LOCK:
        before = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(1)
        try:
            yield
        finally:
            o3d.utility.set_max_threads(before)


# -- table ----------------------------------------------------------------------------------

def remove_table(cloud: TriangulatedCloud, margin_mm: float, plane: np.ndarray | None = None
                 ) -> TriangulatedCloud:
    """Points of a world-frame cloud more than `margin_mm` above the table plane
    (``plane = (a, b, c, d)``, unit normal up, default z = 0)."""
    plane = np.array([0.0, 0.0, 1.0, 0.0]) if plane is None else plane
    height = cloud.points @ plane[:3] + plane[3]
    return _subset(cloud, height > margin_mm)


@serial_open3d()
def find_table_plane(points: np.ndarray, *, band_mm: float = 5.0, max_tilt_deg: float = 3.0,
                     distance_mm: float = 0.3, seed: int = 0) -> np.ndarray:
    """The table plane (a, b, c, d), normal up, from world points near z = 0 (RANSAC).

    Falls back on z = 0 when too few points lie in the band or the plane found is tilted
    more than `max_tilt_deg` or lies off z = 0 by more than `band_mm` (it is then not the
    table)."""
    import open3d as o3d

    z0 = np.array([0.0, 0.0, 1.0, 0.0])
    near = points[np.abs(points[:, 2]) < band_mm]
    if len(near) < 500:
        return z0
    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near))
    model, inliers = pcd.segment_plane(distance_mm, 3, 200)
    p = np.asarray(model, np.float64)
    p /= np.linalg.norm(p[:3])
    if p[2] < 0:
        p = -p
    if np.degrees(np.arccos(min(1.0, p[2]))) > max_tilt_deg or abs(p[3]) > band_mm \
            or len(inliers) < 0.3 * len(near):
        return z0
    return p


def _subset(c: TriangulatedCloud, keep: np.ndarray) -> TriangulatedCloud:
    return TriangulatedCloud(c.points[keep], c.normals[keep], c.colours[keep], c.quality[keep],
                             c.reproj_px[keep], c.pixels[keep], c.frame, c.sensor_mm)


# -- ICP and the pose graph ------------------------------------------------------------------

def _prior_information(pose: ViewPose, opt: MergeOptions) -> np.ndarray:
    """6x6 information of a pose prior, in the pose graph's terms for a world-frame
    correction ``C = [R | t]`` (open3d order: small rotation about the world axes in rad, then
    t in mm).

    A prior is given as the covariance of (rotation about the world axes, camera centre c in
    mm): the marker pose's own, or ``encoder_sigma_deg`` / ``encoder_sigma_mm`` on each axis.
    A correction moves the centre by ``dc = dθ × c + t``, so ``(dθ, t) = A (dθ, dc)`` with
    ``A = [[I, 0], [[c]x, I]]`` and the covariance is carried through A."""
    cov = None
    if pose.source == "markers" and pose.marker and pose.marker.get("covariance") is not None:
        cov = np.asarray(pose.marker["covariance"], np.float64)
        # A floor: a pose is never surer than about 1e-3 degree and a micrometre.
        cov = cov + np.diag([np.radians(1e-3) ** 2] * 3 + [1e-6] * 3)
    if cov is None or cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        cov = np.diag([np.radians(opt.encoder_sigma_deg) ** 2] * 3 + [opt.encoder_sigma_mm ** 2] * 3)
    c = pose.world_from_camera[:3, 3]
    A = np.eye(6)
    A[3:, :3] = [[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]]
    return np.linalg.inv(A @ cov @ A.T)


def _icp_cloud(cloud: TriangulatedCloud, voxel_mm: float):
    pcd = cloud.to_open3d().voxel_down_sample(voxel_mm)
    n = np.asarray(pcd.normals)
    ok = np.linalg.norm(n, axis=1) > 0.5
    if not ok.all():
        pcd = pcd.select_by_index(np.flatnonzero(ok))
    return pcd


def _overlaps(pcds: list, voxel_mm: float, distance_mm: float) -> np.ndarray:
    """(n, n) symmetric: the smaller of the fractions of each view's points (on a
    `voxel_mm` grid) within `distance_mm` of the other view's."""
    from scipy.spatial import cKDTree

    coarse = [np.asarray(p.voxel_down_sample(voxel_mm).points) for p in pcds]
    trees = [cKDTree(c) if len(c) else None for c in coarse]
    lo = np.array([c.min(axis=0) if len(c) else np.full(3, np.inf) for c in coarse])
    hi = np.array([c.max(axis=0) if len(c) else np.full(3, -np.inf) for c in coarse])
    n = len(pcds)
    out = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            # Bounding boxes apart by more than the distance: no overlap, no query.
            if i == j or trees[j] is None or len(coarse[i]) == 0 \
                    or np.any(lo[i] > hi[j] + distance_mm) or np.any(lo[j] > hi[i] + distance_mm):
                continue
            d, _ = trees[j].query(coarse[i], distance_upper_bound=distance_mm)
            out[i, j] = float(np.isfinite(d).mean())
    return np.minimum(out, out.T)


def _register_pair(source, target, opt: MergeOptions) -> tuple[np.ndarray, np.ndarray, Any]:
    """Coarse-to-fine point-to-plane ICP of `source` onto `target` (open3d clouds, world
    frame under the priors) from the identity: (4, 4) transform, its (6, 6) information at
    the finest distance, and the last pass's open3d result (fitness, inlier RMSE in mm)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.eye(4)
    for dist in opt.icp_distances_mm:
        res = reg.registration_icp(source, target, dist, T, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(opt.icp_tolerance, opt.icp_tolerance,
                                                              opt.icp_iterations))
        T = res.transformation
    info = reg.get_information_matrix_from_point_clouds(source, target, opt.icp_distances_mm[-1], T)
    return T, info, res


@serial_open3d()
def refine_poses(clouds: list[TriangulatedCloud], priors: list[ViewPose], opt: MergeOptions
                 ) -> tuple[list[np.ndarray], list[dict[str, Any]]]:
    """World-frame corrections of each view by pairwise ICP and a pose graph anchored on the
    world.

    Parameters
    ----------
    clouds : list of TriangulatedCloud
        World frame under the priors, table removed.
    priors : list of ViewPose

    Returns
    -------
    corrections : list of (4, 4) float64
        ``C_i`` such that ``C_i @ p`` is the refined position of view i's world point p.
    pairs : list of dict
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    n = len(clouds)
    pcds = [_icp_cloud(c, opt.icp_voxel_mm) for c in clouds]
    fine = opt.icp_distances_mm[-1]
    # Overlap on a grid twice as coarse as ICP's, within twice its finest distance: the
    # same surfaces for a fraction of the queries.
    overlaps = _overlaps(pcds, 2 * opt.icp_voxel_mm, 2 * fine)
    chosen: set[tuple[int, int]] = set()
    for i in range(n):
        partners = [int(j) for j in np.argsort(-overlaps[i]) if j != i and overlaps[i, j] >= opt.min_overlap]
        chosen.update((min(i, j), max(i, j)) for j in partners[:opt.max_pairs_per_view])

    graph = reg.PoseGraph()
    for _ in range(n + 1):
        graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
    anchor = n
    for i, prior in enumerate(priors):
        graph.edges.append(reg.PoseGraphEdge(i, anchor, np.eye(4), _prior_information(prior, opt),
                                             uncertain=False))
    pairs = []
    order = sorted(chosen)
    # open3d runs on one thread here (serial_open3d) but lets go of the GIL in ICP: the pairs
    # go side by side, each one's result the same whichever thread registers it.
    with ThreadPoolExecutor(max(1, min(len(order), os.cpu_count() or 1))) as pool:
        registered = list(pool.map(lambda ij: _register_pair(pcds[ij[0]], pcds[ij[1]], opt), order))
    for (i, j), (T, info, res) in zip(order, registered):
        graph.edges.append(reg.PoseGraphEdge(i, j, T, info, uncertain=True))
        pairs.append({"views": [i, j], "overlap": round(float(overlaps[i, j]), 4),
                      "fitness": round(float(res.fitness), 4),
                      "rmse_mm": round(float(res.inlier_rmse), 4)})
    if pairs:
        option = reg.GlobalOptimizationOption(max_correspondence_distance=fine,
                                              edge_prune_threshold=0.25,
                                              preference_loop_closure=1.0, reference_node=anchor)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                    reg.GlobalOptimizationConvergenceCriteria(), option)
        kept = {(e.source_node_id, e.target_node_id) for e in graph.edges}
        for p in pairs:
            p["kept"] = tuple(p["views"]) in kept
    # The anchor is fixed, but express everything relative to it all the same.
    world = np.linalg.inv(np.asarray(graph.nodes[anchor].pose))
    return [world @ np.asarray(graph.nodes[i].pose) for i in range(n)], pairs


# -- fusion -----------------------------------------------------------------------------------

def fuse(clouds: list[TriangulatedCloud], voxel_mm: float) -> MergedCloud:
    """Quality- and incidence-weighted fusion of world-frame clouds per voxel.

    Each point weighs its decoder quality times the cosine between its normal and the ray
    to its view's sensor (grazing points triangulate worst). Positions and colours are
    weighted means, normals the normalised weighted sum (every view's normals face its
    sensor, so the sum points outwards); ``voxel_mm = 0`` keeps every point.
    """
    pts = np.concatenate([c.points for c in clouds])
    nrm = np.concatenate([c.normals for c in clouds])
    col = np.concatenate([c.colours for c in clouds]).astype(np.float64)
    qual = np.concatenate([c.quality for c in clouds]).astype(np.float64)
    rays = np.concatenate([c.sensor_mm[None, :] - c.points for c in clouds])
    cos = np.einsum("ij,ij->i", nrm, rays) / np.maximum(np.linalg.norm(rays, axis=1), 1e-9)
    w = np.maximum(qual, 1e-3) * np.clip(cos, 0.05, 1.0)
    if voxel_mm == 0:
        return MergedCloud(pts, nrm, col.astype(np.float32), qual.astype(np.float32),
                           np.ones(len(pts), np.int32))
    ijk = np.floor(pts / voxel_mm).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]
    _, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    m = len(count)
    wsum = np.bincount(inv, w, m)

    def mean(a: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(inv, w * a[:, k], m) for k in range(a.shape[1])], axis=1) / wsum[:, None]

    normals = mean(nrm)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return MergedCloud(mean(pts), normals, mean(col).astype(np.float32),
                       (np.bincount(inv, w * qual, m) / wsum).astype(np.float32), count.astype(np.int32))


#: Lowest `outlier_cut`, in median neighbour spacings: the spacing at a right-angled corner
#: (see `outlier_cut`).
BORDER_SPACING = 2.0


def neighbour_spacing(points: np.ndarray, k: int) -> np.ndarray:
    """(N,) mean distance of each point to its `k` nearest other points, mm."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(points).query(points, k + 1, workers=-1)
    return dist[:, 1:].mean(axis=1)


def outlier_cut(spacing: np.ndarray, ratio: float) -> float:
    """Cut on the neighbour spacing (mm): its median plus `ratio` robust standard deviations
    (1.4826 x the median absolute deviation, the standard deviation of a normal sample).

    open3d's ``remove_statistical_outlier`` and PCL's ``StatisticalOutlierRemoval`` cut at
    the mean plus `ratio` sample standard deviations, which the outliers themselves set: on
    the quick demo's walk, 5 table points left 117-150 mm from the body (of 21.6k) raised the
    standard deviation from 0.52 to 1.88 mm and the cut from 3.65 to 7.07 mm, so 542 points
    on the surface stayed or went with those 5. The median and MAD move by at most a few
    points' rank for a few outliers, however far they are (breakdown point 50 %).

    The default ratio 8 (MergeOptions) is loose on purpose: on the full demo's fused clouds
    (walk, wave, crouch: 166-192k points) no point lay over 0.43 mm from the true surface,
    and the spacing's right tail is surface seen by few views: mean + 2.5 std removed 2.0-3.3 %
    of the points, all on the surface, and the surface within 0.5 mm of the cloud fell from
    97.5 / 97.6 / 91.7 % to 91.9 / 93.9 / 84.6 %; ratio 8 (cut 1.35-1.41 mm, 1.7 x the median
    spacing, 27 x the cloud's 0.05 mm RMS to the surface) removes 0.35-1.7 %.

    The cut is never below `BORDER_SPACING` times the median spacing: a point on the border
    of an evenly sampled surface finds its neighbours in a half disc, √2 times as far as
    inside, and at a right-angled corner in a quarter disc, twice as far. Where the spacing
    hardly varies the MAD cannot see this: on a 60 x 60 lattice it is 0, the cut falls on
    the median, and 464 of the 3600 points, the whole border, would go.
    """
    med = float(np.median(spacing))
    return max(med + ratio * 1.4826 * float(np.median(np.abs(spacing - med))), BORDER_SPACING * med)


def remove_outliers(cloud: MergedCloud, opt: MergeOptions) -> MergedCloud:
    """Drop the points whose neighbour spacing (`outlier_neighbours` nearest) is above
    `outlier_cut` (``outlier_std_ratio``): isolated specks, not the surface."""
    if len(cloud) <= opt.outlier_neighbours:
        return cloud
    spacing = neighbour_spacing(cloud.points, opt.outlier_neighbours)
    k = np.flatnonzero(spacing <= outlier_cut(spacing, opt.outlier_std_ratio))
    return MergedCloud(cloud.points[k], cloud.normals[k], cloud.colours[k], cloud.quality[k], cloud.support[k])


def _keep_large_components(cloud: MergedCloud, opt: MergeOptions) -> MergedCloud:
    """Drop pieces apart from the object (the rim of the table, stray specks): connected
    components of the occupied `component_voxel_mm` grid (26-connectivity, scipy.ndimage)
    holding less than `min_component_fraction` of the points."""
    from scipy import ndimage

    if opt.min_component_fraction <= 0 or len(cloud) == 0:
        return cloud
    ijk = np.floor(cloud.points / opt.component_voxel_mm).astype(np.int64)
    ijk -= ijk.min(axis=0)
    grid = np.zeros(tuple(ijk.max(axis=0) + 1), bool)
    grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    labels, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    lab = labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    sizes = np.bincount(lab, minlength=n + 1)
    k = np.flatnonzero(sizes[lab] >= opt.min_component_fraction * len(cloud))
    return MergedCloud(cloud.points[k], cloud.normals[k], cloud.colours[k], cloud.quality[k], cloud.support[k])


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R[:3, :3]) - 1) / 2, -1.0, 1.0))))


def merge_views(clouds: list[TriangulatedCloud], poses: list[ViewPose],
                options: MergeOptions = MergeOptions()) -> MergeResult:
    """Merge camera-frame view clouds into one world-frame cloud (see the module docstring).

    Parameters
    ----------
    clouds : list of TriangulatedCloud
        Camera frame, mm (as `reconstruction.acquisition.reconstruct_view` returns them).
    poses : list of ViewPose
        One prior per cloud.
    options : MergeOptions

    Returns
    -------
    MergeResult
    """
    if not clouds:
        raise MergeError("no views to merge")
    if len(clouds) != len(poses):
        raise MergeError(f"{len(clouds)} clouds but {len(poses)} poses")
    for k, c in enumerate(clouds):
        if c.frame != "camera":
            raise MergeError(f"view {k}: cloud is in the {c.frame!r} frame, merge_views takes camera-frame clouds")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    world = [c.transformed(p.world_from_camera, "world") for c, p in zip(clouds, poses)]
    # One plane per view: a view whose prior is off by a tilt sees the table tilted.
    world = [remove_table(w, options.table_margin_mm, find_table_plane(w.points[::3])) for w in world]
    timings["table"] = time.perf_counter() - t0
    if sum(len(w) for w in world) == 0:
        raise MergeError("no point is left above the table")

    t0 = time.perf_counter()
    if options.icp and len(world) > 1:
        corrections, pairs = refine_poses(world, poses, options)
        world = [w.transformed(C, "world") for w, C in zip(world, corrections)]
    else:
        corrections, pairs = [np.eye(4)] * len(world), []
    timings["icp"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    fused = fuse(world, options.fuse_voxel_mm)
    timings["fuse"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fused = remove_outliers(fused, options)
    fused = _keep_large_components(fused, options)
    timings["outliers"] = time.perf_counter() - t0
    return MergeResult(fused, [C @ p.world_from_camera for C, p in zip(corrections, poses)],
                       [{"rotation_deg": round(_rotation_deg(C), 5),
                         "translation_mm": round(float(np.linalg.norm(C[:3, 3])), 5)} for C in corrections],
                       pairs, timings)


def poisson_mesh(cloud: MergedCloud, depth: int, trim_quantile: float = 0.02):
    """Screened Poisson surface (open3d) of the merged cloud, with the least supported
    `trim_quantile` of vertices removed (where Poisson closes holes far from the points)."""
    import open3d as o3d

    # One thread: on more, two meshes of the same cloud differ (n_threads=1 makes them equal).
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud.to_open3d(), depth=depth,
                                                                          n_threads=1)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, trim_quantile))
    return mesh


def _hand_eye_corrected(session: Any, done: list[dict], poses: list[ViewPose]) -> tuple[list[ViewPose], dict | None]:
    """Views posed by the encoders take the hand-eye correction learned from the views the
    marker field posed (`reconstruction.handeye`), when there are both kinds; returns the
    poses and what was done, for the session file."""
    from reconstruction.handeye import HandEyeError, calibrate_hand_eye
    from rig.config import RigDescription

    by_markers = [k for k, p in enumerate(poses) if p.source == "markers"]
    by_encoders = [k for k, p in enumerate(poses) if p.source == "encoders"]
    if not by_markers or not by_encoders or not session.doc.get("rig"):
        return poses, None
    head = RigDescription.model_validate(session.doc["rig"]).head.geometry()
    nominal = [head.world_from_camera(float(v["positions_deg"]["turntable"]), float(v["positions_deg"]["elevation"]))
               for v in done]
    try:
        he = calibrate_hand_eye([nominal[k] for k in by_markers], [poses[k].world_from_camera for k in by_markers])
    except HandEyeError as e:
        return poses, {"used": False, "reason": str(e)}
    out = list(poses)
    for k in by_encoders:
        out[k] = ViewPose(he.apply(nominal[k]), "encoders", None,
                          f"{poses[k].note or 'no marker pose'}; hand-eye corrected from {he.n_views} marker-posed views")
    return out, {"used": True, **he.to_json()}


def merge_session(session: Any, options: MergeOptions | None = None, out_dir: str | Path | None = None
                  ) -> MergeResult:
    """Merge the done views of a `reconstruction.session.ScanSession` and write
    ``cloud.ply``, ``preview.png`` (and ``mesh.ply`` when asked) into `out_dir` (default the
    session directory); the session file records the files, poses, pairs and timings."""
    import open3d as o3d

    from reconstruction.cloud_preview import save_preview
    from reconstruction.partial_cloud import load_partial

    options = options or MergeOptions()
    done = [v for v in session.views if v["state"] == "done"]
    if not done:
        raise MergeError(f"{session.directory}: no view is done")
    t0 = time.perf_counter()
    clouds = [load_partial(session.directory / v["cloud"]) for v in done]
    poses = [session.pose(v["index"]) for v in done]
    poses, hand_eye = _hand_eye_corrected(session, done, poses)
    t_load = time.perf_counter() - t0
    result = merge_views(clouds, poses, options)
    result.timings_s = {"load": t_load, **result.timings_s}
    out = Path(out_dir) if out_dir is not None else session.directory
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    files = {"cloud": str(result.cloud.save_ply(out / "cloud.ply"))}
    files["preview"] = str(save_preview(out / "preview.png", result.cloud.points, result.cloud.normals,
                                        result.cloud.colours))
    if options.poisson_depth:
        mesh = poisson_mesh(result.cloud, options.poisson_depth)
        if not o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh):
            raise MergeError(f"{out / 'mesh.ply'}: could not write the mesh")
        files["mesh"] = str(out / "mesh.ply")
    result.timings_s["write"] = time.perf_counter() - t0
    session.doc["merge"] = {
        "files": files, "points": len(result.cloud), "icp": options.icp,
        "views": [v["index"] for v in done],
        "pose_sources": {v["index"]: p.source for v, p in zip(done, poses)},
        "world_from_camera": {v["index"]: T.tolist() for v, T in zip(done, result.world_from_camera)},
        "corrections": {v["index"]: c for v, c in zip(done, result.corrections)},
        "pairs": result.pairs, "timings_s": {k: round(t, 3) for k, t in result.timings_s.items()},
        "hand_eye": hand_eye}
    session.doc["state"] = "merged" if not session.missing() else session.doc["state"]
    session.save()
    return result
