"""A posed procedural figure with its ground truth: mesh, skeleton, skin weights.

`make_figure` poses a body plan (`sim.figures.bodies`) by forward kinematics
(`sim.figures.rig_model`), builds its parts around the posed bones, meshes their smooth union
(`sim.figures.surface`), computes skin weights (`sim.figures.weights`) and places the figure
on the turntable: lowest point of the body at z = 0, the xy centre of its bounding box on the
z axis. The placement is computed from the parts, not from the mesh, so the joints do not
depend on the meshing resolution.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from sim.figures.bodies import BODIES, BodyPlan, ConeSpec, EllipsoidSpec, scaled_plan
from sim.figures.errors import FigureError
from sim.figures.reach import solve_reach
from sim.figures.rig_model import JointTree
from sim.figures.surface import (
    Ellipsoid,
    Part,
    RoundCone,
    mesh_parts,
    parts_bounds,
    union_field,
)
from sim.figures.weights import skin_weights, top_weights

SKELETON_FORMAT = "scanrig.skeleton/v1"
DEFAULT_RESOLUTION_MM = 1.5


@dataclass(frozen=True)
class Figure:
    """A posed figure. All coordinates in mm, world (turntable) frame, z up.

    Attributes
    ----------
    body, pose : str
        Body plan name and pose name (``"custom"`` when only angles were given).
    vertices : (V, 3) float64
    faces : (F, 3) int32, outward (counter-clockwise seen from outside)
    albedo : (V,) float64 in (0, 1], smoothly varied per body part
    joint_names : list of str, length J
    joints : (J, 3) float64, posed joint positions
    parents : (J,) int64, -1 for the root
    bones : list of (parent, child) index pairs
    extra_edges : list of (i, j) skeleton edges that close a loop in this pose
    local_rotations : (J, 3, 3) float64, rotation of each joint relative to rest, in its
        parent's frame (see `sim.figures.rig_model`)
    global_rotations : (J, 3, 3) float64, rotation of each joint frame relative to rest, so a
        rest point ``x`` carried by joint ``j`` goes to ``joints[j] + G[j] @ (x - rest_joints[j])``
    rest_joints : (J, 3) float64, joints of the same body in the rest pose, placed on the
        turntable like ``make_figure(body, "rest", proportions=...)`` places them
    weights : (V, J) float32, rows sum to 1
    joint_radii : (J,) float64, distance from each joint to the mesh, mm
    parts : the posed body parts (round cones and ellipsoids, `sim.figures.surface`)
    blend_mm : their smooth-union blend width, mm
    height_mm : float, height of the mesh above the table
    """

    body: str
    pose: str
    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    joint_names: list[str]
    joints: np.ndarray
    parents: np.ndarray
    bones: list[tuple[int, int]]
    extra_edges: list[tuple[int, int]]
    local_rotations: np.ndarray
    global_rotations: np.ndarray
    rest_joints: np.ndarray
    weights: np.ndarray
    joint_radii: np.ndarray
    parts: list[Part]
    blend_mm: float

    @property
    def height_mm(self) -> float:
        """Height of the highest vertex above the table (z = 0), mm."""
        return float(self.vertices[:, 2].max())

    @property
    def root(self) -> int:
        """Index of the root joint."""
        return int(np.flatnonzero(self.parents < 0)[0])

    def field(self, points: np.ndarray) -> np.ndarray:
        """The implicit body field at ``points`` (N, 3), mm: (N,) negative inside, zero on
        the true surface that the mesh approximates, about the distance to it nearby."""
        return union_field(np.asarray(points, dtype=float).reshape(-1, 3), self.parts, self.blend_mm)

    def top4(self) -> tuple[np.ndarray, np.ndarray]:
        """The four strongest joints per vertex: indices (V, 4) int32, weights (V, 4) float32."""
        return top_weights(self.weights, 4)

    def skeleton_json(self) -> dict:
        """Ground-truth skeleton in the ``scanrig.skeleton/v1`` format.

        Nodes are the joints (``kind`` "end" for the nodes of degree 1, else "joint";
        ``radius`` the joint's depth below the surface, mm); edges are the bones plus the
        loop-closing edges of the pose.
        """
        edges = [list(e) for e in self.bones] + [list(e) for e in self.extra_edges]
        degree = np.bincount(np.array(edges).ravel(), minlength=len(self.joint_names))
        nodes = [
            {
                "id": i,
                "xyz": [float(v) for v in self.joints[i]],
                "name": name,
                "kind": "end" if degree[i] == 1 else "joint",
                "radius": float(self.joint_radii[i]),
            }
            for i, name in enumerate(self.joint_names)
        ]
        return {
            "format": SKELETON_FORMAT,
            "units": "mm",
            "root": self.root,
            "nodes": nodes,
            "edges": [[int(a), int(b)] for a, b in edges],
        }

    def save(self, directory: str | Path) -> Path:
        """Write ``mesh.ply`` (binary, grey vertex colours = albedo), ``skeleton.json`` and
        ``weights.npz`` (weights, joint_names, parents, indices and top4 of the four strongest
        joints) into ``directory`` (created if missing). Returns the directory."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.faces)
        )
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(self.albedo[:, None], 3, axis=1))
        mesh.compute_vertex_normals()
        if not o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh, write_ascii=False):
            raise FigureError(f"could not write {out / 'mesh.ply'}")
        (out / "skeleton.json").write_text(json.dumps(self.skeleton_json(), indent=1))
        indices, top4 = self.top4()
        np.savez_compressed(
            out / "weights.npz",
            weights=self.weights,
            joint_names=np.array(self.joint_names),
            parents=self.parents,
            indices=indices,
            top4=top4,
        )
        return out


