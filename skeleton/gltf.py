"""glTF 2.0 at the edge of `skeleton`: skin animations in, skinned animated binaries out.

glTF is y up and in metres; the world is z up and in millimetres. Reading, `to_world`
rotates y up to z up and `scale` converts file units to mm; writing does the inverse.

Reading (`read_gltf_animation`) evaluates one animation of a skin at the union of its key
times (LINEAR samplers: slerp for rotations, lerp for translations; STEP holds) and returns
an `Animation` whose rest pose is the skin's bind pose (from its inverse bind matrices).

Writing (`write_glb`) takes a `JointRig` (joints with rest positions and per-frame global
rotations, as `skeleton.transfer.TransferResult.joint_rig` gives), a triangle mesh bound to it
by up to four joints per vertex, and writes one `.glb` with the mesh, the skin (joints,
inverse bind matrices, JOINTS_0 / WEIGHTS_0) and the animation (LINEAR rotation channels for
every joint, translation for the root).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from skeleton.animation import Y_UP_TO_Z_UP, Animation
from skeleton.errors import SkeletonError


class GltfError(SkeletonError):
    """A glTF file cannot be used; the message names the part."""


@dataclass
class JointRig:
    """Joints for export: a tree of joints each carrying its own rotation.

    Attributes
    ----------
    names : list of str
    parents : (J,) int ndarray
        Parents precede children; -1 for the root.
    rest : (J, 3) float ndarray
        Rest (bind) positions, world frame, mm.
    rotations : (F, J, 3, 3) float ndarray
        Global rotation of each joint relative to rest, per frame.
    root_positions : (F, 3) float ndarray
        Root joint position per frame, mm.
    times : (F,) float ndarray
        Seconds.
    """

    names: list[str]
    parents: np.ndarray
    rest: np.ndarray
    rotations: np.ndarray
    root_positions: np.ndarray
    times: np.ndarray

    def local_rotations(self) -> np.ndarray:
        """(F, J, 3, 3) rotations relative to the parent joint."""
        local = np.empty_like(self.rotations)
        for j, p in enumerate(self.parents):
            local[:, j] = self.rotations[:, j] if p < 0 else (
                np.swapaxes(self.rotations[:, p], -1, -2) @ self.rotations[:, j])
        return local


def _accessor_data(gltf, blob: bytes, index: int) -> np.ndarray:
    import pygltflib as g
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    comps = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    dtype = {g.FLOAT: np.float32, g.UNSIGNED_SHORT: np.uint16, g.UNSIGNED_BYTE: np.uint8,
             g.UNSIGNED_INT: np.uint32, g.SHORT: np.int16, g.BYTE: np.int8}[acc.componentType]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    item = np.dtype(dtype).itemsize * comps
    stride = view.byteStride or item
    raw = np.frombuffer(blob, np.uint8, count=stride * (acc.count - 1) + item, offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, (acc.count, item), (stride, 1))
    data = np.ascontiguousarray(rows).view(dtype).reshape(acc.count, comps)
    if acc.normalized:
        data = data.astype(np.float64) / np.iinfo(dtype).max
    return data.astype(np.float64) if dtype == np.float32 else data


def read_gltf_animation(path: str | Path, animation: int | str = 0, *,
                        to_world: np.ndarray = Y_UP_TO_Z_UP, scale: float = 1000.0) -> Animation:
    """One animation of a glTF file's first skin, in the world frame.

    Parameters
    ----------
    path : str or Path
        `.gltf` (with its buffers beside it) or `.glb`.
    animation : int or str
        Index or name of the animation.
    to_world, scale
        Axes and unit conversion (default y up → z up, metres → mm). The Khronos Fox is in
        centimetre-like units: give ``scale=10``.
    """
    import pygltflib

    path = Path(path)
    try:
        gltf = pygltflib.GLTF2().load(str(path))
    except Exception as e:  # pygltflib raises plain exceptions of several kinds
        raise GltfError(f"{path}: not a readable glTF file: {e}") from None
    if not gltf.skins:
        raise GltfError(f"{path}: has no skin")
    names = [a.name for a in gltf.animations]
    try:
        anim = gltf.animations[animation if isinstance(animation, int) else names.index(animation)]
    except (IndexError, ValueError):
        raise GltfError(f"{path}: no animation {animation!r}; it has {names}") from None
    blob = gltf.binary_blob()
    if blob is None:
        blob = b"".join(Path(path.parent, b.uri).read_bytes() for b in gltf.buffers)
    skin = gltf.skins[0]
    joints = list(skin.joints)
    index = {n: i for i, n in enumerate(joints)}
    parents = np.full(len(joints), -1)
    for n, node in enumerate(gltf.nodes):
        for c in node.children or []:
            if c in index and n in index:
                parents[index[c]] = index[n]
    # Bind pose: global joint transforms are the inverses of the inverse bind matrices.
    ibm = _accessor_data(gltf, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    bind = np.linalg.inv(ibm)
    # Default TRS of each joint, then the animation's channels on top.
    keys: set[float] = set()
    channels = []
    for ch in anim.channels:
        if ch.target.node not in index or ch.target.path not in ("rotation", "translation"):
            continue
        s = anim.samplers[ch.sampler]
        t = _accessor_data(gltf, blob, s.input)[:, 0]
        v = _accessor_data(gltf, blob, s.output)
        keys.update(t.tolist())
        channels.append((index[ch.target.node], ch.target.path, t, v, s.interpolation))
    times = np.array(sorted(keys)) if keys else np.zeros(1)
    F, J = len(times), len(joints)
    T = np.zeros((F, J, 3))
    R = np.zeros((F, J, 4))
    for j, n in enumerate(joints):
        node = gltf.nodes[n]
        if node.matrix:
            M = np.array(node.matrix).reshape(4, 4).T
            T[:, j], R[:, j] = M[:3, 3], Rotation.from_matrix(M[:3, :3]).as_quat()
        else:
            T[:, j] = node.translation or [0, 0, 0]
            R[:, j] = node.rotation or [0, 0, 0, 1]
    for j, what, t, v, interp in channels:
        tt = np.clip(times, t[0], t[-1])
        if interp == "CUBICSPLINE":
            v = v[1::3]  # keep the values, drop the tangents
        if interp == "STEP":
            k = np.clip(np.searchsorted(t, tt, side="right") - 1, 0, len(t) - 1)
            vals = v[k]
        elif what == "rotation":
            vals = Slerp(t, Rotation.from_quat(v))(tt).as_quat() if len(t) > 1 else np.repeat(v, F, 0)
        else:
            vals = np.stack([np.interp(tt, t, v[:, c]) for c in range(3)], -1)
        (R if what == "rotation" else T)[:, j] = vals
    # Forward kinematics in the file frame (joints are listed parents first in skins we
    # accept; sort otherwise).
    order = _parents_first(parents)
    G = np.zeros((F, J, 3, 3))
    P = np.zeros((F, J, 3))
    Rm = Rotation.from_quat(R.reshape(-1, 4)).as_matrix().reshape(F, J, 3, 3)
    for j in order:
        p = parents[j]
        if p < 0:
            G[:, j], P[:, j] = Rm[:, j], T[:, j]
        else:
            G[:, j] = G[:, p] @ Rm[:, j]
            P[:, j] = P[:, p] + np.einsum("fij,fj->fi", G[:, p], T[:, j])
    C = np.asarray(to_world, float)
    bind_R = bind[:, :3, :3]
    rel = G @ np.swapaxes(bind_R, -1, -2)[None]          # global rotation relative to bind
    rel_w = C @ rel @ C.T
    # Re-index parents first, as `Animation` wants.
    remap = {j: k for k, j in enumerate(order)}
    new_parents = np.array([remap[parents[j]] if parents[j] >= 0 else -1 for j in order])
    rest = scale * bind[order, :3, 3] @ C.T
    quats = Rotation.from_matrix(rel_w[:, order].reshape(-1, 3, 3)).as_quat().reshape(F, J, 4)
    root = scale * P[:, order[0]] @ C.T
    node_names = [gltf.nodes[joints[j]].name or f"joint{j}" for j in order]
    return Animation(node_names, new_parents, rest, quats, root, times - times[0])


def _parents_first(parents: np.ndarray) -> list[int]:
    children: dict[int, list[int]] = {}
    for j, p in enumerate(parents):
        children.setdefault(int(p), []).append(j)
    order, stack = [], list(reversed(children.get(-1, [])))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children.get(j, [])))
    if len(order) != len(parents):
        raise GltfError("skin joints do not form a tree")
    return order


def write_glb(path: str | Path, rig: JointRig, vertices: np.ndarray, faces: np.ndarray,
              joints4: np.ndarray, weights4: np.ndarray, *, to_file: np.ndarray = Y_UP_TO_Z_UP.T,
              scale: float = 1e-3, name: str = "scanrig") -> None:
    """Write a skinned, animated mesh as glTF 2.0 binary.

    Parameters
    ----------
    rig : JointRig
    vertices : (V, 3) float ndarray
        Mesh in the rig's rest pose, world frame, mm.
    faces : (F, 3) int ndarray
    joints4 : (V, 4) int ndarray
        Indices into `rig.names` of the (up to) four joints moving each vertex.
    weights4 : (V, 4) float ndarray
        Their weights, rows summing to 1 (unused slots 0).
    to_file, scale
        World → file axes (default z up → y up) and mm → file units (default metres).
    """
    import pygltflib as g

    vertices, faces = np.asarray(vertices, float), np.asarray(faces, np.uint32)
    joints4 = np.asarray(joints4)
    weights4 = np.asarray(weights4, float)
    if joints4.shape != (len(vertices), 4) or weights4.shape != (len(vertices), 4):
        raise GltfError("joints4 and weights4 must be (V, 4), one row per vertex")
    if np.any(joints4 < 0) or np.any(joints4 >= len(rig.names)):
        raise GltfError("joints4 refers to a joint the rig does not have")
    weights4 = np.where(weights4 > 0, weights4, 0.0)
    # A joint named in two slots of a vertex (two source bones carried to one target bone)
    # gets their summed weight once: glTF allows one non-zero weight per joint and vertex.
    for c in range(1, 4):
        for d in range(c):
            same = (joints4[:, c] == joints4[:, d]) & (weights4[:, d] > 0)
            weights4[same, d] += weights4[same, c]
            weights4[same, c] = 0.0
    sums = weights4.sum(1, keepdims=True)
    if np.any(sums <= 0):
        raise GltfError(f"{int((sums <= 0).sum())} vertices have no skin weight")
    weights4 = (weights4 / sums).astype(np.float32)
    joints4 = np.where(weights4 > 0, joints4, 0)  # the spec wants unused slots zeroed

    C = np.asarray(to_file, float)
    pos = (scale * vertices @ C.T).astype(np.float32)
    tri = pos[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(pos)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    nlen = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = (normals / np.where(nlen > 0, nlen, 1.0)).astype(np.float32)
    normals[nlen[:, 0] == 0] = [0, 1, 0]
    rest = scale * rig.rest @ C.T
    offsets = np.array([rest[j] - (rest[p] if p >= 0 else 0) for j, p in enumerate(rig.parents)])
    ibm = np.zeros((len(rig.names), 4, 4), np.float32)
    ibm[:] = np.eye(4)
    ibm[:, :3, 3] = -rest
    local = C @ rig.local_rotations() @ C.T
    quats = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_quat().reshape(len(rig.times), -1, 4)
    quats = quats.astype(np.float32)
    root = int(np.flatnonzero(rig.parents < 0)[0])
    root_path = (scale * rig.root_positions @ C.T).astype(np.float32)
    times = (rig.times - rig.times[0]).astype(np.float32)

    blob = bytearray()
    views, accessors = [], []

    def add(data: np.ndarray, ctype: int, atype: str, target: int | None = None,
            minmax: bool = False) -> int:
        while len(blob) % 4:
            blob.append(0)
        raw = np.ascontiguousarray(data).tobytes()
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(raw), target=target))
        blob.extend(raw)
        flat = data.reshape(len(data), -1)
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=len(data), type=atype)
        if minmax:
            acc.min = flat.min(0).astype(float).tolist()
            acc.max = flat.max(0).astype(float).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    a_pos = add(pos, g.FLOAT, "VEC3", g.ARRAY_BUFFER, minmax=True)
    a_nrm = add(normals, g.FLOAT, "VEC3", g.ARRAY_BUFFER)
    a_jnt = add(joints4.astype(np.uint16), g.UNSIGNED_SHORT, "VEC4", g.ARRAY_BUFFER)
    a_wgt = add(weights4, g.FLOAT, "VEC4", g.ARRAY_BUFFER)
    a_idx = add(faces.reshape(-1), g.UNSIGNED_INT, "SCALAR", g.ELEMENT_ARRAY_BUFFER)
    a_ibm = add(ibm.transpose(0, 2, 1).reshape(-1, 16), g.FLOAT, "MAT4")
    a_time = add(times, g.FLOAT, "SCALAR", minmax=True)
    samplers, channels = [], []
    first_joint = 1  # node 0 is the mesh
    for j in range(len(rig.names)):
        a = add(quats[:, j], g.FLOAT, "VEC4")
        samplers.append(g.AnimationSampler(input=a_time, output=a, interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                           target=g.AnimationChannelTarget(node=first_joint + j, path="rotation")))
    a = add(root_path, g.FLOAT, "VEC3")
    samplers.append(g.AnimationSampler(input=a_time, output=a, interpolation="LINEAR"))
    channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                       target=g.AnimationChannelTarget(node=first_joint + root, path="translation")))

    nodes = [g.Node(name=name, mesh=0, skin=0)]
    for j, jn in enumerate(rig.names):
        kids = [first_joint + c for c, p in enumerate(rig.parents) if p == j]
        nodes.append(g.Node(name=jn, translation=offsets[j].astype(float).tolist(),
                            children=kids or None))
    prim = g.Primitive(attributes=g.Attributes(POSITION=a_pos, NORMAL=a_nrm, JOINTS_0=a_jnt,
                                               WEIGHTS_0=a_wgt), indices=a_idx, material=0)
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="scanrig"),
        scene=0,
        scenes=[g.Scene(nodes=[0, first_joint + root])],
        nodes=nodes,
        meshes=[g.Mesh(name=name, primitives=[prim])],
        materials=[g.Material(name="clay", pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=[0.8, 0.8, 0.8, 1.0], metallicFactor=0.0, roughnessFactor=0.9))],
        skins=[g.Skin(joints=[first_joint + j for j in range(len(rig.names))],
                      inverseBindMatrices=a_ibm, skeleton=first_joint + root)],
        animations=[g.Animation(name="transfer", samplers=samplers, channels=channels)],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(bytes(blob))
    gltf.save_binary(str(path))


def read_gltf_skin(path: str | Path, *, to_world: np.ndarray = Y_UP_TO_Z_UP,
                   scale: float = 1000.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, Animation]:
    """The first skinned mesh of a glTF file in its bind pose, as a weight-transfer source.

    Returns
    -------
    vertices : (V, 3) float ndarray, world frame, mm
    faces : (F, 3) int ndarray
    weights : (V, J) float ndarray
        Dense skin weights over the joints of the returned animation, rows summing to 1.
    rest : Animation
        The skin's joints in bind pose (one frame), ordered as `read_gltf_animation` orders
        them.
    """
    import pygltflib

    path = Path(path)
    try:
        gltf = pygltflib.GLTF2().load(str(path))
    except Exception as e:
        raise GltfError(f"{path}: not a readable glTF file: {e}") from None
    node = next((n for n in gltf.nodes if n.mesh is not None and n.skin is not None), None)
    if node is None:
        raise GltfError(f"{path}: has no skinned mesh")
    blob = gltf.binary_blob()
    if blob is None:
        blob = b"".join(Path(path.parent, b.uri).read_bytes() for b in gltf.buffers)
    prim = gltf.meshes[node.mesh].primitives[0]
    pos = _accessor_data(gltf, blob, prim.attributes.POSITION)
    if prim.indices is not None:
        faces = _accessor_data(gltf, blob, prim.indices).reshape(-1, 3).astype(int)
    else:
        faces = np.arange(len(pos)).reshape(-1, 3)
    if prim.attributes.JOINTS_0 is None or prim.attributes.WEIGHTS_0 is None:
        raise GltfError(f"{path}: the skinned mesh has no JOINTS_0 / WEIGHTS_0")
    j4 = _accessor_data(gltf, blob, prim.attributes.JOINTS_0).astype(int)
    w4 = _accessor_data(gltf, blob, prim.attributes.WEIGHTS_0).astype(float)
    # Same joint order as read_gltf_animation's (parents first), matched by node name.
    anim = read_gltf_animation(path, 0, to_world=to_world, scale=scale) if gltf.animations else None
    skin = gltf.skins[node.skin]
    names = [gltf.nodes[n].name for n in skin.joints]
    if anim is None or len(set(names)) != len(names):
        raise GltfError(f"{path}: needs an animation and uniquely named joints to order them")
    order = np.array([anim.names.index(n) for n in names])
    weights = np.zeros((len(pos), len(names)))
    for c in range(4):
        np.add.at(weights, (np.arange(len(pos)), order[j4[:, c]]), w4[:, c])
    weights /= np.maximum(weights.sum(1, keepdims=True), 1e-12)
    C = np.asarray(to_world, float)
    vertices = scale * pos @ C.T
    J = len(anim.names)
    rest = Animation(anim.names, anim.parents, anim.rest, np.tile([0.0, 0.0, 0.0, 1.0], (1, J, 1)),
                     anim.rest[[anim.root_joint]], np.zeros(1))
    return vertices, faces, weights, rest
