"""Skinning-weight transfer by Skeleton Texture Mapping (the paper's section 6.3).

Every bone (skeleton segment) parameterises the surface around it: a surface point is given
to its nearest bone, at position t ∈ [0, 1] along it and angle θ around it (measured from
the world's up direction projected perpendicular to the bone, or from x for a vertical
bone). Each bone owns a rectangular sub-texture of `shape` = (along, around) texels; the
sub-textures are tiled into one texture. Two four-channel textures hold the skinning data:
STM_i the indices of the (up to) four bones controlling a texel, STM_w their weights.

Transfer walks each target vertex through the segment mapping: its position along its target
bone becomes a position along the matched target branch (normalised arc length), which falls
in one source bone of the matched source branch (this is what stretches a sub-texture
linearly onto its destination, splits it by relative length where one segment maps onto
several, and composes several into one where they map onto one); the source texel there gives
four (source joint, weight) pairs; each source joint becomes the target bone nearest to the
vertex among those that the joint drives; weights are renormalised.

Reliability: the paper's condition is that every surface point be visible from the
skeleton. A point whose segment to its closest skeleton point crosses the surface elsewhere
first is unreliable: its texel may hold another part's weights. Unreliable target vertices
(and those on branches that matched nothing) get nearest-bone weights with smooth falloff
instead (`skeleton.skinning.bone_weights`); the result says which.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from skeleton.animation import Animation, bone_skeleton
from skeleton.skinning import bone_weights, segment_distances
from skeleton.transfer import transfer_animation


def bone_frames(heads: np.ndarray, tails: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])):
    """Per bone: unit axis, and the reference and binormal directions θ is measured in."""
    axis = tails - heads
    axis = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    ref = up[None] - (axis @ up)[:, None] * axis
    weak = np.linalg.norm(ref, axis=1) < 0.3
    x = np.array([1.0, 0.0, 0.0])
    ref[weak] = x[None] - (axis[weak] @ x)[:, None] * axis[weak]
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    return axis, ref, np.cross(axis, ref)


def parameterise(points: np.ndarray, heads: np.ndarray, tails: np.ndarray,
                 chunk: int = 20000) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest bone of each point, its position t ∈ [0, 1] along it, its angle θ ∈ [0, 2π)
    around it, and the closest skeleton point (mm)."""
    _, ref, bi = bone_frames(heads, tails)
    seg = np.empty(len(points), int)
    t = np.empty(len(points))
    for s in range(0, len(points), chunk):
        d, tt = segment_distances(points[s:s + chunk], heads, tails)
        k = d.argmin(axis=1)
        seg[s:s + chunk] = k
        t[s:s + chunk] = tt[np.arange(len(k)), k]
    closest = heads[seg] + t[:, None] * (tails[seg] - heads[seg])
    r = points - closest
    theta = np.mod(np.arctan2(np.einsum("ij,ij->i", r, bi[seg]), np.einsum("ij,ij->i", r, ref[seg])), 2 * np.pi)
    return seg, t, theta, closest


def visible_from_skeleton(points: np.ndarray, closest: np.ndarray, vertices: np.ndarray,
                          faces: np.ndarray, tolerance_mm: float = 0.5) -> np.ndarray:
    """(P,) bool: the segment from each point's closest skeleton point to the point crosses
    the surface nowhere before the point (the reliability condition)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    d = points - closest
    length = np.linalg.norm(d, axis=1)
    rays = np.concatenate([closest, d / np.maximum(length[:, None], 1e-9)], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return hit >= length - tolerance_mm


@dataclass
class SkeletonTexture:
    """STM_i / STM_w: per bone, (along, around) texels of four (index, weight) pairs."""

    index: np.ndarray   # (B, T, A, 4) int
    weight: np.ndarray  # (B, T, A, 4) float, rows summing to 1

    @property
    def shape(self) -> tuple[int, int]:
        return self.index.shape[1], self.index.shape[2]

    def lookup(self, bone: np.ndarray, t: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest texel of each (bone, t, θ): indices (P, 4), weights (P, 4)."""
        T, A = self.shape
        i = np.clip((t * T).astype(int), 0, T - 1)
        j = np.mod((theta / (2 * np.pi) * A).astype(int), A)
        return self.index[bone, i, j], self.weight[bone, i, j]

    def tiles(self) -> tuple[np.ndarray, np.ndarray]:
        """The sub-textures tiled into one image each (rows of bones, `around` wide):
        STM_i as uint8 RGBA of indices, STM_w as uint8 RGBA of weights × 255."""
        B, T, A, _ = self.index.shape
        cols = int(np.ceil(np.sqrt(B)))
        rows = int(np.ceil(B / cols))
        ti = np.zeros((rows * T, cols * A, 4), np.uint8)
        tw = np.zeros_like(ti)
        for b in range(B):
            r, c = divmod(b, cols)
            ti[r * T:(r + 1) * T, c * A:(c + 1) * A] = np.clip(self.index[b], 0, 255)
            tw[r * T:(r + 1) * T, c * A:(c + 1) * A] = np.rint(self.weight[b] * 255)
        return ti, tw

    def save_png(self, index_path: str | Path, weight_path: str | Path) -> None:
        import cv2
        ti, tw = self.tiles()
        for path, img in ((index_path, ti), (weight_path, tw)):
            if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)):
                raise OSError(f"cannot write {path}")