def list_bodies() -> dict[str, list[str]]:
    """Body names and, for each, its pose names."""
    return {name: list(plan.poses) for name, plan in BODIES.items()}


def _plan(body: str) -> BodyPlan:
    try:
        return BODIES[body]
    except KeyError:
        raise FigureError(f"unknown body {body!r}; bodies are {', '.join(BODIES)}") from None


def _posed_parts(
    tree: JointTree, cones: list[ConeSpec], ellipsoids: list[EllipsoidSpec], local: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[Part]]:
    """Posed joints (J, 3), global rotations (J, 3, 3) and body parts, before placement."""
    joints, rot = tree.forward_kinematics(local)
    parts: list[Part] = []
    for c in cones:
        i, j = tree.index(c.start), tree.index(c.end)
        parts.append(RoundCone(joints[i], joints[j], c.r_start, c.r_end, i))
    for e in ellipsoids:
        j = tree.index(e.joint)
        centre = joints[j] + rot[j] @ (np.array(e.centre) - tree.rest[j])
        parts.append(Ellipsoid(centre, rot[j], np.array(e.semi_axes), j))
    return joints, rot, parts


def _placement(parts: list[Part]) -> np.ndarray:
    lo, hi = parts_bounds(parts)
    return np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])


def _translated(part: Part, t: np.ndarray) -> Part:
    if isinstance(part, RoundCone):
        return RoundCone(part.a + t, part.b + t, part.ra, part.rb, part.joint)
    return Ellipsoid(part.centre + t, part.rotation, part.semi_axes, part.joint)


