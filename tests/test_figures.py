"""Procedural figures: their meshes, ground-truth skeletons, skin weights and point samples."""
from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from sim.figures import FigureError, list_bodies, make_figure, sample_cloud
from sim.figures.bodies import BODIES
from sim.figures.rig_model import JointTree
from sim.figures.surface import Ellipsoid, RoundCone, mesh_parts

RES = 2.0  # coarse meshes keep the suite fast; the thinnest part (forearm) is 4.2 mm thick
ENDS = {"humanoid": 5, "quadruped": 6}
POSES = [(body, pose) for body, poses in list_bodies().items() for pose in poses]


@lru_cache(maxsize=None)
def figure(body: str, pose: str):
    return make_figure(body, pose, resolution_mm=RES)


def edge_counts(faces: np.ndarray) -> np.ndarray:
    """How many faces use each undirected edge."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return counts


def skeleton_graph(sk: dict) -> tuple[int, int, np.ndarray, int]:
    """(nodes, edges, degree per node, connected components) of a skeleton JSON."""
    n = len(sk["nodes"])
    edges = np.array(sk["edges"])
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for a, b in edges:
        parent[find(a)] = find(b)
    components = len({find(i) for i in range(n)})
    return n, len(edges), np.bincount(edges.ravel(), minlength=n), components


def o3d_mesh(fig) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(fig.vertices), o3d.utility.Vector3iVector(fig.faces)
    )


def signed_distance(fig, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(fig.vertices.astype(np.float32), fig.faces.astype(np.uint32))
    return scene.compute_signed_distance(points.astype(np.float32)).numpy()


def test_list_bodies_names_the_poses_other_parts_rely_on():
    bodies = list_bodies()
    assert {"rest", "tpose", "walk", "wave", "hand_on_hip", "crouch"} <= set(bodies["humanoid"])
    assert {"rest", "walk"} <= set(bodies["quadruped"]) and len(bodies["quadruped"]) >= 4


@pytest.mark.parametrize("body,pose", POSES)
def test_mesh_is_closed_manifold_one_component_with_the_pose_genus(body, pose):
    fig = figure(body, pose)
    assert fig.faces.dtype == np.int32 and fig.vertices.dtype == np.float64
    assert np.all(edge_counts(fig.faces) == 2)  # closed and edge-manifold
    mesh = o3d_mesh(fig)
    assert mesh.is_vertex_manifold() and mesh.is_orientable()
    labels, _, _ = mesh.cluster_connected_triangles()
    assert np.all(np.asarray(labels) == 0)
    euler = len(fig.vertices) - len(fig.faces) * 3 // 2 + len(fig.faces)
    assert euler == 2 - 2 * len(fig.extra_edges)
    assert len(fig.extra_edges) == (1 if pose == "hand_on_hip" else 0)
    tri = fig.vertices[fig.faces]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert volume > 0  # faces point outwards


@pytest.mark.parametrize("body,pose", [("humanoid", "walk"), ("quadruped", "paw_raise")])
def test_mesh_lies_on_the_implicit_surface(body, pose):
    # marching cubes interpolates linearly: the error grows as res² / radius of curvature
    fig = figure(body, pose)
    on = fig.field(fig.vertices)
    assert np.abs(on).max() < 0.15 * RES
    assert np.sqrt(np.mean(on**2)) < 0.02 * RES
    assert np.all(fig.field(fig.joints) < 0)


def test_open3d_calls_the_loop_pose_watertight():
    # is_watertight also rules out self-intersections; it is slow, so one pose, coarse.
    fig = make_figure("humanoid", "hand_on_hip", resolution_mm=3.0)
    assert o3d_mesh(fig).is_watertight()


def test_humanoid_is_300_mm_tall_standing_on_the_table_on_the_axis():
    fig = figure("humanoid", "rest")
    assert fig.height_mm == pytest.approx(300.0, abs=3.0)
    assert fig.vertices[:, 2].min() == pytest.approx(0.0, abs=0.3)
    centre = (fig.vertices[:, :2].min(axis=0) + fig.vertices[:, :2].max(axis=0)) / 2
    assert np.all(np.abs(centre) < 1.0)
    feet = [fig.joint_names.index(n) for n in ("l_foot_end", "r_foot_end", "l_ankle", "r_ankle")]
    assert np.all(fig.joints[feet, 2] < 16.0)


def test_quadruped_stands_on_four_paws():
    fig = figure("quadruped", "rest")
    assert 170.0 < fig.height_mm < 200.0
    paws = [fig.joint_names.index(f"{s}_{p}_end") for s in "lr" for p in ("fore", "hind")]
    for j in paws:  # every paw touches the table: mesh points below 0.5 mm near each paw end
        near = np.linalg.norm(fig.vertices[:, :2] - fig.joints[j, :2], axis=1) < 10.0
        assert fig.vertices[near, 2].min() < 0.5


@pytest.mark.parametrize("body,pose", POSES)
def test_every_pose_stands_on_the_table(body, pose):
    fig = figure(body, pose)
    assert fig.vertices[:, 2].min() == pytest.approx(0.0, abs=0.3)


@pytest.mark.parametrize("body,pose", POSES)
def test_ground_truth_skeleton_has_the_limb_ends_and_only_the_pose_loop(body, pose):
    fig = figure(body, pose)
    sk = json.loads(json.dumps(fig.skeleton_json()))
    assert sk["format"] == "scanrig.skeleton/v1" and sk["units"] == "mm"
    assert [n["id"] for n in sk["nodes"]] == list(range(len(fig.joint_names)))
    assert sk["root"] == fig.root and fig.parents[fig.root] == -1
    n, e, degree, components = skeleton_graph(sk)
    assert components == 1
    cycles = e - n + 1
    loops = 1 if pose == "hand_on_hip" else 0
    assert cycles == loops
    ends = [node for node in sk["nodes"] if node["kind"] == "end"]
    assert len(ends) == ENDS[body] - loops  # the hand on the hip is no longer an end
    assert all(degree[node["id"]] == 1 for node in ends)
    assert np.allclose([node["xyz"] for node in sk["nodes"]], fig.joints)


@pytest.mark.parametrize("body,pose", POSES)
def test_skeleton_lies_inside_the_body(body, pose):
    fig = figure(body, pose)
    edges = np.array(fig.bones + fig.extra_edges)
    t = np.linspace(0.0, 1.0, 9)[:, None, None]
    along = (1 - t) * fig.joints[edges[:, 0]] + t * fig.joints[edges[:, 1]]
    sd = signed_distance(fig, along.reshape(-1, 3))
    assert sd.max() < -1.5  # every joint and bone point at least 1.5 mm below the surface


LIMBS = {
    "humanoid": {
        "l_arm": (["l_elbow", "l_wrist"], ["l_shoulder"]),
        "r_arm": (["r_elbow", "r_wrist"], ["r_shoulder"]),
        "l_leg": (["l_knee", "l_ankle"], ["l_hip"]),
        "r_leg": (["r_knee", "r_ankle"], ["r_hip"]),
    },
    "quadruped": {
        "l_fore": (["l_elbow", "l_wrist"], ["l_shoulder"]),
        "r_fore": (["r_elbow", "r_wrist"], ["r_shoulder"]),
        "l_hind": (["l_knee", "l_hock"], ["l_hip"]),
        "r_hind": (["r_knee", "r_hock"], ["r_hip"]),
        "tail": (["tail2"], ["tail1"]),
        "head": (["head"], ["neck"]),
    },
}


@pytest.mark.parametrize("body,pose", [bp for bp in POSES if bp[1] != "hand_on_hip"])
def test_limbs_keep_clear_of_the_rest_of_the_body(body, pose):
    # The lower limb segments must not come near any other part, or a scan with noise (or a
    # curve skeleton) would see a loop that the ground truth does not have.
    fig = figure(body, pose)
    label = np.argmax(fig.weights, axis=1)
    for limb, (distal, proximal) in LIMBS.get(body, {}).items():
        d = np.isin(label, [fig.joint_names.index(j) for j in distal])
        other = ~np.isin(label, [fig.joint_names.index(j) for j in distal + proximal])
        gap, _ = cKDTree(fig.vertices[other]).query(fig.vertices[d])
        assert gap.min() > 8.0, f"{body} {pose}: {limb} is {gap.min():.1f} mm from the body"


def test_loop_pose_hand_merges_with_the_hip():
    fig = figure("humanoid", "hand_on_hip")
    (a, b), = fig.extra_edges
    assert {fig.joint_names[a], fig.joint_names[b]} == {"l_hand_end", "l_hip"}


@pytest.mark.parametrize("body,pose", POSES)
def test_weights_are_normalised_and_top4_is_renormalised(body, pose):
    fig = figure(body, pose)
    assert fig.weights.dtype == np.float32
    assert fig.weights.shape == (len(fig.vertices), len(fig.joint_names))
    assert np.all(fig.weights >= 0)
    assert np.allclose(fig.weights.sum(axis=1), 1.0, atol=1e-5)
    idx, w = fig.top4()
    assert idx.shape == w.shape == (len(fig.vertices), 4)
    assert np.allclose(w.sum(axis=1), 1.0, atol=1e-5)
    assert np.all(idx[:, 0] == np.argmax(fig.weights, axis=1))
    ends = [i for i in range(len(fig.joint_names)) if i not in fig.parents]
    assert np.all(fig.weights[:, ends] == 0)  # end joints carry no part


@pytest.mark.parametrize("body,pose", POSES)
def test_strongest_weight_is_the_nearest_bone_at_mid_bone(body, pose):
    fig = figure(body, pose)
    bones = np.array(fig.bones)
    a, b = fig.joints[bones[:, 0]], fig.joints[bones[:, 1]]
    ab = b - a
    v = fig.vertices[:, None, :]
    t = np.clip(np.einsum("vbk,bk->vb", v - a, ab) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    dist = np.linalg.norm(v - (a + t[..., None] * ab), axis=2)
    order = np.argsort(dist, axis=1)
    near, second = order[:, 0], order[:, 1]
    rows = np.arange(len(v))
    # A limb bone (its parent joint carries nothing else) with the vertex clearly nearest it.
    limb = np.array([np.sum(bones[:, 0] == p) == 1 for p in bones[:, 0]])
    chosen = (
        limb[near]
        & (t[rows, near] > 0.3)
        & (t[rows, near] < 0.7)
        & (dist[rows, second] > 2.0 * dist[rows, near])
    )
    assert chosen.sum() > 0.1 * len(v)
    assert len(np.unique(near[chosen])) >= 10  # upper and lower limbs, both sides
    strongest = np.argmax(fig.weights[chosen], axis=1)
    assert np.all(strongest == bones[near[chosen], 0])


def test_changing_one_joint_moves_only_its_descendants():
    base = make_figure("humanoid", "walk", resolution_mm=4.0)
    j = base.joint_names.index("l_elbow")
    angles = {"l_elbow": (-0.25, 0.4, 0.2)}
    moved = make_figure("humanoid", "walk", angles=angles, resolution_mm=4.0)
    descendants = {base.joint_names.index(n) for n in ("l_wrist", "l_hand_end")}
    shift = moved.joints - base.joints
    # The figure is re-centred on the table, so joints that do not follow the elbow all
    # move by one common translation.
    others = [i for i in range(len(base.joint_names)) if i not in descendants]
    assert np.allclose(shift[others], shift[others][0], atol=1e-9)
    relative = np.linalg.norm(shift[list(descendants)] - shift[others][0], axis=1)
    assert np.all(relative > 5.0)
    unchanged = [i for i in range(len(base.joint_names)) if i != j]
    assert np.allclose(moved.local_rotations[unchanged], base.local_rotations[unchanged])
    # bone lengths are kept
    for p, c in base.bones:
        assert np.linalg.norm(moved.joints[c] - moved.joints[p]) == pytest.approx(
            np.linalg.norm(base.joints[c] - base.joints[p])
        )
    assert not np.allclose(moved.local_rotations[j], base.local_rotations[j])


def test_local_and_global_rotations_match_the_joints():
    fig = figure("humanoid", "wave")
    rest = fig.rest_joints
    assert np.allclose(figure("humanoid", "rest").joints, rest)
    assert np.allclose(figure("humanoid", "rest").local_rotations, np.eye(3))
    for p, c in fig.bones:
        # a bone is its rest vector turned by the parent's global rotation
        assert np.allclose(
            fig.joints[c] - fig.joints[p], fig.global_rotations[p] @ (rest[c] - rest[p])
        )
        pp = fig.parents[p]
        expect = fig.local_rotations[p] if pp < 0 else fig.global_rotations[pp] @ fig.local_rotations[p]
        assert np.allclose(fig.global_rotations[p], expect)


def test_angles_are_xyz_euler_in_radians():
    fig = make_figure("humanoid", angles={"r_elbow": (0.0, 0.0, 1.2)}, resolution_mm=4.0)
    j = fig.joint_names.index("r_elbow")
    c, s = np.cos(1.2), np.sin(1.2)
    assert np.allclose(fig.local_rotations[j], [[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert fig.pose == "custom"


def test_proportions_scale_the_limbs():
    base = figure("humanoid", "walk")
    long = make_figure(
        "humanoid",
        "walk",
        proportions={"arm_length": 1.15, "leg_length": 0.9, "girth": 1.1},
        resolution_mm=RES,
    )
    n = base.joint_names

    def length(fig, a, b):
        return np.linalg.norm(fig.joints[n.index(a)] - fig.joints[n.index(b)])

    assert length(long, "l_elbow", "l_wrist") == pytest.approx(1.15 * length(base, "l_elbow", "l_wrist"))
    assert length(long, "r_hip", "r_knee") == pytest.approx(0.9 * length(base, "r_hip", "r_knee"))
    assert length(long, "neck", "head") == pytest.approx(length(base, "neck", "head"))
    assert long.height_mm < base.height_mm
    assert np.allclose(long.local_rotations, base.local_rotations)


PROPORTIONS = [
    ("humanoid", {"arm_length": 1.15, "leg_length": 0.9, "girth": 1.1}),
    ("humanoid", {"girth": 0.75, "torso_length": 1.3, "head_size": 1.2}),
    ("quadruped", {"leg_length": 1.2, "body_length": 0.85, "girth": 1.15}),
    ("quadruped", {"neck_length": 1.3, "tail_length": 1.4, "girth": 0.8}),
]


@pytest.mark.parametrize("body,factors", PROPORTIONS)
def test_every_pose_keeps_its_topology_with_other_proportions(body, factors):
    # make_figure refuses a figure whose mesh genus differs from its skeleton's loops, so
    # building every pose is the check; the loop pose is re-solved for the new arm and hip.
    for pose in list_bodies()[body]:
        fig = make_figure(body, pose, proportions=factors, resolution_mm=3.0)
        assert len(fig.extra_edges) == (1 if pose == "hand_on_hip" else 0)
        edges = np.array(fig.bones + fig.extra_edges)
        mid = 0.5 * (fig.joints[edges[:, 0]] + fig.joints[edges[:, 1]])
        assert signed_distance(fig, np.vstack([fig.joints, mid])).max() < -1.0
        assert fig.vertices[:, 2].min() == pytest.approx(0.0, abs=0.3)


def test_quadruped_proportions_scale_what_they_name():
    base = figure("quadruped", "rest")
    long = make_figure("quadruped", "rest", proportions={"tail_length": 1.4, "body_length": 1.2}, resolution_mm=RES)
    n = base.joint_names

    def length(fig, a, b):
        return np.linalg.norm(fig.joints[n.index(a)] - fig.joints[n.index(b)])

    assert length(long, "tail2", "tail_end") == pytest.approx(1.4 * length(base, "tail2", "tail_end"))
    assert length(long, "hips", "tail1") == pytest.approx(length(base, "hips", "tail1"))
    assert np.ptp(long.vertices[:, 1]) > np.ptp(base.vertices[:, 1]) + 20.0


def test_joint_radii_are_the_depth_below_the_surface():
    fig = figure("humanoid", "rest")
    assert [n["radius"] for n in fig.skeleton_json()["nodes"]] == list(fig.joint_radii)
    # a hand or foot end is the centre of its round cone's 5 mm end cap
    for end in ("l_hand_end", "r_hand_end", "l_foot_end", "r_foot_end"):
        assert fig.joint_radii[fig.joint_names.index(end)] == pytest.approx(5.0, abs=0.4)
    assert np.allclose(fig.joint_radii, -signed_distance(fig, fig.joints), atol=1e-3)


def test_bad_requests_name_what_is_wrong():
    with pytest.raises(FigureError, match="unknown body 'robot'"):
        make_figure("robot")
    with pytest.raises(FigureError, match="unknown pose 'dance'"):
        make_figure("humanoid", "dance")
    with pytest.raises(FigureError, match="unknown joint 'l_tail'"):
        make_figure("humanoid", angles={"l_tail": (0, 0, 0)})
    with pytest.raises(FigureError, match="l_elbow"):
        make_figure("humanoid", angles={"l_elbow": (0, 1)})
    with pytest.raises(FigureError, match="head_end"):
        make_figure("humanoid", angles={"head_end": (0, 0, 1)})
    with pytest.raises(FigureError, match="unknown proportion 'tail_length'"):
        make_figure("humanoid", proportions={"tail_length": 1.2})
    with pytest.raises(FigureError, match="arm_length=3.0"):
        make_figure("humanoid", proportions={"arm_length": 3.0})
    with pytest.raises(FigureError, match="resolution_mm"):
        make_figure("humanoid", resolution_mm=0.0)


def test_a_pose_that_makes_parts_touch_is_refused():
    # The left arm swung in against the side: the hand touches the hip and the mesh gains a
    # handle that the ground-truth skeleton does not have.
    with pytest.raises(FigureError, match="genus"):
        make_figure("humanoid", angles={"l_shoulder": (0.0, 0.6, 0.0)}, resolution_mm=3.0)


def test_same_arguments_give_identical_figures():
    a = make_figure("humanoid", "crouch", resolution_mm=3.0)
    b = make_figure("humanoid", "crouch", resolution_mm=3.0)
    for name in ("vertices", "faces", "albedo", "joints", "weights", "local_rotations"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.skeleton_json() == b.skeleton_json()


def test_albedo_varies_per_part_and_is_never_black():
    fig = figure("humanoid", "rest")
    assert fig.albedo.shape == (len(fig.vertices),)
    assert fig.albedo.min() > 0.5 and fig.albedo.max() <= 1.0
    assert np.ptp(fig.albedo) > 0.1


def test_save_writes_mesh_skeleton_and_weights(tmp_path):
    fig = figure("humanoid", "hand_on_hip")
    fig.save(tmp_path / "fig")
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "fig" / "mesh.ply"))
    assert len(mesh.vertices) == len(fig.vertices) and len(mesh.triangles) == len(fig.faces)
    assert np.allclose(np.asarray(mesh.vertex_colors)[:, 0], fig.albedo, atol=1 / 255)
    assert (tmp_path / "fig" / "mesh.ply").read_bytes().startswith(b"ply\nformat binary")
    sk = json.loads((tmp_path / "fig" / "skeleton.json").read_text())
    assert sk == json.loads(json.dumps(fig.skeleton_json()))
    data = np.load(tmp_path / "fig" / "weights.npz")
    assert np.array_equal(data["weights"], fig.weights)
    assert list(data["joint_names"]) == fig.joint_names
    idx, w = fig.top4()
    assert np.array_equal(data["indices"], idx) and np.array_equal(data["top4"], w)


def test_sample_cloud_lies_on_the_surface_and_is_uniform_by_area():
    fig = figure("humanoid", "rest")
    pts, nrm = sample_cloud(fig, 20000, seed=3)
    assert pts.shape == nrm.shape == (20000, 3)
    assert np.abs(signed_distance(fig, pts)).max() < 0.05
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0)
    # normals point outwards: a step along them leaves the body
    assert np.mean(signed_distance(fig, pts + 0.5 * nrm) > 0) > 0.99
    # uniform by area: the share of points above the pelvis matches the share of area there
    mesh = o3d_mesh(fig)
    upper = fig.vertices[fig.faces].mean(axis=1)[:, 2] > fig.joints[fig.root, 2]
    tri = fig.vertices[fig.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area.sum() == pytest.approx(mesh.get_surface_area())
    share = area[upper].sum() / area.sum()
    assert np.mean(pts[:, 2] > fig.joints[fig.root, 2]) == pytest.approx(share, abs=0.02)


def test_sample_cloud_noise_has_the_asked_deviation():
    fig = figure("humanoid", "rest")
    clean, _ = sample_cloud(fig, 30000, seed=5)
    noisy, _ = sample_cloud(fig, 30000, noise_mm=0.4, seed=5)
    d = noisy - clean
    assert np.std(d, axis=0) == pytest.approx([0.4] * 3, rel=0.03)
    assert np.abs(np.mean(d, axis=0)).max() < 0.02


def test_sample_cloud_holes_remove_the_asked_fraction_in_patches():
    fig = figure("humanoid", "rest")
    full, _ = sample_cloud(fig, 60000, seed=11)
    holed, _ = sample_cloud(fig, 30000, missing_fraction=0.25, seed=11, hole_radius_mm=20.0)
    assert len(holed) == 30000
    gap, _ = cKDTree(holed).query(full)
    # points of the full cloud far from the holed one are the holes; the band within 3 mm of
    # a hole's rim is counted as covered, so the measured fraction is a little low
    missing = np.mean(gap > 3.0)
    assert 0.18 < missing < 0.26
    # patches, not scattered points: the missing points come in few large clusters
    lost = full[gap > 3.0]
    labels = np.asarray(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(lost)).cluster_dbscan(eps=3.0, min_points=1)
    )
    assert labels.max() + 1 < 40


def test_sample_cloud_is_deterministic_and_checks_its_arguments():
    fig = figure("humanoid", "walk")
    a = sample_cloud(fig, 5000, noise_mm=0.3, missing_fraction=0.1, seed=2)
    b = sample_cloud(fig, 5000, noise_mm=0.3, missing_fraction=0.1, seed=2)
    c = sample_cloud(fig, 5000, noise_mm=0.3, missing_fraction=0.1, seed=3)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    with pytest.raises(FigureError, match="missing_fraction"):
        sample_cloud(fig, 100, missing_fraction=1.0)
    with pytest.raises(FigureError, match="noise_mm"):
        sample_cloud(fig, 100, noise_mm=-1.0)
    with pytest.raises(FigureError, match="n must be"):
        sample_cloud(fig, 0)


def test_every_body_plan_is_consistent():
    for name, plan in BODIES.items():
        tree = plan.tree()
        assert plan.name == name
        for pose, angles in plan.poses.items():
            for joint in angles:
                tree.index(joint)
        for pose, edges in plan.loops.items():
            assert pose in plan.poses


def test_round_cone_distance_is_exact_outside_and_negative_inside():
    rng = np.random.default_rng(0)
    cone = RoundCone(np.array([0.0, 0.0, 0.0]), np.array([30.0, 10.0, -5.0]), 8.0, 3.0, joint=0)
    p = rng.uniform(-30, 60, (4000, 3))
    # A round cone is the union of the spheres interpolated between its end spheres, so the
    # distance outside is the smallest distance to one of them.
    t = np.linspace(0.0, 1.0, 4001)
    centres = np.outer(t, cone.b - cone.a)
    radii = cone.ra + t * (cone.rb - cone.ra)
    brute = np.min(np.linalg.norm(p[:, None] - centres[None], axis=2) - radii, axis=1)
    sd = cone.sdf(p)
    outside = brute > 0
    assert np.allclose(sd[outside], brute[outside], atol=1e-3)
    assert np.all(sd[~outside] <= 1e-3)


def test_a_sphere_is_meshed_to_its_radius_and_volume():
    sphere = Ellipsoid(np.array([5.0, -3.0, 20.0]), np.eye(3), np.array([10.0, 10.0, 10.0]), joint=0)
    v, f = mesh_parts([sphere], blend_mm=2.0, resolution_mm=1.0)
    r = np.linalg.norm(v - sphere.centre, axis=1)
    assert np.abs(r - 10.0).max() < 0.05
    tri = v[f]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert volume == pytest.approx(4 / 3 * np.pi * 1000, rel=0.01)
    assert len(v) - len(f) * 3 // 2 + len(f) == 2


def test_parts_that_do_not_overlap_are_an_error():
    a = Ellipsoid(np.zeros(3), np.eye(3), np.full(3, 10.0), joint=0)
    b = Ellipsoid(np.array([40.0, 0, 0]), np.eye(3), np.full(3, 10.0), joint=1)
    with pytest.raises(FigureError, match="falls apart into 2 pieces"):
        mesh_parts([a, b], blend_mm=2.0, resolution_mm=2.0)


def test_forward_kinematics_of_a_planar_chain():
    tree = JointTree(
        names=("a", "b", "c"),
        parents=np.array([-1, 0, 1]),
        rest=np.array([[0.0, 0, 0], [10.0, 0, 0], [10.0, 0, -5.0]]),
    )
    local = tree.rotations_from_angles({"a": (0, 0, np.pi / 2), "b": (0, np.pi / 2, 0)})
    pos, rot = tree.forward_kinematics(local)
    # a turns b to +y; b's own turn about y takes c from -z to -x in b's frame, i.e. to -y
    assert np.allclose(pos, [[0, 0, 0], [0, 10, 0], [0, 5, 0]])
    assert np.allclose(rot[2], rot[1]) and np.allclose(rot[1], local[0] @ local[1])
    assert tree.descendants(1).tolist() == [False, False, True]
    with pytest.raises(FigureError, match="exactly one root"):
        JointTree(names=("a", "b"), parents=np.array([-1, -1]), rest=np.zeros((2, 3)))


def test_the_skeleton_stage_reads_the_ground_truth_skeleton():
    from skeleton.model import Skeleton

    fig = figure("humanoid", "hand_on_hip")
    sk = Skeleton.from_json(fig.skeleton_json(), source="hand_on_hip")
    assert np.allclose(sk.nodes, fig.joints)
    assert len(sk.edges) == len(fig.bones) + 1 and sk.root == fig.root
    assert np.allclose(sk.radii, fig.joint_radii)


def test_skinning_the_rest_mesh_with_the_ground_truth_lands_on_the_posed_surface():
    # Linear blend skinning with the true weights and the true joint transforms carries the
    # rest mesh onto the posed body: exactly where one joint dominates, nearly at the joints.
    rest, posed = figure("humanoid", "rest"), figure("humanoid", "walk")
    w = rest.weights.astype(np.float64)
    offsets = rest.vertices[:, None, :] - rest.rest_joints[None]
    carried = posed.joints[None] + np.einsum("jab,vjb->vja", posed.global_rotations, offsets)
    skinned = np.einsum("vj,vjk->vk", w, carried)
    miss = np.abs(posed.field(skinned))
    rigid = w.max(axis=1) > 0.99
    assert rigid.mean() > 0.5
    assert miss[rigid].max() < 0.15 * RES  # the meshing error of the rest mesh
    assert np.percentile(miss, 95) < 0.15 * RES and miss.max() < 1.5
