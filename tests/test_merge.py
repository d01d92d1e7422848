"""Multi-view merge: pose graph against known transforms, fusion, table removal, and a
simulated session merged onto the true surface."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reconstruction.merge import (MergeError, MergedCloud, MergeOptions, find_table_plane, fuse, merge_session,
                                  merge_views, neighbour_spacing, outlier_cut, refine_poses, remove_outliers,
                                  remove_table)
from reconstruction.partial_cloud import load_partial
from reconstruction.session import ScanPlan, run_scan
from reconstruction.triangulate import TriangulatedCloud
from reconstruction.view_pose import ViewPose
from rig.config import HeadConfig, RigDescription, SimSceneConfig
from sim.figures import make_figure, sample_cloud


@pytest.fixture(scope="module")
def figure():
    return make_figure("humanoid", "rest", resolution_mm=3)


def _cloud(points, normals, frame="world", quality=None, sensor=np.zeros(3)):
    n = len(points)
    return TriangulatedCloud(np.asarray(points, float), np.asarray(normals, float),
                             np.full((n, 3), 0.5, np.float32),
                             np.ones(n, np.float32) if quality is None else np.asarray(quality, np.float32),
                             np.zeros(n, np.float32), np.zeros((n, 2), np.int32), frame, np.asarray(sensor, float))


def _rigid(rotvec_deg, t_mm):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t_mm
    return T


def _marker_pose(T, std_deg, std_mm):
    cov = np.diag([np.radians(std_deg) ** 2] * 3 + [std_mm ** 2] * 3)
    return ViewPose(T, "markers", {"rms_px": 0.2, "n_markers": 30, "rotation_std_deg": [std_deg] * 3,
                                   "translation_std_mm": [std_mm] * 3, "covariance": cov.tolist()})


def _angle_deg(T):
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))


def _scene(fig):
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(fig.vertices.astype(np.float32)),
                        o3d.core.Tensor(fig.faces.astype(np.uint32)))
    return scene


def test_pose_graph_aligns_views_and_the_surer_prior_holds_the_frame(figure):
    pts, nrm = sample_cloud(figure, 40000, noise_mm=0.05, seed=3)
    a = _cloud(pts[:26000], nrm[:26000])
    T = _rigid([0.2, -0.25, 0.15], [0.8, -0.5, 0.4])
    b = _cloud(pts[14000:], nrm[14000:]).transformed(T, "world")
    # View a seen by the marker field (tight prior), view b by the encoders only.
    marker = _marker_pose(np.eye(4), 0.005, 0.02)
    C, pairs = refine_poses([a, b], [marker, ViewPose(np.eye(4), "encoders")], MergeOptions())
    assert len(pairs) == 1 and pairs[0]["kept"] and pairs[0]["overlap"] > 0.5
    rel = np.linalg.inv(C[0]) @ C[1] @ T
    assert _angle_deg(rel) < 0.01 and np.linalg.norm(rel[:3, 3]) < 0.03, "views aligned to each other"
    assert _angle_deg(C[0]) < 0.01 and np.linalg.norm(C[0][:3, 3]) < 0.03, "the marker-posed view stays"
    assert _angle_deg(C[1] @ T) < 0.01 and np.linalg.norm((C[1] @ T)[:3, 3]) < 0.03


def test_equal_priors_keep_the_whole_in_the_world_frame(figure):
    """ICP alone cannot see a rigid motion of every view together; the priors decide it."""
    pts, nrm = sample_cloud(figure, 30000, noise_mm=0.05, seed=4)
    views = [_cloud(pts[k::3], nrm[k::3]) for k in range(3)]
    enc = [ViewPose(np.eye(4), "encoders")] * 3
    C, _ = refine_poses(views, enc, MergeOptions())
    for c in C:
        assert _angle_deg(c) < 0.01 and np.linalg.norm(c[:3, 3]) < 0.02


def test_fusion_weighs_quality_and_orients_normals_outward():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sphere = 50.0 * d + [0, 0, 100]
    views = []
    for sensor in ([400.0, 0, 100], [0, 400.0, 100], [-400.0, -50, 100]):
        s = np.array(sensor)
        sel = np.einsum("ij,ij->i", d, s - sphere) > 0          # what this sensor sees
        # PCA normals have no sign: each view turns its normals to its own sensor.
        flip = rng.choice([-1.0, 1.0], size=sel.sum())[:, None] * d[sel]
        n = flip * np.sign(np.einsum("ij,ij->i", flip, s - sphere[sel]))[:, None]
        views.append(_cloud(sphere[sel], n, sensor=s))
    fused = fuse(views, 1.0)
    radial = (fused.points - [0, 0, 100]) / np.linalg.norm(fused.points - [0, 0, 100], axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", fused.normals, radial) > 0.9)
    assert fused.support.sum() == sum(len(v) for v in views)
    # One voxel, two points: the quality-1 point wins over the quality-0.001 one.
    good = _cloud([[0.2, 0.2, 0.2], [0.8, 0.8, 0.8]], [[0, 0, 1]] * 2, quality=[1.0, 0.0],
                  sensor=[0.5, 0.5, 500.0])
    f = fuse([good], 1.0)
    assert len(f) == 1 and np.allclose(f.points[0], [0.2, 0.2, 0.2], atol=0.01)


def test_table_plane_is_found_when_tilted_and_removed(figure):
    rng = np.random.default_rng(1)
    xy = rng.uniform(-150, 150, size=(20000, 2))
    tilt = _rigid([0.5, 0.3, 0], [0, 0, 0.4])
    table = (np.c_[xy, rng.normal(0, 0.05, len(xy))]) @ tilt[:3, :3].T + tilt[:3, 3]
    pts, nrm = sample_cloud(figure, 20000, seed=2)
    plane = find_table_plane(np.concatenate([table, pts]))
    assert np.degrees(np.arccos(plane[2])) == pytest.approx(np.degrees(np.linalg.norm(np.radians([0.5, 0.3]))), abs=0.05)
    cloud = _cloud(np.concatenate([table, pts]), np.zeros((len(table) + len(pts), 3)))
    kept = remove_table(cloud, 1.0, plane)
    assert len(kept) <= len(pts) and len(kept) > 0.98 * (pts[:, 2] > 2.0).sum()
    assert find_table_plane(pts[pts[:, 2] > 20]).tolist() == [0, 0, 1, 0], "no table: z = 0"


def test_bad_inputs_are_refused():
    with pytest.raises(MergeError, match="no views"):
        merge_views([], [])
    c = _cloud(np.ones((3, 3)), np.zeros((3, 3)))
    with pytest.raises(MergeError, match="camera-frame"):
        merge_views([c], [ViewPose(np.eye(4), "encoders")])
    with pytest.raises(MergeError, match="icp_distances_mm"):
        MergeOptions(icp_distances_mm=(2.0, -1.0))


@pytest.fixture(scope="module")
def session(tmp_path_factory, figure):
    d = tmp_path_factory.mktemp("merge")
    figure.save(d / "truth")
    desc = RigDescription(head=HeadConfig(resolution_scale=0.25),
                          sim=SimSceneConfig(mesh=str(d / "truth" / "mesh.ply")))
    return run_scan(d / "s", desc, ScanPlan.parse("4@25"), merge=False)


def test_session_merge_lands_on_the_surface_with_outward_normals(session, figure):
    import open3d as o3d

    result = merge_session(session, MergeOptions(poisson_depth=7))
    d = session.directory
    doc = session.doc["merge"]
    assert session.state == "merged" and doc["points"] == len(result.cloud)
    assert set(doc["pose_sources"].values()) == {"encoders"}
    ply = o3d.t.io.read_point_cloud(str(d / "cloud.ply"))
    assert {"positions", "normals", "colors", "quality", "support"} <= set(ply.point)
    assert len(ply.point.positions) == len(result.cloud)
    assert (d / "mesh.ply").is_file()
    preview = cv2.imread(str(d / "preview.png"))
    assert preview.shape == (400, 1600, 3) and (preview < 250).any(axis=2).mean() > 0.02
    scene = _scene(figure)
    pts = result.cloud.points.astype(np.float32)
    dist = scene.compute_distance(o3d.core.Tensor(pts)).numpy()
    assert np.sqrt(np.mean(dist ** 2)) < 0.35 and np.percentile(dist, 99) < 1.0
    assert result.cloud.points[:, 2].min() > 0.9, "table removed"
    closest = scene.compute_closest_points(o3d.core.Tensor(pts))
    true_n = closest["primitive_normals"].numpy()
    assert (np.einsum("ij,ij->i", result.cloud.normals, true_n) > 0).mean() > 0.97


def test_icp_corrects_encoder_errors(session, figure):
    import open3d as o3d

    clouds = [load_partial(session.directory / v["cloud"]) for v in session.views]
    rng = np.random.default_rng(5)
    exact = [session.pose(v["index"]) for v in session.views]
    # View 0 on the marker field; the others' encoders off by 0.3 deg and 1 mm.
    bad = [_marker_pose(exact[0].world_from_camera, 0.005, 0.02)]
    for p in exact[1:]:
        axis, t = rng.normal(size=3), rng.normal(size=3)
        bad.append(ViewPose(_rigid(0.3 * axis / np.linalg.norm(axis), t / np.linalg.norm(t)) @ p.world_from_camera,
                            "encoders"))
    scene = _scene(figure)

    def rms(result):
        d = scene.compute_distance(o3d.core.Tensor(result.cloud.points.astype(np.float32))).numpy()
        return float(np.sqrt(np.mean(d ** 2)))

    truth, off, fixed = (rms(merge_views(clouds, exact, MergeOptions(icp=False))),
                         rms(merge_views(clouds, bad, MergeOptions(icp=False))),
                         rms(merge_views(clouds, bad, MergeOptions())))
    assert off > 1.5 * truth
    assert fixed < truth + 0.25 * (off - truth), (truth, off, fixed)


# -- reproducibility: the same views give the same cloud to the bit ----------------------------

def _at_offset(a: np.ndarray, offset: int) -> np.ndarray:
    """A copy of float32 `a` starting `offset` floats past a 64-byte boundary of a new buffer."""
    buf = np.empty(a.size + 32, np.float32)
    start = (-buf.ctypes.data // 4) % 16 + offset
    out = buf[start:start + a.size].reshape(a.shape)
    out[...] = a
    return out


def test_decoded_amplitude_does_not_depend_on_where_the_arrays_lie():
    """cv2.magnitude gave 1-ulp different amplitudes for the same values at other addresses
    (so the same stack decoded twice gave different qualities, hence merge weights)."""
    from reconstruction.decode import _amplitude

    rng = np.random.default_rng(1)
    s, c = (rng.normal(0, 50, (270, 480)).astype(np.float32) for _ in range(2))
    ref = _amplitude(_at_offset(s, 0), _at_offset(c, 0))
    for offset_s, offset_c in ((0, 4), (1, 0), (3, 7), (8, 8), (5, 13)):
        got = _amplitude(_at_offset(s, offset_s), _at_offset(c, offset_c))
        assert np.array_equal(got, ref), (offset_s, offset_c, int((got != ref).sum()))
    assert np.allclose(ref, np.hypot(s, c), rtol=1e-6, atol=0)


def test_merging_the_same_views_again_gives_the_same_cloud_to_the_bit(session):
    """On several threads open3d's ICP sums and RANSAC draws vary call to call: two merges of
    one session kept different table points and poses 1e-15-0.03 mm apart."""
    import open3d as o3d

    clouds = [load_partial(session.directory / v["cloud"]) for v in session.views]
    poses = [session.pose(v["index"]) for v in session.views]
    threads = o3d.utility.get_max_threads()
    first = merge_views(clouds, poses)
    assert o3d.utility.get_max_threads() == threads, "the thread limit is restored"
    assert len(first.pairs) >= 3 and len(first.cloud) > 5000
    for _ in range(2):
        again = merge_views(clouds, poses)
        assert np.array_equal(np.array(again.world_from_camera), np.array(first.world_from_camera))
        for name in ("points", "normals", "colours", "quality", "support"):
            assert np.array_equal(getattr(again.cloud, name), getattr(first.cloud, name)), name


def test_a_few_far_outliers_do_not_move_the_outlier_cut(figure):
    """Mean + k std (open3d, PCL) let 5 table points 117-150 mm from the body raise the cut
    from 3.65 to 7.07 mm on the quick demo's walk: the surface points kept depended on them.
    The median + k MAD cut keeps the same surface points with or without five far specks,
    and drops the specks (mean + 2.5 std here: 7.33 -> 13.9 mm)."""
    pts, _ = sample_cloud(figure, 4000, noise_mm=0.5, missing_fraction=0.0, seed=1)
    specks = pts[:5] + [140.0, 0.0, 0.0] + np.arange(5)[:, None] * [0.0, 8.0, 0.0]

    def merged(p):
        n = len(p)
        return MergedCloud(p, np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 3), np.float32),
                           np.arange(n, dtype=np.float32), np.ones(n, np.int32))

    opt = MergeOptions()
    with_specks = np.concatenate([pts, specks])
    cut = outlier_cut(neighbour_spacing(pts, opt.outlier_neighbours), opt.outlier_std_ratio)
    cut_specks = outlier_cut(neighbour_spacing(with_specks, opt.outlier_neighbours), opt.outlier_std_ratio)
    assert abs(cut_specks - cut) < 0.002 * cut, (cut, cut_specks)
    clean, dirty = remove_outliers(merged(pts), opt), remove_outliers(merged(with_specks), opt)
    assert np.array_equal(dirty.quality, clean.quality), "the same surface points are kept"
    assert dirty.quality.max() < len(pts), "the specks are dropped"


def test_an_evenly_spaced_cloud_keeps_its_border():
    """On a lattice more than half the points share one spacing, so the MAD is 0 and a
    median + k MAD cut alone lies on the median: it dropped the whole border of this 60 x 60
    grid (464 of 3600 points). With the cut at least twice the median, the grid stays whole
    and a speck 10 spacings off its corner still goes."""
    grid = np.stack(np.meshgrid(np.arange(60.0), np.arange(60.0), [0.0]), -1).reshape(-1, 3)
    pts = np.vstack([grid, [[-10.0, -10.0, 0.0]]])
    n = len(pts)
    cloud = MergedCloud(pts, np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 3), np.float32),
                        np.arange(n, dtype=np.float32), np.ones(n, np.int32))
    kept = remove_outliers(cloud, MergeOptions())
    assert np.array_equal(kept.quality, np.arange(len(grid), dtype=np.float32))
