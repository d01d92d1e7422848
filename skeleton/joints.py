"""Joint detection from how the union skeleton bends between poses (the paper's section 6.1).

Every root-to-leaf path of the union skeleton is followed in every pose (a limb that leaves
the root junction is led in through the trunk, so its first joint has a bone before it). At
each union node the bone before it and the bone after it are taken at a fixed scale along the
path: the axes of lines fitted to the path over `scale` mm back and ahead (so that a densely
sampled, noisy skeleton gives the same answer as a sparse one, and one noisy node does not
turn a bone). The change of rotation at the node between two poses is the angle between the
outgoing bones once the incoming bones are brought onto each other by the smallest rotation;
a node's score is the largest change over all pose pairs; the union registers the poses only
up to a few millimetres, so each pose's bend is compared with the most similar bend of the
other pose within a small slack along the path. Joints are the nodes whose score exceeds
`threshold_deg` and is the largest within 1.5 `scale` along the path (a bend spread over the
spine and chest makes two peaks a bone apart on a noisy skeleton: one joint), away from
branch nodes (where the curve skeleton turns by construction; on the trunk, between two
branch nodes, twice as far). A branch that turns at the junction it leaves, with no joint
found near its root, gets one there, on the skeleton (`_turning_branches`: the neck of a
nodding figure, whose skeleton runs straight from the chest junction to the head). Each
other joint is then placed
at the centre its child bone turns about in its parent bone's frame (`_on_child_axis`), not
on the skeleton node, which runs a centimetre inside shoulders and hips, and, for an elbow
or a knee, at the distance along the limb where its bends put it (`_anchored`); peaks that
land on one joint are merged. Where the reference's limb stops well short of the other
poses' (it lost its end), no joint is reported near that end (`_lost_ends`); a pose
whose skeleton folds back on a path is left out of that path's bends, and no joint is
reported near the fold of the reference's (`folded`).

A figure seldom moves every joint in the poses it was scanned in. Symmetric limbs (sibling
leaf branches of one branch node whose lengths agree within `symmetry_tolerance`) share their
joints: a joint found at a normalised position on one limb is added to its twin when the twin
has none near the same position.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skeleton.branches import adjacency
from skeleton.union import UnionSkeleton


@dataclass
class Joints:
    """Detected joints on a union skeleton.

    Attributes
    ----------
    nodes : (J,) int ndarray
        Union node ids of the joints.
    score_deg : (J,) float ndarray
        Largest change of bone rotation between poses at each joint (0 for joints placed by
        symmetry).
    by_symmetry : (J,) bool ndarray
        Joints placed on a twin limb rather than detected.
    union : UnionSkeleton
    positions : (P, J, 3) float ndarray
        Joint positions in every pose, mm (the nodes' positions, or placed on the axis of
        the bone leaving each joint, see `detect_joints`).
    node_score_deg : (N,) float ndarray or None
        Largest change of bend between poses at every union node, degrees (0 where it is not
        measured: near the ends of a path and near branch nodes).
    threshold_deg : float
        The threshold the joints were detected with.
    """

    nodes: np.ndarray
    score_deg: np.ndarray
    by_symmetry: np.ndarray
    union: UnionSkeleton
    positions: np.ndarray
    node_score_deg: np.ndarray | None = None
    threshold_deg: float = 20.0

    def xyz(self, pose: int | None = None) -> np.ndarray:
        """(J, 3) joint positions in `pose` (default the reference), mm."""
        return self.positions[self.union.reference if pose is None else pose]

    def to_json(self) -> dict:
        return {"format": "scanrig.joints/v1", "units": "mm",
                "joints": [{"node": int(n), "xyz": [float(c) for c in x], "score_deg": float(s),
                            "by_symmetry": bool(b)}
                           for n, x, s, b in zip(self.nodes, self.xyz(), self.score_deg, self.by_symmetry)],
                "union_skeleton": self.union.to_json()}

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))


def _paths_to_leaves(n: int, edges: np.ndarray, root: int, keep: np.ndarray) -> list[list[int]]:
    """Root-to-leaf node paths over the nodes in `keep` (a tree walk; a cycle is cut where the
    walk meets a node it has already seen, as the tree view's duplicated node does)."""
    adj = adjacency(n, edges)
    paths, stack, seen = [], [(root, [root])], {root}
    while stack:
        u, path = stack.pop()
        nxt = [w for w in adj[u] if keep[w] and w not in seen]
        if not nxt:
            if len(path) > 1:
                paths.append(path)
            continue
        for w in nxt:
            seen.add(w)
            stack.append((w, path + [w]))
    return paths


def _through_trunk(paths: list[list[int]], n: int, edges: np.ndarray, root: int,
                   keep: np.ndarray) -> list[list[int]]:
    """Root-to-leaf `paths` with the trunk prepended to those that leave the root elsewhere.

    A limb that leaves the root junction directly has no bone before its first joint on a
    root-to-leaf path, so that joint could be neither measured nor placed. The trunk is the
    longest skeleton path from the root to another branch node; the paths that do not
    start along it are led in through it, from that branch node."""
    adj = adjacency(n, edges)
    valence = np.array([sum(bool(keep[w]) for w in a) for a in adj])
    trunk: list[int] = []
    for first in adj[root]:
        if not keep[first]:
            continue
        walk, prev = [root, first], root
        while valence[walk[-1]] == 2:
            nxt = [w for w in adj[walk[-1]] if keep[w] and w != prev]
            prev = walk[-1]
            walk.append(nxt[0])
        if valence[walk[-1]] > 2 and walk[-1] != root and len(walk) > len(trunk):
            trunk = walk
    if not trunk:
        return paths
    lead = trunk[::-1][:-1]
    return [p if len(p) > 1 and p[1] == trunk[1] else lead + p for p in paths]


def _points_at(poly: np.ndarray, s: np.ndarray, targets: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(targets, s, poly[:, c]) for c in range(3)], axis=-1)


