"""Animation transfer onto a matched skeleton (the paper's section 6.2).

1. The source skeleton (the animation's rest pose, zero-length bones merged) is scaled to
   the target's height and placed with its bone-length-weighted centroid on the target's
   (the paper's condition: both roots at the same place relative to their models). The
   source is turned about the vertical by the quarter turn that matches best, since a
   motion-capture file and a scan seldom face the same way.
2. The two skeletons are matched (Algorithm 1), target first, so that a source with extra
   branches (fingers, thumbs) leaves those unmatched.
3. Every matched pair of branches is subdivided where the source has a node the target lacks
   (`segments.subdivide`) and segment-mapped (`segments.map_segments`, Algorithm 6): each
   target bone gets the source bone that drives it.
4. Rest alignment: each target bone is rotated onto its source bone by the smallest rotation
   (the angle between them about their cross product: no twist about the bone axis).
5. Per keyframe, each target bone takes its source bone's global rotation (relative to the
   source's rest) after the rest alignment; positions follow by forward kinematics from the
   target root, whose path is the source's at the matched place. Target bones on branches
   that match nothing move rigidly with their parent bone.

The target keeps its own bone lengths; only rotations and the root path are transferred.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from skeleton.animation import Y_UP_TO_Z_UP, Animation, bone_skeleton
from skeleton.branches import adjacency, central_key_node
from skeleton.bvh import BvhMotion, motion_from_rotations, write_bvh
from skeleton.errors import SkeletonError
from skeleton.gltf import JointRig
from skeleton.matching import UNMATCHED, Match, match_skeletons
from skeleton.segments import arc_positions, map_segments, subdivide


@dataclass
class TransferResult:
    """A target skeleton animated by a transferred motion.

    Attributes
    ----------
    rest : (N, 3) float ndarray
        Target nodes in its rest pose (after subdivision), mm; nodes 0 … n_in − 1 are the
        input target's nodes, the rest were inserted.
    parents : (N,) int ndarray
        Target tree (breadth first from `root`); -1 for the root.
    root : int
    rotations : (F, N, 3, 3) float ndarray
        Global rotation relative to rest of the bone from ``parents[v]`` to v (identity for
        the root).
    positions : (F, N, 3) float ndarray
        Animated node positions, mm.
    times : (F,) float ndarray
        Seconds.
    source_joint : (N,) int ndarray
        Source joint whose rotation drives the bone into each node (-1: none, rigid).
    match : Match
        The target-onto-source match used.
    chains : list of (target chain, target arcs, source path, source arcs)
        Per matched branch: target node ids from the end nearer the root, their normalised
        arc positions, the source skeleton's node ids along the matched branch in the same
        direction, and theirs (see `skeleton.animation.bone_skeleton`).
    source_nodes : (M, 3) float ndarray
        The source skeleton's nodes as placed over the target (scaled, turned, centred), mm.
    align : (N, 3, 3) float ndarray
        Rest alignment of each target bone onto its source bone.
    placement : (scale, rotation (3, 3), source centre (3,), target centre (3,))
        How source coordinates were put over the target: ``x' = s R (x − c_s) + c_t``.
    """

    rest: np.ndarray
    parents: np.ndarray
    root: int
    rotations: np.ndarray
    positions: np.ndarray
    times: np.ndarray
    source_joint: np.ndarray
    match: Match
    chains: list[tuple[list[int], np.ndarray, np.ndarray, np.ndarray]]
    source_nodes: np.ndarray
    align: np.ndarray
    placement: tuple[float, np.ndarray, np.ndarray, np.ndarray]

    def place(self, x: np.ndarray) -> np.ndarray:
        """Source-frame points (..., 3) put over the target, as the source skeleton was."""
        s, R, c_s, c_t = self.placement
        return s * (np.asarray(x, float) - c_s) @ R.T + c_t

    def joint_rig(self) -> tuple[JointRig, np.ndarray]:
        """Joints for BVH or glTF, where a joint's rotation moves all its children: a node
        with one child bone is one joint carrying that bone; a branch node gets one
        zero-offset joint per child bone, each carrying its bone; leaves are end joints.

        Returns the rig and, per target node v, the index of the joint that carries the bone
        into v (-1 for the root), which is what skin weights of that bone bind to."""
        children: dict[int, list[int]] = {}
        for v, p in enumerate(self.parents):
            children.setdefault(int(p), []).append(v)
        F = len(self.times)
        names, parents, rest, rot = [], [], [], []
        carrier = np.full(len(self.rest), -1)

        def add(name: str, parent: int, at: np.ndarray, rotation: np.ndarray) -> int:
            names.append(name)
            parents.append(parent)
            rest.append(at)
            rot.append(rotation)
            return len(names) - 1

        eye = np.broadcast_to(np.eye(3), (F, 3, 3))
        queue = deque([(self.root, -1, eye)])
        while queue:
            v, parent_joint, into = queue.popleft()
            kids = children.get(v, [])
            if not kids:
                add(f"n{v}_end", parent_joint, self.rest[v], into)
            elif len(kids) == 1:
                j = add(f"n{v}", parent_joint, self.rest[v], self.rotations[:, kids[0]])
                carrier[kids[0]] = j
                queue.append((kids[0], j, self.rotations[:, kids[0]]))
            else:
                j = add(f"n{v}", parent_joint, self.rest[v], into)
                for c in kids:
                    k = add(f"n{v}_to_{c}", j, self.rest[v], self.rotations[:, c])
                    carrier[c] = k
                    queue.append((c, k, self.rotations[:, c]))
        rig = JointRig(names, np.array(parents), np.array(rest), np.stack(rot, axis=1),
                       self.positions[:, self.root], self.times)
        return rig, carrier

    def to_bvh(self, *, to_file: np.ndarray = Y_UP_TO_Z_UP.T, scale: float = 1.0) -> BvhMotion:
        """The transferred motion as BVH (y up by default, mm × `scale`); see `joint_rig`."""
        rig, _ = self.joint_rig()
        C = np.asarray(to_file, float)
        local = C @ rig.local_rotations() @ C.T
        root_pos = scale * rig.root_positions @ C.T
        offsets = np.array([rig.rest[j] - (rig.rest[p] if p >= 0 else 0.0)
                            for j, p in enumerate(rig.parents)])
        offsets = scale * offsets @ C.T
        F = len(self.times)
        dt = float(np.median(np.diff(self.times))) if F > 1 else 1.0 / 30
        return motion_from_rotations(rig.names, rig.parents, offsets, local, root_pos, dt)

    def save_bvh(self, path: str | Path) -> None:
        write_bvh(self.to_bvh(), path)


def _tree(n: int, edges: np.ndarray, root: int) -> tuple[np.ndarray, list[int]]:
    """Parents of a breadth-first tree over an undirected graph, and the visiting order;
    edges that close cycles are left out (the tree view's cut)."""
    adj = adjacency(n, edges)
    parents = np.full(n, -1)
    seen = np.zeros(n, bool)
    seen[root] = True
    order, queue = [], deque([root])
    while queue:
        u = queue.popleft()
        order.append(u)
        for w in adj[u]:
            if not seen[w]:
                seen[w] = True
                parents[w] = u
                queue.append(w)
    return parents, order


def _weighted_centroid(nodes: np.ndarray, edges: np.ndarray) -> np.ndarray:
    a, b = nodes[edges[:, 0]], nodes[edges[:, 1]]
    w = np.linalg.norm(b - a, axis=1)
    return ((a + b) / 2 * w[:, None]).sum(0) / max(w.sum(), 1e-12)


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def _minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction `a` onto direction `b`."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite: a half turn about any axis perpendicular to a.
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


#: A target bone shorter than this fraction of the target's extent has no direction to rotate.
MIN_BONE_FRACTION = 1e-6


def _check_target(nodes: np.ndarray, edges: np.ndarray) -> None:
    """Refuse a target skeleton the transfer cannot animate, naming the first problem."""
    if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) < 2:
        raise SkeletonError(f"target skeleton: nodes must be (N ≥ 2, 3), got {nodes.shape}")
    if not np.isfinite(nodes).all():
        raise SkeletonError(f"target skeleton: node {int(np.flatnonzero(~np.isfinite(nodes).all(1))[0])} "
                            "is not finite")
    if len(edges) == 0 or edges.min() < 0 or edges.max() >= len(nodes):
        raise SkeletonError(f"target skeleton: edges must index its {len(nodes)} nodes "
                            f"({len(edges)} edges, ids {edges.min(initial=0)}…{edges.max(initial=0)})")
    length = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1)
    short = np.flatnonzero(length <= MIN_BONE_FRACTION * float(np.ptp(nodes, axis=0).max()))
    if short.size:
        a, b = edges[short[0]]
        raise SkeletonError(f"target skeleton: bone {int(short[0])} (nodes {a}–{b}) has length "
                            f"{length[short[0]]:.3g} mm; merge coincident nodes first "
                            f"({short.size} such bones)")