def build_stm(points: np.ndarray, weights: np.ndarray, heads: np.ndarray, tails: np.ndarray,
              shape: tuple[int, int] = (16, 32)) -> SkeletonTexture:
    """Skeleton texture of a skinned surface.

    Parameters
    ----------
    points : (V, 3) float ndarray
        Surface vertices, mm.
    weights : (V, J) float ndarray
        Dense skin weights over J joints, rows summing to 1.
    heads, tails : (B, 3) float ndarray
        The bones that parameterise the surface.
    shape : (along, around)
        Texels per bone.
    """
    T, A = shape
    B, J = len(heads), weights.shape[1]
    seg, t, theta, _ = parameterise(points, heads, tails)
    i = np.clip((t * T).astype(int), 0, T - 1)
    j = np.mod((theta / (2 * np.pi) * A).astype(int), A)
    acc = np.zeros((B, T, A, J))
    count = np.zeros((B, T, A))
    np.add.at(acc, (seg, i, j), weights)
    np.add.at(count, (seg, i, j), 1)
    index = np.zeros((B, T, A, 4), int)
    weight = np.zeros((B, T, A, 4))
    for b in range(B):
        filled = count[b] > 0
        if not filled.any():
            weight[b, ..., 0] = 1.0  # a bone no vertex is nearest to: nothing to read here
            continue
        dense = acc[b] / np.maximum(count[b], 1)[..., None]
        # Empty texels take their nearest filled texel (around is periodic: tile thrice).
        wrap = np.concatenate([filled] * 3, axis=1)
        _, (ri, rj) = ndimage.distance_transform_edt(~wrap, return_indices=True)
        ri, rj = ri[:, A:2 * A], np.mod(rj[:, A:2 * A], A)
        dense = dense[ri, rj]
        top = np.argsort(-dense, axis=-1)[..., :4]
        tw = np.take_along_axis(dense, top, axis=-1)
        index[b], weight[b] = top, tw / np.maximum(tw.sum(-1, keepdims=True), 1e-12)
    return SkeletonTexture(index, weight)


@dataclass
class WeightTransfer:
    """Skin weights moved onto a target mesh.

    Attributes
    ----------
    bones : (V, 4) int ndarray
        Target bones (the node each bone leads into, in the transfer's target tree).
    weights : (V, 4) float ndarray
        Rows summing to 1.
    reliable : (V,) bool ndarray
        Vertices whose weights came through the texture (others: nearest-bone fallback).
    texture : SkeletonTexture
        The source's STM.
    transfer : TransferResult
        The skeleton mapping used (bones of the target tree, rest alignment, ...).
    """

    bones: np.ndarray
    weights: np.ndarray
    reliable: np.ndarray
    texture: SkeletonTexture
    transfer: object