def _minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(…, 3, 3) smallest rotations taking unit vectors `a` onto `b` (Rodrigues)."""
    v = np.cross(a, b)
    c = np.einsum("...i,...i->...", a, b)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    factor = 1.0 / np.maximum(1.0 + c, 1e-9)
    return np.eye(3) + K + K @ K * factor[..., None, None]


def _axes(points: np.ndarray) -> np.ndarray:
    """(…, 3) unit principal axes of point sets (…, K, 3), oriented from the first point
    towards the last."""
    c = points - points.mean(axis=-2, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("...ki,...kj->...ij", c, c))
    d = vecs[..., :, -1]
    flip = np.einsum("...i,...i->...", d, points[..., -1, :] - points[..., 0, :]) < 0
    return np.where(flip[..., None], -d, d)


def _bones(poly: np.ndarray, s: np.ndarray, at: np.ndarray, scale: float,
           samples: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Unit bones before and after arc positions `at` (any shape) of a polyline: the axes of
    lines fitted to `samples` points of the polyline over `scale` back and ahead (a fit over
    the whole stretch rather than the chord to its far end, so that one noisy node does not
    turn the bone)."""
    t = np.linspace(0.0, scale, samples)
    flat = at.ravel()[:, None]
    back = _points_at(poly, s, (flat - t[::-1]).ravel()).reshape(len(flat), samples, 3)
    ahead = _points_at(poly, s, (flat + t).ravel()).reshape(len(flat), samples, 3)
    shape = at.shape + (3,)
    return _axes(back).reshape(shape), _axes(ahead).reshape(shape)


def folded(union: UnionSkeleton, path: list[int], scale: float, fold_deg: float = 150.0) -> np.ndarray:
    """(P, L) bool: the nodes of `path` where a pose's own skeleton turns by more than
    `fold_deg` (bones fitted over `scale`, `_bones`; nodes within `scale` of the ends of
    the path, and poses not used, are False).

    A figure's limb does not fold back onto itself in a scan pose (the crouch's knees
    turn the skeleton by about 110 degrees), but an extracted skeleton can: on the
    simulated humanoid a crouch's skeleton doubles back by 180 degrees just past a pelvis
    junction that sits 25 mm below the pelvis (20k points, seed 4), a bend change of 171
    degrees against every other pose and a false joint, mirrored onto the other leg."""
    out = np.zeros((union.n_poses, len(path)), bool)
    for p in np.flatnonzero(union.used):
        poly = union.positions[p][path]
        s = _arc(poly)
        inside = (s >= scale) & (s <= s[-1] - scale)
        if not inside.any():
            continue
        before, after = _bones(poly, s, s[inside], scale)
        turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", before, after), -1.0, 1.0)))
        out[p, inside] = turn > fold_deg
    return out