def make_figure(
    body: str,
    pose: str | None = None,
    angles: Mapping[str, Sequence[float]] | None = None,
    proportions: Mapping[str, float] | None = None,
    resolution_mm: float = DEFAULT_RESOLUTION_MM,
) -> Figure:
    """Build a posed figure with its ground truth.

    Parameters
    ----------
    body : str
        ``"humanoid"`` or ``"quadruped"`` (see `list_bodies`).
    pose : str, optional
        A named pose of the body; default ``"rest"``.
    angles : mapping joint name -> (rx, ry, rz), optional
        Joint angles in radians, XYZ extrinsic Euler in the joint's rest frame (world axes),
        relative to rest; they replace the named pose's angles for the joints they name.
    proportions : mapping name -> factor, optional
        E.g. ``{"arm_length": 1.15, "leg_length": 0.9, "girth": 1.1}``; factors in [0.5, 2].
        See ``BODIES[body].proportions`` for the names.
    resolution_mm : float
        Marching-cubes voxel size, mm. The humanoid at rest has about 55k triangles at the
        default 1.5 mm, 194k at 0.8 mm, 254k at 0.7 mm (the triangle count goes as 1/res²);
        every pose keeps its topology down to 6 mm, the coarsest tested.

    Returns
    -------
    Figure

    Raises
    ------
    FigureError
        Unknown body, pose, joint or proportion; bad angles; or a pose in which body parts
        touch so that the mesh's genus differs from the number of skeleton loops (the
        ground truth would be wrong).
    """
    plan = _plan(body)
    pose_name = "rest" if pose is None else pose
    if pose_name not in plan.poses:
        raise FigureError(f"{body}: unknown pose {pose_name!r}; poses are {', '.join(plan.poses)}")
    tree, cones, ellipsoids = scaled_plan(plan, proportions)
    merged = dict(plan.poses[pose_name])
    merged.update(angles or {})
    local = tree.rotations_from_angles(merged)
    if pose_name in plan.reaches:
        local = solve_reach(tree, local, plan.reaches[pose_name], ellipsoids)
        # angles the caller gives win over the solved ones
        given = tree.rotations_from_angles(dict(angles or {}))
        for name in angles or {}:
            local[tree.index(name)] = given[tree.index(name)]
    joints, rot, parts = _posed_parts(tree, cones, ellipsoids, local)
    t = _placement(parts)
    parts = [_translated(p, t) for p in parts]
    joints = joints + t

    rest_joints, _, rest_parts = _posed_parts(
        tree, cones, ellipsoids, tree.rotations_from_angles({})
    )
    rest_joints = rest_joints + _placement(rest_parts)

    vertices, faces = mesh_parts(parts, plan.blend_mm, resolution_mm)
    extra = [(tree.index(a), tree.index(b)) for a, b in plan.loops.get(pose_name, ())]
    euler = len(vertices) - len(faces) * 3 // 2 + len(faces)
    genus = (2 - euler) / 2
    if genus != len(extra):
        what = "angles " + repr(dict(angles)) if angles else "pose " + repr(pose_name)
        raise FigureError(
            f"{body} {what}: the mesh has genus {genus:g} but the skeleton has {len(extra)} "
            f"loop(s); body parts touch (or a loop does not close) at resolution {resolution_mm} mm"
        )
    weights = skin_weights(vertices, parts, len(tree.names))
    albedo = weights.astype(np.float64) @ _part_albedo(len(tree.names))
    return Figure(
        body=body,
        pose=pose_name if not angles else ("custom" if pose is None else f"{pose_name}+angles"),
        vertices=vertices,
        faces=faces,
        albedo=albedo,
        joint_names=list(tree.names),
        joints=joints,
        parents=tree.parents.astype(np.int64),
        bones=tree.bones,
        extra_edges=extra,
        local_rotations=local,
        global_rotations=rot,
        rest_joints=rest_joints,
        weights=weights,
        joint_radii=_distance_to_mesh(joints, vertices, faces),
        parts=parts,
        blend_mm=plan.blend_mm,
    )


def _distance_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), faces.astype(np.uint32))
    return scene.compute_distance(points.astype(np.float32)).numpy().astype(np.float64)


def _part_albedo(n_joints: int) -> np.ndarray:
    """Albedo per joint in [0.6, 0.9]: a fixed low-discrepancy sequence (golden ratio), so
    neighbouring parts differ slightly and the result is reproducible."""
    return 0.6 + 0.3 * np.mod(np.arange(n_joints) * 0.6180339887498949, 1.0)