def transfer_animation(anim: Animation, target_nodes: np.ndarray, target_edges: np.ndarray, *,
                       target_root: int | None = None, yaw_search: bool = True,
                       min_gap: float = 0.02) -> TransferResult:
    """Transfer `anim` onto a target skeleton (see the module docstring).

    Parameters
    ----------
    anim : Animation
        Source motion, world frame (z up), mm.
    target_nodes : (N, 3) float ndarray
        Target skeleton in its rest pose, mm.
    target_edges : (E, 2) int ndarray
    target_root : int, optional
        Target node the motion is rooted at; default its most central branch node.
    yaw_search : bool
        Try the four quarter turns of the source about the vertical and keep the best match.
    min_gap : float
        Subdivision threshold along a normalised branch.

    Returns
    -------
    TransferResult
    """
    target_nodes = np.asarray(target_nodes, float)
    target_edges = np.asarray(target_edges, int).reshape(-1, 2)
    _check_target(target_nodes, target_edges)
    s_nodes, s_edges, node_of_joint, carrier = bone_skeleton(anim)
    if len(s_edges) == 0:
        raise SkeletonError("the animation's skeleton has no bone of nonzero length")
    extent = lambda p: float(np.ptp(p[:, 2])) or float(np.ptp(p, axis=0).max())
    scale = extent(target_nodes) / extent(s_nodes)
    c_s, c_t = _weighted_centroid(s_nodes, s_edges), _weighted_centroid(target_nodes, target_edges)

    best: tuple[float, float, Match] | None = None
    for yaw in ((0.0, 90.0, 180.0, 270.0) if yaw_search else (0.0,)):
        placed = scale * (s_nodes - c_s) @ _rz(yaw).T + c_t
        # Node ids must stay those of both skeletons: no junction merging here.
        m = match_skeletons(target_nodes, target_edges, placed, s_edges, junction_merge=None)
        if best is None or m.best.geometry < best[2].best.geometry:
            best = (yaw, 0.0, m)
    yaw, _, match = best
    Rz = _rz(yaw)
    place = lambda x: scale * (x - c_s) @ Rz.T + c_t
    s_placed = place(s_nodes)

    root = central_key_node(match.a) if target_root is None else target_root
    root = int(match.a.key_nodes[root]) if target_root is None else root
    parents_in, _ = _tree(len(target_nodes), target_edges, root)
    depth = np.zeros(len(target_nodes), int)
    for v in _tree(len(target_nodes), target_edges, root)[1]:
        if parents_in[v] >= 0:
            depth[v] = depth[parents_in[v]] + 1

    # Subdivide matched branches and map their segments onto source bones.
    rest = list(target_nodes)
    bone_carrier = {tuple(sorted(e)): int(c) for e, c in zip(s_edges.tolist(), carrier)}
    chains: list[tuple[list[int], np.ndarray, np.ndarray]] = []  # target chain, source path
    replaced: set[tuple[int, int]] = set()
    sol = match.best
    for i, j in sol.branch_pairs:
        tpath = list(match.a.branches[i].path)
        if depth[tpath[0]] > depth[tpath[-1]]:
            tpath = tpath[::-1]
        start_image = sol.assignment[match.a.index_of(tpath[0])]
        spath = list(match.b.branches[j].path)
        if int(match.b.key_nodes[start_image]) != spath[0]:
            spath = spath[::-1]
        t_arc = arc_positions(target_nodes[tpath])
        s_arc = arc_positions(s_placed[spath])
        new_arc = subdivide(t_arc, s_arc, min_gap)
        chain = []
        for t in new_arc:
            k = np.flatnonzero(np.isclose(t_arc, t))
            if k.size:
                chain.append(tpath[k[0]])
            else:
                xyz = np.stack([np.interp(t, t_arc, target_nodes[tpath][:, c]) for c in range(3)])
                rest.append(xyz)
                chain.append(len(rest) - 1)
        replaced.update(tuple(sorted(e)) for e in zip(tpath[:-1], tpath[1:]))
        chains.append((chain, np.asarray(new_arc), np.asarray(spath)))
    rest = np.array(rest)
    edges = [tuple(e) for e in target_edges.tolist() if tuple(sorted(e)) not in replaced]
    for chain, _, _ in chains:
        edges += list(zip(chain[:-1], chain[1:]))
    parents, order = _tree(len(rest), np.array(edges, int).reshape(-1, 2), root)

    # Source joint and rest alignment per target bone (bone = its child node).
    N = len(rest)
    source_joint = np.full(N, -1)
    align = np.broadcast_to(np.eye(3), (N, 3, 3)).copy()
    mapped = []
    for chain, arc, spath in chains:
        s_arc = arc_positions(s_placed[spath])
        mapped.append((chain, arc, spath, s_arc))
        seg = map_segments(s_arc, arc)
        for k, l in enumerate(seg):
            u, v = chain[k], chain[k + 1]
            a, b = spath[l], spath[l + 1]
            if parents[v] != u:  # the tree walked this chain the other way
                u, v, a, b = v, u, b, a
            source_joint[v] = bone_carrier[tuple(sorted((int(a), int(b))))]
            align[v] = _minimal_rotation(rest[v] - rest[u], s_placed[b] - s_placed[a])

    G = Rz @ anim.matrices() @ Rz.T                                   # (F, J, 3, 3)
    F = anim.n_frames
    rotations = np.empty((F, N, 3, 3))
    positions = np.empty((F, N, 3))
    # The root follows the source at the matched place.
    root_image = sol.assignment[match.a.index_of(root)] if root in match.a.key_nodes else UNMATCHED
    src_pos = place(anim.positions())                                  # (F, J, 3)
    if root_image != UNMATCHED:
        node = int(match.b.key_nodes[root_image])
        joint = int(np.flatnonzero(node_of_joint == node)[0])
        rest_src = place(anim.rest[joint])
        positions[:, root] = rest[root] + src_pos[:, joint] - rest_src
    else:
        positions[:, root] = rest[root] + src_pos[:, anim.root_joint] - place(anim.rest[anim.root_joint])
    rotations[:, root] = np.eye(3)
    for v in order:
        u = parents[v]
        if u < 0:
            continue
        if source_joint[v] >= 0:
            rotations[:, v] = G[:, source_joint[v]] @ align[v]
        else:
            rotations[:, v] = rotations[:, u]
        positions[:, v] = positions[:, u] + np.einsum("fij,j->fi", rotations[:, v], rest[v] - rest[u])
    return TransferResult(rest, parents, root, rotations, positions, anim.times.copy(),
                          source_joint, match, mapped, s_placed, align, (scale, Rz, c_s, c_t))