def bend_change(union: UnionSkeleton, path: list[int], scale: float,
                slack: float | None = None, poses: np.ndarray | None = None) -> np.ndarray:
    """Per node of `path`: the largest change of its bend between any two used poses, degrees.

    Bones fitted over `scale` (`_bones`) average out the sampling noise of an extracted skeleton (smoothing
    the path as well would round a sparse skeleton's corners differently from a dense
    one's, so it is not done). The union registers
    the poses only up to a few millimetres, and near a bend that never changes (where a limb
    leaves the torso) such a shift alone reads as a change of bend: so the node's bend in one
    pose is compared with the most similar bend of the other pose within `slack` mm along
    the path (default `scale` / 2), both ways. Nodes closer than `scale` to either end of the
    path score 0 (no bone on one side)."""
    if slack is None:
        slack = scale / 2.0
    use = union.used if poses is None else union.used & poses
    poly = union.positions[use][:, path]                           # (P, L, 3), used poses
    P = len(poly)
    s = np.concatenate([np.zeros((P, 1)),
                        np.cumsum(np.linalg.norm(np.diff(poly, axis=1), axis=2), axis=1)], axis=1)
    shifts = np.linspace(-slack, slack, 2 * max(int(np.ceil(slack / (scale / 8.0))), 0) + 1)
    at = s[:, :, None] + shifts[None, None, :]                      # (P, L, M)
    bones = [_bones(poly[p], s[p], at[p], scale) for p in range(P)]
    before = np.stack([b for b, _ in bones])                        # (P, L, M, 3)
    after = np.stack([a for _, a in bones])
    valid = (at >= scale - 1e-9) & (at <= s[:, -1:, None] - scale + 1e-9)
    centre = len(shifts) // 2
    change = np.zeros(len(path))

    def one_way(p: int, q: int) -> np.ndarray:
        R = _minimal_rotation(np.broadcast_to(before[p][:, centre:centre + 1], before[q].shape), before[q])
        moved = np.einsum("lmij,lj->lmi", R, after[p][:, centre])
        ang = np.degrees(np.arccos(np.clip(np.einsum("lmi,lmi->lm", moved, after[q]), -1, 1)))
        ang = np.where(valid[q], ang, np.inf).min(axis=1)
        return np.where(valid[p][:, centre] & np.isfinite(ang), ang, 0.0)

    for p in range(P):
        for q in range(p + 1, P):
            change = np.maximum(change, np.maximum(one_way(p, q), one_way(q, p)))
    return change


def measured(union: UnionSkeleton, path: list[int], scale: float) -> np.ndarray:
    """(L,) bool: the nodes of `path` whose bend `bend_change` measures, those with at least
    `scale` of path on both sides in every used pose."""
    poly = union.positions[union.used][:, path]
    s = np.concatenate([np.zeros((len(poly), 1)),
                        np.cumsum(np.linalg.norm(np.diff(poly, axis=1), axis=2), axis=1)], axis=1)
    return ((s >= scale - 1e-9) & (s <= s[:, -1:] - scale + 1e-9)).all(axis=0)


def junction_change(union: UnionSkeleton, path: list[int], k: int, scale: float) -> float:
    """Largest change between any two used poses of the turn at branch node `path[k]`, degrees.

    Bones are lines fitted from `scale`/2 to 2 `scale` on each side, clear of the junction,
    whose position drifts between poses. 0 when the path is too short on either side."""
    t = np.linspace(scale / 2.0, 2.0 * scale, 9)
    before, after = [], []
    for poly in union.positions[union.used][:, path]:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
        if s[k] - t[-1] < 0 or s[k] + t[-1] > s[-1]:
            return 0.0
        before.append(_axes(_points_at(poly, s, s[k] - t[::-1])))
        after.append(_axes(_points_at(poly, s, s[k] + t)))
    change = 0.0
    for p in range(len(before)):
        for q in range(p + 1, len(before)):
            moved = _minimal_rotation(before[p], before[q]) @ after[p]
            change = max(change, float(np.degrees(np.arccos(np.clip(moved @ after[q], -1.0, 1.0)))))
    return change