def transfer_skin_weights(src_vertices: np.ndarray, src_faces: np.ndarray, src_weights: np.ndarray,
                          src_rest: Animation, tgt_vertices: np.ndarray, tgt_faces: np.ndarray,
                          tgt_nodes: np.ndarray, tgt_edges: np.ndarray, *,
                          target_root: int | None = None,
                          shape: tuple[int, int] = (16, 32)) -> WeightTransfer:
    """Transfer per-vertex skin weights from a source mesh to a target mesh through their
    skeletons (see the module docstring).

    Parameters
    ----------
    src_vertices, src_faces : source mesh, mm
    src_weights : (V, J) float ndarray
        Dense weights over the joints of `src_rest`.
    src_rest : Animation
        The source skeleton (only its rest pose is used).
    tgt_vertices, tgt_faces : target mesh, mm, in the target skeleton's rest pose
    tgt_nodes, tgt_edges : target skeleton
    target_root : int, optional
        Root of the target tree (default its most central branch node); bones lead away
        from it, and each target bone is weighted as the joint at its root-side end.
    shape : (along, around)
        Texels per bone in the STM.
    """
    res = transfer_animation(src_rest, tgt_nodes, tgt_edges, target_root=target_root)
    s_nodes, s_edges, _, carrier = bone_skeleton(src_rest)
    placed = res.source_nodes
    src_pts = res.place(src_vertices)
    texture = build_stm(src_pts, src_weights, placed[s_edges[:, 0]], placed[s_edges[:, 1]], shape)
    edge_of = {tuple(sorted(e)): k for k, e in enumerate(s_edges.tolist())}

    bones = np.flatnonzero(res.parents >= 0)
    heads, tails = res.rest[res.parents[bones]], res.rest[bones]
    seg, t, theta, closest = parameterise(tgt_vertices, heads, tails)
    reliable = visible_from_skeleton(tgt_vertices, closest, tgt_vertices, tgt_faces)
    # Where each target bone sits on its matched branch.
    on_chain: dict[int, tuple[float, float, np.ndarray, np.ndarray]] = {}
    for chain, arc, spath, s_arc in res.chains:
        for k in range(len(chain) - 1):
            u, v = chain[k], chain[k + 1]
            lo, hi = arc[k], arc[k + 1]
            if res.parents[v] != u:
                u, v, lo, hi = v, u, hi, lo
            on_chain[v] = (lo, hi, spath, s_arc)
    drives: dict[int, list[int]] = {}
    for v in bones:
        if res.source_joint[v] >= 0:
            drives.setdefault(int(res.source_joint[v]), []).append(int(v))

    V = len(tgt_vertices)
    out_b = np.zeros((V, 4), int)
    out_w = np.zeros((V, 4))
    via_texture = np.zeros(V, bool)
    for k, v in enumerate(bones):
        sel = np.flatnonzero((seg == k) & reliable)
        if v not in on_chain or sel.size == 0:
            continue
        lo, hi, spath, s_arc = on_chain[v]
        a = lo + t[sel] * (hi - lo)
        l = np.clip(np.searchsorted(s_arc, a, side="right") - 1, 0, len(s_arc) - 2)
        local = (a - s_arc[l]) / np.maximum(s_arc[l + 1] - s_arc[l], 1e-12)
        e = np.array([edge_of[tuple(sorted((int(spath[m]), int(spath[m + 1]))))] for m in l])
        forward = s_edges[e, 0] == spath[l]
        local = np.where(forward, local, 1.0 - local)
        # θ is measured in each bone's own frame, both from the world's up direction.
        src_idx, src_w = texture.lookup(e, local, theta[sel])
        for c in range(4):
            joint = src_idx[:, c]
            target = np.full(len(sel), -1)
            for j in np.unique(joint):
                cands = drives.get(int(j))
                if not cands:
                    continue
                rows = np.flatnonzero(joint == j)
                if len(cands) == 1:
                    target[rows] = cands[0]
                else:
                    d, _ = segment_distances(tgt_vertices[sel[rows]], res.rest[res.parents[cands]], res.rest[cands])
                    target[rows] = np.asarray(cands)[d.argmin(axis=1)]
            keep = target >= 0
            out_b[sel[keep], c] = target[keep]
            out_w[sel[keep], c] = src_w[keep, c]
        via_texture[sel] = out_w[sel].sum(1) > 0
    # Merge duplicates (two source joints onto one target bone) and renormalise.
    for c in range(4):
        for d in range(c + 1, 4):
            same = (out_b[:, c] == out_b[:, d]) & (out_w[:, d] > 0)
            out_w[same, c] += out_w[same, d]
            out_w[same, d] = 0.0
    total = out_w.sum(1, keepdims=True)
    out_w = np.where(total > 0, out_w / np.maximum(total, 1e-12), 0.0)
    fallback = ~via_texture
    if fallback.any():
        idx, w = bone_weights(tgt_vertices[fallback], heads, tails)
        out_b[fallback] = bones[idx]
        out_w[fallback] = w
    return WeightTransfer(out_b, out_w, via_texture, texture, res)
