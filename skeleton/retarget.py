"""The transfer command's work, from files to files: load an animation (BVH or glTF), carry
it onto a target skeleton, and write BVH, or glTF binary with the target mesh skinned by
transferred (or nearest-bone) weights."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from skeleton.animation import Animation
from skeleton.bvh import read_bvh
from skeleton.errors import InputError
from skeleton.gltf import read_gltf_animation, read_gltf_skin, write_glb
from skeleton.model import Skeleton
from skeleton.skinning import bone_weights, segment_distances
from skeleton.transfer import TransferResult, transfer_animation


def load_animation(path: str | Path, clip: str | None = None, unit_mm: float | None = None) -> Animation:
    """An animation from BVH (file units × `unit_mm`, default 10: CMU units) or glTF (clip
    name or index, default the first; units × `unit_mm`, default 1000: metres)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        return Animation.from_bvh(read_bvh(path), scale=10.0 if unit_mm is None else unit_mm)
    if suffix in (".glb", ".gltf"):
        which: int | str = 0 if clip is None else (int(clip) if clip.isdigit() else clip)
        return read_gltf_animation(path, which, scale=1000.0 if unit_mm is None else unit_mm)
    raise InputError(f"{path}: animation must be .bvh, .glb or .gltf")


def as_animation(result: TransferResult) -> Animation:
    """A transfer result as an animation of its own joints (for a second transfer)."""
    from scipy.spatial.transform import Rotation
    rig, _ = result.joint_rig()
    F, J = rig.rotations.shape[:2]
    quats = Rotation.from_matrix(rig.rotations.reshape(-1, 3, 3)).as_quat().reshape(F, J, 4)
    return Animation(rig.names, rig.parents, rig.rest, quats, rig.root_positions, rig.times)


def _read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d
    mesh = o3d.io.read_triangle_mesh(str(path))
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(v) == 0 or len(f) == 0:
        raise InputError(f"{path}: no triangle mesh read")
    return v, f


def skin(res: TransferResult, vertices: np.ndarray, faces: np.ndarray, target_nodes: np.ndarray,
         target_edges: np.ndarray, source: tuple | None = None):
    """Skin weights binding a target mesh to the rig of a transfer result.

    Parameters
    ----------
    res : TransferResult
        The animation carried onto the target skeleton (`target_nodes`, `target_edges`).
    vertices, faces : (V, 3) mm, (F, 3)
        The target mesh in the target skeleton's rest pose.
    source : (vertices, faces, weights, rest), optional
        A skinned source (`skeleton.gltf.read_gltf_skin`) whose weights are carried over by
        skeleton texture mapping (`skeleton.stm`); without it, nearest-bone weights.

    Returns
    -------
    rig : JointRig
        ``res.joint_rig()``.
    joints : (V, 4) int ndarray
        Rig joints influencing each vertex.
    weights : (V, 4) float ndarray
        Their weights, rows summing to 1.
    info : dict
        ``method``, and for a texture transfer ``reliable_fraction`` (vertices whose texel
        could be trusted; the others got nearest-bone weights).
    """
    bones = np.flatnonzero(res.parents >= 0)
    heads, tails = res.rest[res.parents[bones]], res.rest[bones]
    if source is not None:
        from skeleton.stm import transfer_skin_weights
        wt = transfer_skin_weights(*source, vertices, faces, target_nodes, target_edges, target_root=res.root)
        # The texture transfer has its own subdivided tree: carry each of its bones to the
        # bone of this transfer that holds its midpoint.
        other = wt.transfer
        mid = 0.5 * (other.rest[np.maximum(other.parents, 0)] + other.rest)
        d, _ = segment_distances(mid, heads, tails)
        b4, w4 = bones[d.argmin(axis=1)][wt.bones], wt.weights
        info = {"method": "skeleton texture mapping", "reliable_fraction": float(wt.reliable.mean())}
    else:
        idx, w4 = bone_weights(vertices, heads, tails)
        b4, info = bones[idx], {"method": "nearest bones"}
    rig, carrier = res.joint_rig()
    return rig, carrier[b4], w4, info


def run_transfer(animation: str, target: str, out: str, *, clip: str | None = None,
                 source_skeleton: str | None = None, mesh: str | None = None,
                 weights: str | None = None, unit_mm: float | None = None) -> dict:
    """Transfer `animation` onto the skeleton in `target` and write `out` (.bvh or .glb).

    `source_skeleton`, when given, is a skeleton the animation is carried onto first (for
    instance the extracted skeleton of the model the motion was made for). A `.glb` needs the
    target `mesh`; its skin weights come from `weights` (a skinned glTF source, by skeleton
    texture mapping) or, without it, from the nearest bones."""
    t0 = time.perf_counter()
    anim = load_animation(animation, clip, unit_mm)
    if source_skeleton:
        s = Skeleton.load(source_skeleton)
        anim = as_animation(transfer_animation(anim, s.nodes, s.edges))
    tgt = Skeleton.load(target)
    res = transfer_animation(anim, tgt.nodes, tgt.edges)
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    report = {"out": str(out_path), "frames": int(len(res.times)), "target_nodes": int(len(res.rest)),
              "driven_bones": int((res.source_joint >= 0).sum())}
    if out_path.suffix.lower() == ".bvh":
        res.save_bvh(out_path)
    elif out_path.suffix.lower() == ".glb":
        if not mesh:
            raise InputError("a .glb output needs --mesh TARGET.ply")
        verts, faces = _read_mesh(mesh)
        source = read_gltf_skin(weights, scale=1000.0 if unit_mm is None else unit_mm) if weights else None
        rig, joints4, w4, report["weights"] = skin(res, verts, faces, tgt.nodes, tgt.edges, source)
        write_glb(out_path, rig, verts, faces, joints4, w4)
    else:
        raise InputError(f"{out}: output must be .bvh or .glb")
    report["seconds"] = round(time.perf_counter() - t0, 2)
    return report