def _turning_branches(union: UnionSkeleton, paths: list[list[int]], valence: np.ndarray,
                      joints: list[int], threshold_deg: float, scale: float,
                      reach: float = 4.0, offset: float = 1.5) -> list[tuple[int, list[int], float]]:
    """(node, path, change) of a joint for every branch that turns at the junction it leaves
    by more than `threshold_deg` (`junction_change`, scaled up from the chord to the joint:
    see below) with no joint in `joints` within `reach` `scale` of that junction along it.

    In nod the curve skeleton runs straight from the chest junction to the head, 20 mm below
    the neck that turns: the turn shows only at the junction, where `bend_change` does not
    look. Limbs whose first joint was found near their root (shoulders, hips) are left
    alone.

    The chord from the junction to the branch's end turns by about b / (a + b) of the
    joint's turn (a the joint's distance past the junction, b the length beyond it), so the
    junction's turn is scaled up by (a + b) / b before it is compared with the threshold: a
    nod of 32 degrees turns the extracted head branch by 16-41 degrees at the junction,
    under the 20 degree threshold in three of twelve scan sets.

    The joint goes on the branch's node `offset` `scale` past the junction and stays there:
    the poses' child axes are the chord, which pivots about the junction, so they meet
    there rather than at the joint (`_on_child_axis` put the simulated humanoid's neck 5-20
    mm low; on the node it is 1.3-6.9 mm off over twelve scan sets). In a reference pose
    whose own branch turned, the node is off by the chord's deviation (8-10 mm on the stick
    figure of the tests)."""
    ref = union.positions[union.reference]
    found: list[tuple[int, list[int], float]] = []
    for path in paths:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref[path], axis=0), axis=1))])
        for k in range(1, len(path) - 1):
            if valence[path[k]] <= 2:
                continue
            if any(u in joints for u, sk in zip(path[k + 1:], s[k + 1:]) if sk - s[k] <= reach * scale):
                continue
            beyond = [i for i in range(k + 1, len(path)) if s[i] - s[k] >= offset * scale]
            if not beyond or s[-1] <= s[beyond[0]]:
                continue
            # The skeleton runs as a chord from the junction to the branch's end, which
            # turns by less than the joint `a` past the junction: by about b / (a + b)
            # of it, b the length beyond the joint.
            a, b = s[beyond[0]] - s[k], s[-1] - s[beyond[0]]
            change = junction_change(union, path, k, scale) * (a + b) / b
            if change > threshold_deg and all(path[beyond[0]] != u for u, _, _ in found):
                found.append((path[beyond[0]], path, change))
    return found


