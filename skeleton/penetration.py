"""Self-penetration of a skinned mesh under a transferred animation (section 6.2).

A transferred motion can push one body part into another (a long-armed target swinging its
arms through its thighs). The mesh is split into vertex groups, one per bone (each vertex to
its strongest bone). In a frame, an edge of one group that crosses a face of another group,
whose bone is not adjacent to the first (not the same, parent, child or sibling bone), is a
penetration. `resolve_penetrations` removes them where it can: it eases the rotation of the
deeper of the two offending bones back toward its parent's (a slerp of its change relative
to the parent, in steps), re-skins and checks again; what remains is reported per frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from skeleton.skinning import skin


@dataclass
class PenetrationReport:
    """Per frame: crossing edges before and after resolution, and bones eased."""

    before: np.ndarray          # (F,) int
    after: np.ndarray           # (F,) int
    eased: list[dict[int, float]]  # per frame: bone → fraction of its motion removed

    def summary(self) -> dict:
        return {"frames": int(len(self.before)),
                "frames_with_penetration_before": int((self.before > 0).sum()),
                "frames_with_penetration_after": int((self.after > 0).sum()),
                "crossing_edges_before": int(self.before.sum()),
                "crossing_edges_after": int(self.after.sum())}


def _adjacent_bones(parents: np.ndarray, bones: np.ndarray) -> set[tuple[int, int]]:
    """Pairs of bones (by child node) that share a node: same, parent-child or siblings."""
    adj = set()
    for a in bones:
        for b in bones:
            pa, pb = parents[a], parents[b]
            if a == b or pa == b or pb == a or pa == pb:
                adj.add((int(a), int(b)))
    return adj


def crossings(vertices: np.ndarray, faces: np.ndarray, group: np.ndarray,
              adjacent: set[tuple[int, int]]) -> list[tuple[int, int]]:
    """Bone pairs (edge group, face group) with one crossing each: every mesh edge of one
    group that passes through a face of a non-adjacent group."""
    import open3d as o3d

    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    edges = edges[group[edges[:, 0]] == group[edges[:, 1]]]
    face_group = group[faces[:, 0]]
    found = []
    for g in np.unique(face_group):
        sel = faces[face_group == g]
        cand = edges[[(int(group[e[0]]), int(g)) not in adjacent for e in edges]]
        if len(cand) == 0:
            continue
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(sel.astype(np.uint32)))
        a, b = vertices[cand[:, 0]], vertices[cand[:, 1]]
        d = b - a
        length = np.linalg.norm(d, axis=1)
        rays = np.concatenate([a, d / np.maximum(length[:, None], 1e-12)], 1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        hit = t < length
        found += [(int(group[e[0]]), int(g)) for e in cand[hit]]
    return found


def resolve_penetrations(vertices: np.ndarray, faces: np.ndarray, bones4: np.ndarray,
                         weights4: np.ndarray, rest: np.ndarray, parents: np.ndarray,
                         rotations: np.ndarray, root_positions: np.ndarray, *,
                         steps: int = 4) -> tuple[np.ndarray, PenetrationReport]:
    """Detect and ease self-penetrations frame by frame.

    Parameters
    ----------
    vertices, faces : the target mesh in its rest pose, mm
    bones4, weights4 : (V, 4) skin binding to target bones (the node each bone leads into)
    rest : (N, 3) target skeleton rest positions, mm
    parents : (N,) target tree
    rotations : (F, N, 3, 3) global rotation of each bone (into node v) relative to rest
    root_positions : (F, 3) the root node's path, mm
    steps : int
        A bone's motion is eased in this many steps of 1/steps before giving up.

    Returns
    -------
    rotations : (F, N, 3, 3) eased rotations
    report : PenetrationReport
    """
    bones = np.flatnonzero(parents >= 0)
    group = bones4[np.arange(len(bones4)), np.argmax(weights4, axis=1)]
    adjacent = _adjacent_bones(parents, bones)
    depth = np.zeros(len(parents), int)
    order = np.argsort([_depth(parents, v) for v in range(len(parents))])
    for v in order:
        depth[v] = 0 if parents[v] < 0 else depth[parents[v]] + 1
    out = rotations.copy()
    F = len(rotations)
    before, after = np.zeros(F, int), np.zeros(F, int)
    eased: list[dict[int, float]] = []
    for f in range(F):
        eased_f: dict[int, float] = {}
        pose = out[f]
        hits = crossings(_posed(vertices, bones4, weights4, rest, parents, pose, root_positions[f]), faces, group, adjacent)
        before[f] = len(hits)
        for _ in range(steps):
            if not hits:
                break
            worst = {max(a, b, key=lambda x: depth[x]) for a, b in hits}
            for v in worst:
                frac = eased_f.get(v, 0.0) + 1.0 / steps
                eased_f[v] = min(frac, 1.0)
                pose = _ease(pose, rotations[f], parents, v, eased_f[v])
            hits = crossings(_posed(vertices, bones4, weights4, rest, parents, pose, root_positions[f]), faces, group, adjacent)
        out[f] = pose
        after[f] = len(hits)
        eased.append(eased_f)
    return out, PenetrationReport(before, after, eased)


def _depth(parents: np.ndarray, v: int) -> int:
    d = 0
    while parents[v] >= 0:
        v, d = parents[v], d + 1
    return d


def _ease(pose: np.ndarray, original: np.ndarray, parents: np.ndarray, v: int, frac: float) -> np.ndarray:
    """Remove `frac` of bone v's rotation relative to its parent bone (and carry its
    descendants with it)."""
    u = parents[v]
    parent_rot = pose[u] if parents[u] >= 0 else np.eye(3)
    rel = parent_rot.T @ original[v]
    key = Rotation.from_matrix(np.stack([np.eye(3), rel]))
    new_rel = Slerp([0.0, 1.0], key)(1.0 - frac).as_matrix()
    new_v = parent_rot @ new_rel
    delta = new_v @ pose[v].T
    out = pose.copy()
    stack = [v]
    while stack:
        w = stack.pop()
        out[w] = delta @ pose[w]
        stack += list(np.flatnonzero(parents == w))
    return out


def _posed(vertices, bones4, weights4, rest, parents, pose, root_position) -> np.ndarray:
    """Skin the mesh with bone rotations `pose` (a vertex bound to bone v moves with v's
    rotation about v's root-side node)."""
    N = len(parents)
    pos = np.empty((N, 3))
    order = sorted(range(N), key=lambda v: _depth(parents, v))
    for v in order:
        u = parents[v]
        pos[v] = root_position if u < 0 else pos[u] + pose[v] @ (rest[v] - rest[u])
    head = np.where(parents[:, None] >= 0, pos[np.maximum(parents, 0)], pos)
    head_rest = np.where(parents[:, None] >= 0, rest[np.maximum(parents, 0)], rest)
    return skin(vertices, head_rest, pose, head, bones4, weights4)