def detect_joints(union: UnionSkeleton, *, threshold_deg: float = 20.0,
                  scale: float | None = None, symmetric: bool = True,
                  symmetry_tolerance: float = 0.15, junction_margin: float | None = None,
                  trunk_margin: float | None = None, localise: bool = True,
                  lost_end: float | None = 0.1, lost_end_reach: float = 2.0,
                  fold_deg: float | None = 150.0) -> Joints:
    """Joints of a union skeleton from the change of its bones' rotations between poses.

    Parameters
    ----------
    union : UnionSkeleton
        At least two poses.
    threshold_deg : float
        A node whose bend changes by more than this between some pair of poses is a joint.
    scale : float, optional
        Bone length used to measure bends, mm; default 5.5 % of the largest extent of the
        median pose (long enough to span an extracted skeleton's rounded elbow).
    symmetric : bool
        Copy joints onto twin limbs (see the module docstring).
    symmetry_tolerance : float
        Relative length difference under which two sibling limbs are twins.
    junction_margin : float, optional
        Nodes closer than this along a path to a branch node are not joints, mm; default
        `scale`. Where limbs leave the torso the curve skeleton turns by construction, and
        the turn moves between poses with the junction itself.
    trunk_margin : float, optional
        The same on a branch between two branch nodes (the trunk), mm; default 2 `scale`.
        Where three or four branches meet, the skeleton's turn reaches farther along the
        trunk: on the simulated humanoid's crouch the bend change right past one `scale`
        from the pelvis junction peaks 13 mm off the spine, a false joint in five of eight
        scan sets.
    localise : bool
        Place each joint on the axis of the bone that leaves it (see `_on_child_axis`)
        rather than on the skeleton node.
    lost_end : float or None
        A limb of the reference more than this fraction shorter than the median of the
        other poses' has lost its end, and no joint is kept within `lost_end_reach`
        `scale` of it (`_lost_ends`). None turns it off.
    lost_end_reach : float
        See `lost_end`; also how far, in `scale`, from where the reference's skeleton folds
        back no joint is reported (see `fold_deg`).
    fold_deg : float or None
        On each path, a pose whose own skeleton turns by more than this at some node
        (`folded`: it doubles back, which no limb does in a scan pose) is left out of the
        bend changes, and where it is the reference no joint is reported within
        `lost_end_reach` `scale` of the fold, detected or mirrored. None turns it off.

    Returns
    -------
    Joints
    """
    if int(union.used.sum()) < 2:
        raise ValueError("joint detection needs skeletons of at least two poses")
    shared = union.shared()
    ref = union.positions[union.reference]
    if scale is None:
        # The median pose's extent: a crouching reference would shrink the bones.
        extent = np.median([np.ptp(p[shared], axis=0).max() for p in union.positions[union.used]])
        scale = 0.055 * float(extent)
    if junction_margin is None:
        junction_margin = scale
    if trunk_margin is None:
        trunk_margin = 2.0 * scale
    n = ref.shape[0]
    adj = adjacency(n, union.edges)
    valence = np.array([sum(bool(shared[w]) for w in a) for a in adj])
    score = np.zeros(n)
    peak = np.zeros(n, bool)
    path_of: dict[int, list[int]] = {}
    lost_fold: set[int] = set()
    paths = _through_trunk(_paths_to_leaves(n, union.edges, union.root, shared), n, union.edges,
                           union.root, shared)
    for path in paths:
        # A pose whose skeleton folds back on this path is left out of its bends, and no
        # joint is reported near where the reference's does.
        folds = folded(union, path, scale, fold_deg) if fold_deg is not None else np.zeros((union.n_poses, len(path)), bool)
        fold = folds.any(axis=1)
        change = bend_change(union, path, scale, poses=~fold if (union.used & ~fold).sum() >= 2 else None)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref[path], axis=0), axis=1))])
        if fold[union.reference]:
            at_fold = s[folds[union.reference]]
            lost_fold.update(u for u, sk in zip(path, s) if np.abs(at_fold - sk).min() <= lost_end_reach * scale)
        junctions = s[[k for k, u in enumerate(path) if valence[u] > 2]]
        if junctions.size:
            at = [k for k, u in enumerate(path) if valence[u] > 2]
            margin = np.full(len(path), junction_margin)
            for a, b in zip(at[:-1], at[1:]):
                margin[a:b + 1] = trunk_margin
            change = np.where(np.abs(s[:, None] - junctions[None]).min(axis=1) < margin, 0.0, change)
        # A peak must be seen to fall on its leaf side: where the bend change still rises
        # at the last measured node, the rise comes from the end's own shape (on the
        # simulated humanoid a 21 degree ramp towards the head's tip in half the scan
        # sets, which blocked the neck found at the junction, `_turning_branches`).
        seen = measured(union, path, scale)
        falls = np.append(seen[1:], False)
        for k, node in enumerate(path):
            score[node] = max(score[node], change[k])
            path_of.setdefault(node, path)
            near = np.abs(s - s[k]) <= 1.5 * scale
            if change[k] > threshold_deg and change[k] >= change[near].max() and falls[k]:
                peak[node] = True
                path_of[node] = path
    nodes = list(np.flatnonzero(peak))
    # Two paths sharing a trunk can each report a peak a node apart: keep the stronger.
    nodes.sort(key=lambda u: -score[u])
    kept: list[int] = []
    for u in nodes:
        if all(np.linalg.norm(ref[u] - ref[v]) > scale for v in kept):
            kept.append(u)

    at_junction: set[int] = set()

    def place(joints: list[int]) -> np.ndarray:
        located = union.positions[:, joints].copy()
        if localise:
            for j, u in enumerate(joints):
                if u not in at_junction:
                    located[:, j] = _on_child_axis(union, path_of[u], u, set(joints), valence > 2, scale)
        return located

    def distinct(joints: list[int], located: np.ndarray) -> list[int]:
        # Two peaks on one limb can turn out to be one joint once placed: keep the first
        # (the stronger, or the detected one before one placed by symmetry).
        # Judged in the median pose: one pose's placement may be off.
        keep: list[int] = []
        for j in range(len(joints)):
            if all(np.nanmedian(np.linalg.norm(located[:, j] - located[:, i], axis=1)) > scale for i in keep):
                keep.append(j)
        return keep

    kept = [kept[i] for i in distinct(kept, place(kept))]
    # Where the reference's limb lost its end no joint is reported, detected or mirrored;
    # one detected there still bounds the child bone of the joint before it.
    lost = _lost_ends(union, scale, lost_end, lost_end_reach) | lost_fold
    by_symmetry = [False] * len(kept)
    if symmetric:
        added = [v for v in _mirror_joints(union, [u for u in kept if u not in lost],
                                           symmetry_tolerance, scale) if v not in lost]
        kept += added
        by_symmetry += [True] * len(added)
    for node, path, change in _turning_branches(union, paths, valence, kept, threshold_deg, scale):
        score[node] = max(score[node], change)
        path_of[node] = path
        kept.append(node)
        by_symmetry.append(False)
        at_junction.add(node)
    located = place(kept)
    keep = [i for i in distinct(kept, located) if kept[i] not in lost]
    kept_arr = np.array([kept[i] for i in keep], int)
    located = located[:, keep]
    by_symmetry = [by_symmetry[i] for i in keep]
    return Joints(kept_arr, score[kept_arr], np.array(by_symmetry, bool), union, located, score,
                  threshold_deg)


def _rigid(src: np.ndarray, dst: np.ndarray, flat: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and translation t with R @ src + t ≈ dst in least squares (Kabsch), for
    two corresponding point sequences. When the points are nearly collinear (second
    principal spread under `flat` of the first) their roll is unknown: R is then the
    smallest rotation between the two sequences' axes (oriented first to last point)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    spread = np.linalg.svd(src - cs, compute_uv=False)
    if len(spread) < 2 or spread[1] < flat * spread[0]:
        axes = []
        for pts in (src, dst):
            d = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)[2][0]
            axes.append(d if np.dot(d, pts[-1] - pts[0]) >= 0 else -d)
        R = _minimal_rotation(axes[0], axes[1])
        return R, cd - R @ cs
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def _anchored(union: UnionSkeleton, path: list[int], k: int, child: np.ndarray,
              junctions: list[float], earlier: list[float], scale: float, spread: float,
              min_deg: float) -> np.ndarray | None:
    """(3,) reference-pose position of the joint at `path[k]` from where the limb bends,
    mm, or None.

    For a joint that follows another on its limb (an elbow, a knee), in every used pose
    whose bones (lines fitted to the path from the previous joint, at most 2 `scale`, up to
    `scale`/2 before the node, and to `child`) turn by more than `min_deg` the two axes
    meet at the bend; its arc distance along the path from the limb's leaf end, or from
    the junction the limb leaves, is a property of the body when the skeleton holds that
    end in place. When at least two poses bend and one of the two distances agrees within
    `spread` `scale` between them (on the simulated humanoid the elbow's distance from the
    hand end within 2 mm, where the junction end drifts by 20 mm), the joint is the point
    of the reference's child axis at that distance (the median) in the reference pose:
    no parent registration involved. The leaf end is no anchor when the reference's limb
    is more than 10 % shorter than the bending poses' (it lost its end: a crouch's feet)."""
    if not earlier or (junctions and earlier[-1] < junctions[-1]):
        return None
    ref = union.positions[union.reference][path]
    s_ref = _arc(ref)
    lo = max([s_ref[k] - 2.0 * scale, earlier[-1] + scale / 2.0] + junctions[-1:])
    proximal = (s_ref >= lo) & (s_ref <= s_ref[k] - scale / 2.0)
    if proximal.sum() < 2:
        return None
    j = max([i for i in range(k) if s_ref[i] in junctions], default=0)
    from_leaf, from_junction, lengths = [], [], []
    for p in np.flatnonzero(union.used):
        poly = union.positions[p][path]
        if not np.isfinite(poly).all():
            continue
        c1, d1 = _line(poly[proximal])
        c2, d2 = _line(poly[child])
        if 1.0 - np.dot(d1, d2) ** 2 < np.sin(np.radians(min_deg)) ** 2:
            continue
        s = _arc(poly)
        at = _arc_position(poly, s, _closest_point(c1, d1, c2, d2))
        from_leaf.append(s[-1] - at)
        from_junction.append(at - s[j])
        lengths.append(s[-1] - s[j])
    if len(from_leaf) < 2:
        return None
    spreads = [np.ptp(from_leaf), np.ptp(from_junction)]
    if s_ref[-1] - s_ref[j] < 0.9 * np.median(lengths):
        spreads[0] = np.inf
    if min(spreads) > spread * scale:
        return None
    at = s_ref[-1] - np.median(from_leaf) if spreads[0] <= spreads[1] else s_ref[j] + np.median(from_junction)
    c, d = _line(ref[child])
    return c + d * np.dot(_points_at(ref, s_ref, np.array([at]))[0] - c, d)


def _arc(poly: np.ndarray) -> np.ndarray:
    """(L,) cumulative arc length of a polyline's vertices, mm."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def _line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and unit principal axis of (K, 3) points."""
    c = points.mean(axis=0)
    return c, np.linalg.svd(points - c, full_matrices=False)[2][0]


def _arc_position(poly: np.ndarray, s: np.ndarray, x: np.ndarray) -> float:
    """Arc length along polyline `poly` (vertex arcs `s`) of its point nearest `x`, mm."""
    seg = np.diff(poly, axis=0)
    t = np.clip(np.einsum("ij,ij->i", x - poly[:-1], seg) / np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12), 0, 1)
    i = int(np.argmin(np.linalg.norm(poly[:-1] + t[:, None] * seg - x, axis=1)))
    return float(s[i] + t[i] * np.linalg.norm(seg[i]))


def _closest_point(c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Midpoint of the closest points of two non-parallel lines (point c, unit direction d)."""
    A = np.array([[1.0, -np.dot(d1, d2)], [np.dot(d1, d2), -1.0]])
    u, v = np.linalg.solve(A, [np.dot(c2 - c1, d1), np.dot(c2 - c1, d2)])
    return (c1 + u * d1 + c2 + v * d2) / 2.0


def _on_child_axis(union: UnionSkeleton, path: list[int], node: int, joints: set[int],
                   branch_nodes: np.ndarray, scale: float, prior: float = 0.05,
                   reference_weight: float = 10.0, robust: float = 0.65,
                   anchor_spread: float = 0.4, anchor_min_deg: float = 12.0,
                   anchor_weight: float = 10.0) -> np.ndarray:
    """(P, 3) position of the joint at `node` in every pose, mm: the centre the bone leaving
    it turns about.

    A curve skeleton cuts the corner where a limb leaves the torso: it runs from the
    junction straight to the limb, a centimetre or more inside the shoulder or the hip, so
    the skeleton node is a poor joint position. The bone beyond the joint is rigid and its
    axis passes through the joint in every pose. Each pose's child axis (a line fitted to
    the path from `scale`/2 past the node up to 3 `scale`, or `scale`/2 before the next
    joint) is brought into the reference pose by the rigid motion of the parent bone (the
    path from the previous joint up to `scale`/2 before this one, at most 6 `scale`; for
    the first joint of a limb, the 6 `scale` of trunk before the branch node the limb
    leaves; for a joint of the trunk, the trunk from the branch node the path starts at;
    `branch_nodes` (N,) bool marks the union's branch nodes), and the joint is the
    point nearest all these lines, with a weak pull (`prior`) towards the reference node's
    projection on its own axis, which decides when the lines are parallel (a joint that
    never moved). The reference pose's own line weighs `reference_weight`: on the simulated
    humanoid it passes within a millimetre of the joint, where the others, registered by a
    parent that bends itself (a crouching trunk), pass 5–15 mm off; and a line weighs less
    the farther it passes from the point (Cauchy weights `robust` `scale` wide, six
    reweightings), so that one pose registered badly does not drag the joint along its
    axis. Where the limb's bends put the joint at a consistent distance along it
    (`_anchored`), that point pulls with weight `anchor_weight`. The result is carried
    back to every pose by the same parent motions."""
    k = path.index(node)
    P = union.n_poses
    out = union.positions[:, node].copy()
    ref_i = union.reference
    ref = union.positions[ref_i][path]
    s_ref = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))])
    later = [s_ref[i] for i in range(k + 1, len(path)) if path[i] in joints]
    reach = min(3.0 * scale, (later[0] - s_ref[k]) - scale / 2.0) if later else 3.0 * scale
    child = (s_ref >= s_ref[k] + scale / 2.0) & (s_ref <= s_ref[k] + reach)
    # The parent bone: from the previous joint of the limb, or, for the first joint of a
    # limb, the trunk before the branch node the limb leaves (a limb's first stretch moves
    # with the limb, the trunk does not). A joint of the trunk itself, with only the branch
    # node the path starts from behind it, has the trunk from there as its parent.
    end = s_ref[k] - scale / 2.0
    junctions = [s_ref[i] for i in range(1, k) if branch_nodes[path[i]]]
    earlier = [s_ref[i] for i in range(k) if path[i] in joints]
    start = end - 6.0 * scale
    if earlier and (not junctions or earlier[-1] > junctions[-1]):
        start = max(start, earlier[-1] + scale / 2.0)
    elif junctions:
        end = junctions[-1]
        start = end - 6.0 * scale
    parent = (s_ref <= end) & (s_ref >= start)
    if child.sum() < 2:
        return out
    lines: list[tuple[np.ndarray, np.ndarray, float]] = []
    motions: list[tuple[np.ndarray, np.ndarray] | None] = []
    for p in range(P):
        poly = union.positions[p][path]
        if not np.isfinite(poly).all():
            motions.append(None)
            continue
        if p == ref_i:
            R, t = np.eye(3), np.zeros(3)
        elif parent.sum() >= 2:
            R, t = _rigid(poly[parent], ref[parent])
        else:
            motions.append(None)
            continue
        motions.append((R, t))
        pts = poly[child] @ R.T + t
        c = pts.mean(axis=0)
        d = np.linalg.svd(pts - c, full_matrices=False)[2][0]
        lines.append((np.eye(3) - np.outer(d, d), c, reference_weight if p == ref_i else 1.0))
        if p == ref_i:
            x0 = c + d * np.dot(ref[k] - c, d)
    anchor = _anchored(union, path, k, child, junctions, earlier, scale, anchor_spread, anchor_min_deg)
    # Iteratively reweighted: a line that passes far from the estimate (a pose whose parent
    # registration is off) weighs less (Cauchy weights, `robust` * `scale` wide).
    n_lines = len(lines)
    x = x0
    for _ in range(6):
        A = prior * n_lines * np.eye(3)
        b = prior * n_lines * x0
        if anchor is not None:
            A += anchor_weight * np.eye(3)
            b += anchor_weight * anchor
        for M, c, wgt in lines:
            w = wgt / (1.0 + (float(np.linalg.norm(M @ (x - c))) / (robust * scale)) ** 2)
            A += w * M
            b += w * M @ c
        x = np.linalg.solve(A, b)
    for p, m in enumerate(motions):
        if m is not None:
            R, t = m
            out[p] = R.T @ (x - t)
    return out


def _leaf_limbs(union: UnionSkeleton) -> list[list[int]]:
    """The union's limbs: the shared paths from the last branch node before each leaf to
    that leaf (the reference's root junction first)."""
    ref = union.positions[union.reference]
    shared = union.shared()
    adj = adjacency(len(ref), union.edges)
    valence = np.array([sum(shared[w] for w in a) for a in adj])
    limbs = []
    for path in _paths_to_leaves(len(ref), union.edges, union.root, shared):
        starts = [k for k, u in enumerate(path[:-1]) if valence[u] > 2]
        if starts:
            limbs.append(path[starts[-1]:])
    return limbs


def _lost_ends(union: UnionSkeleton, scale: float, fraction: float | None,
               reach: float) -> set[int]:
    """Union nodes within `reach` `scale` of the leaf end of every limb (`_leaf_limbs`)
    whose reference is more than `fraction` shorter than the median of the other used
    poses' (None: no node).

    Such a reference skeleton stops short of the limb's end (a crouching figure's foot
    skeleton ends near the ankle, 20-60 mm short of the other poses'), so the union lays
    the other poses' last bend (the ankle) onto a stretch of the reference that is not
    the same part of the body: a joint measured there is 11-17 mm from any articulation
    on the simulated humanoid at 10k points (seeds 2, 3) and at 20k (seed 5), and is
    mirrored onto the twin foot. `_anchored` reads the same 10 % as a lost end."""
    if fraction is None:
        return set()
    others = np.flatnonzero(union.used & (np.arange(union.n_poses) != union.reference))
    if not others.size:
        return set()
    lost: set[int] = set()
    for limb in _leaf_limbs(union):
        s_ref = _arc(union.positions[union.reference][limb])
        typical = np.median([_arc(union.positions[p][limb])[-1] for p in others])
        if s_ref[-1] < (1.0 - fraction) * typical:
            lost.update(u for u, sk in zip(limb, s_ref) if s_ref[-1] - sk <= reach * scale)
    return lost


def _mirror_joints(union: UnionSkeleton, joints: list[int], tolerance: float,
                   scale: float, radius: float = 1.5) -> list[int]:
    """Joints to add on twin limbs: for each pair of sibling leaf paths (from one branch node
    to two leaves, through the same number of branch nodes) of similar length, each joint at
    normalised position t on one gets a twin at t on the other unless one is within
    `radius` `scale` there.

    The twin stands in for a joint the other limb did not show. `radius` is the one within
    which `detect_joints` counts two bend peaks as one joint: a joint the twin limb shows
    that near is the same joint, placed a little differently on each side. Within one
    `scale` only, on the simulated humanoid (nod, walk, wave, hand on hip; 20k points, seed
    0) the left elbow mirrored onto the right arm 17 mm from its detected elbow (1.4 mm from
    the true one) was a false joint; at 10k points seed 0 (nod, walk, wave, crouch) the shoulders' peaks,
    15 and 19 mm off on the crouch's skeleton, crossed over as two mirrored joints, one of
    them 7 mm from the true left shoulder, the other a false joint, and cut the right
    shoulder's parent bone too short to place it (19 mm off; 11 mm without the mirrors)."""
    ref = union.positions[union.reference]
    shared = union.shared()
    adj = adjacency(len(ref), union.edges)
    valence = np.array([sum(shared[w] for w in a) for a in adj])
    limbs: dict[int, list[list[int]]] = {}
    for path in _paths_to_leaves(len(ref), union.edges, union.root, shared):
        # The limb starts at the last branch node on the path.
        starts = [k for k, u in enumerate(path[:-1]) if valence[u] > 2]
        if starts:
            k = starts[-1]
            limbs.setdefault(path[k], []).append(path[k:])
    added: list[int] = []
    have = set(joints)
    for limbs_here in limbs.values():
        lengths = [np.linalg.norm(np.diff(ref[p], axis=0), axis=1).sum() for p in limbs_here]
        for i, (pi, li) in enumerate(zip(limbs_here, lengths)):
            for j, (pj, lj) in enumerate(zip(limbs_here, lengths)):
                if i == j or abs(li - lj) > tolerance * max(li, lj):
                    continue
                si = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(ref[pi], axis=0), axis=1))]) / li
                sj = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(ref[pj], axis=0), axis=1))]) / lj
                for k, u in enumerate(pi):
                    if u not in have or k == 0:
                        continue
                    target = int(np.argmin(np.abs(sj - si[k])))
                    v = pj[target]
                    if all(np.linalg.norm(ref[v] - ref[w]) > radius * scale for w in have if w in pj):
                        added.append(v)
                        have.add(v)
    return added
