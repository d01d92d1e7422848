"""Where limbs end: end nodes moved from the middle of their points to the end of the limb.

Part of step 3 of `skeleton.simplification` (its docstring tells the whole pipeline).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from skeleton.simplification import adjacency_sets, refine_embedding, walk_branch

#: The cap whose normal lines place an end: points less than this many end radii below the
#: tip (on a round tip, those whose normals are within 60 degrees of the limb's axis).
CAP_DEPTH = 0.5

#: End nodes holding fewer than this × the median points of their branch's nodes are a spur
#: of the surface at the tip (`_spur`): the crouch with noise, seed 67, 1 and 28 points
#: against a median of 335.
SPUR_SHARE = 0.1

#: Relative margin within which two points are equally far along D from the node 2 r back
#: (`refine_ends`, step 1); the one farther in space is the tip.
TIP_TIE = 0.01


def refine_ends(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
                radii: np.ndarray, surface_edges: np.ndarray | None = None,
                normals: np.ndarray | None = None, anchor_weight: float = 0.05) -> np.ndarray:
    """Put each end node at the centre of the round tip of its branch.

    An end node centred on its own points sits at their mean position along the branch,
    short of the end by about half its extent. The end of a limb (the centre of its end cap,
    where a rig puts the end joint) lies one cap radius ρ below the tip of the surface.

    0. The end's own nodes. The collapse can leave the tip of a branch on a strip of surface:
       the end node and the next hold a few points each on the limb's side (`_spur`: fewer
       than `SPUR_SHARE` × the median node of the branch), beside the node that holds the
       tip. Their points and radii (a few mm) do not show the tip: the crouch with noise,
       seed 67, whose head ends in two nodes on the face (1 and 28 points, radii 2.3 and
       3.2 mm; the node beyond them holds the top of the head, 412 points, 11.6 mm): its
       head end came 4.49 % of the height from the true one. The steps below then read the
       first node that holds its share as the end node (its position, radius and, with the
       spur's, its points) and move the tip's node: 0.69 %. The same holds for a single
       small tip node (hand on hip with noise, seed 6, a 16-point tip node beside its
       neighbour's 581: head end 0.29 -> 0.23 %).

    1. The tip direction. The axis points from the end node to the tip: the point of the end
       node and its neighbour farthest along the surface graph D (`surface_edges`), within
       the points of the branch's last ≈ 2 r (r the larger radius of the end node and its
       neighbour, as a small node at the very tip holds few points: hand on hip with noise,
       seed 6, a 16-point tip node of 4.2 mm beside its neighbour's 11.7 mm, head end 0.29 %
       of the height with the larger, 3.01 % with the node's own), from the cut across the
       limb at the node ≈ 2 r back (`_cross_section`: the points of the branch and of that
       node's other neighbour behind the plane through it normal to the way to the end
       node); without D, the point farthest in space from that node. Along the
       surface a foot bent at the ankle is followed to the toe even when the shin slopes back
       towards the heel (a crouch), where the heel is the farther in space (the crouch with
       noise, seed 5: left foot end 0.49 % of the height, 12.93 % at the point farthest in
       space; the one end that the choice takes across 2 % on the 97 clouds surveyed: the
       seven figures clean and noisy, seeds 1-6, and the crouch with 0.5 mm noise, 0-12). The distance is
       measured from 2 r back rather than from the neighbour because the collapse may leave
       the end node and its neighbour side by side over the same part (the crouched humanoid
       with 10 % missing: two nodes 1.4 mm apart each spanning the whole foot, whose toe a
       hole took; from the neighbour the heel was the farthest, and the end went there,
       26.7 mm = 11.4 % of the height from the true end; from 2 r back it goes to the toe
       stub, 12.2 mm = 5.2 % with step 3; the hole took the foot's last 13 mm, the nearest
       point left is 9.6 mm = 4.1 % from the true end, so no end inside the cloud is nearer).
       When the end node already lies within r of that tip point, the direction from it to
       the tip is its offset across the limb rather than the limb's, and the axis is taken
       from the node 2 r back instead (hand_on_hip with noise, seed 3: a 67-point end node on
       the back of the head 7 mm below its top, its neighbour the whole head, r = 15 mm; the
       axis from the end node leaned 65 degrees off the head's, the cap of step 3 took the
       head's side and the end went 6.6 mm below the true one, 2.26 % of the height; with the
       axis from 2 r back it is 0.75 %). Bench, worst end per case: seeds 1-3 within 2 %
       58 -> 59 of 63, held-out seeds 4-6 51 -> 52 (wave/noise seed 5 6.14 -> 0.99 %,
       quadruped/noise seed 6 6.58 % from 13.49); the largest losses hand_on_hip/noise
       seed 1 1.33 -> 1.73 % and hand_on_hip/missing seed 4 4.46 -> 4.97 % (off either way).
       Two points within `TIP_TIE` (1 %) of the farthest distance along D are taken as
       equally far, and the one farther in space from the node 2 r back is the tip: a head
       has two bumps at the same surface distance from the neck, its dome and its snout
       (the dog with noise, seed 6: the dome's top 43.2 mm along D and 30 mm in space from
       the node 2 r back, the snout 43.1 and 37 mm; the dome was taken, the axis leaned 50
       degrees off the snout's and the end went 12 mm behind the true one, 6.58 % of the
       height; now 0.50 %). A foot's toe, the case D is used for, was 6 % farther along D
       than the heel (the crouch with 10 % missing, seed 1), well outside the margin.
       Bench: held-out seeds 4-6 ends within 2 % 57 -> 58 of 63, mean worst end 1.58 ->
       1.48 %; seeds 1-3 59 -> 59 (mean 1.521 -> 1.522 %; the largest changes tpose/noise
       seed 1 0.97 -> 1.18 %, walk/noise seed 2 0.47 -> 0.66 %, quadruped/clean seed 3
       0.46 -> 0.40 %); node mean under 0.5 % 63 -> 62 only because quadruped/noise seed 1
       sat at 0.4999 % (0.501 %: its left forepaw's end 0.32 -> 0.37 %).
       The distance is measured from the cut rather than from that node's own points, which
       need not be a cross-section: on a slanting neck the collapse can give one node the
       throat and the next the nape above it. The dog with noise, seed 67: the node 2 r back
       held the neck's lower side, reaching 13 mm forward of it along the throat, and its
       neighbours most of the plane across the neck through it; from its points the snout
       lay at most 39.4 mm along D and the dome of the head 46.7 mm (over the nape), so the
       end went to the dome, 7.74 % of the height from the true one. From the cut the snout
       is the farthest, 60.3 mm (the top of the dome 40.8): 0.51 %. The crouch with 10 %
       missing, seed 73, whose right toes a hole took: the node 2 r back on the sloping shin
       held the front of the shin and none of its back, the heel's side, and from its points
       the heel was the farthest (the end 12.99 % of the height off, 33.8 mm behind the true one);
       from the cut it is the stub of the foot, 4.15 % (the hole's floor there 4.5 %). The
       cut is made only where the walk from the end went 2 r inside the limb (a node of
       valence 2). Where it stopped at a junction or at the other end of a short piece, the
       node's own points are kept: cut there, the ends of short pieces moved by 1-2 mm and
       flipped two joins decided by small margins (crouch with 10 % missing, seeds 67 and
       75: 6 ends, 3 branch nodes; hand on hip, seed 48: a foot fragment 20.8 and 22.0 mm
       from two ends went to the other foot). On the 31 shapes of bench_real_shapes no
       topology changes and the same tips are reached but one: TOSCA's sitting cat2 (2 ends
       and a cycle, wrong either way), whose end by the raised front paw, at the face,
       moves 9 mm towards the head, 3.0 -> 11.8 % of the height from the paw's tip (tips
       reached 2 -> 1 of 6).
       When the end node's neighbour is a junction (a limb of one node, a head hanging from
       the chest), its points are those of the body the limb leaves: they are left out of
       the tip's candidates and of the branch's points (step 3's cap), and are only the cut
       the distance is measured from. Hand on hip with 10 % missing, seed 52: a hole took
       the top of the head, one node (760 points) hanging from the chest junction (3830);
       the farthest point lay on the side of the head, and with the chest's points the cap
       of step 3 took in the shoulder beside it: the end went 25 mm down to the side, 10.55 %
       of the height off; from the head's own points 2.96 % (no point of the cloud lies
       within 4.0 % of the true end).
    2. A first estimate. The tip is found among the points of the end node and its neighbour
       that lie within r/2 of the axis (the 90th percentile of their distance along the axis,
       robust to noise), ρ is fitted to the points of the cap (lateral² = 2ρδ − δ² at depth
       δ < r below the tip, least squares, clamped to [r/4, r]), and the estimate is the
       node moved along the axis to tip − ρ. Where that percentile falls more than r short
       of the farthest point's reach along the axis, it is taken again over the points less
       than r short of that reach (the cap round the tip). On a round tip the points within
       r/2 of the axis are all on the cap; on a part flatter than r (a foot) they lie along
       its whole sole, and where a hole took the instep the percentile of all of them stopped
       short of the hole: the crouch with 10 % missing, seed 89, 4 of the 35 lay at the
       toes, the tip read 7.5 mm out against the farthest point's 27.3 (r 9.3 mm), and the
       end stayed at the ankle, 8.17 % of the height off; from the cap 2.45 % (the cloud's
       nearest point is 2.12 % from the true end). Taken over the cap alone everywhere,
       the ends of noisy clouds moved by up to 0.26 % of the height (hands and feet, most
       of them farther from the true end: hand on hip with noise, seed 89, right hand 0.22
       -> 0.48 %; bench seeds 76-81, 85-90), since their percentile reads the sole or the
       palm as well; so only where it falls a cap short.
    3. The centre of the cap. With `normals`, the end is the point nearest the normal lines
       of the branch's points less than `CAP_DEPTH` r below the tip (`refine_embedding`,
       pulled by `anchor_weight` to the estimate of step 2 in the directions the normals
       leave free). On a round tip every normal line passes through the centre of its
       sphere, and on the side of a tube through its axis, so the centre is found whatever
       part of the cap the end node's own points cover, and wherever the end node sits
       across the limb: step 2 alone moves the node along the axis only, and an end node
       off the axis stays off it (a 45-point node on the face of the T-posed humanoid's
       head, with noise: 9.4 mm in front of the head's axis, end 2.25 % of the height off;
       the dog's muzzle, whose end node holds the whole head and sits 3 mm above the muzzle's
       axis: 2.05 %). Bench, 21 cases at 20k points, worst end per case (% of height): mean
       2.09 → 1.25, within 2 % 17 → 20 of 21; tpose/noise 2.25 → 0.97, dog clean / noise /
       missing 1.75 / 2.05 / 2.30 → 0.37 / 0.49 / 0.39; hands and feet mostly 0.1–0.7 →
       0.02–0.5. Deeper caps take in the flanks of the ellipsoidal heads, whose normals
       pass below the top's centre of curvature; shallower ones hold fewer points and follow
       the noise: 0.25 / 0.4 / 0.5 / 0.6 / 1.0 / 1.5 r gave a mean worst end of 1.17 / 1.19 /
       1.25 / 1.33 / 1.89 / 2.80 %, and hand_on_hip/noise 2.18 / 1.81 / 1.33 % at 0.25 / 0.4 /
       0.5 r (19, 20, 20 of 21 cases within 2 %). A humanoid's head end lies 12 mm
       below the top of a head whose top curves with radii 12–15 mm; the cap's centre is
       found 3.5–3.8 mm below it (1.0–1.6 % of the height on the clean clouds, the largest end
       errors left there).

    Moves of more than 4 r are not made: a foot whose instep a hole took collapses, ankle
    to toes, into one end node near the ankle, 3 r short of its tip (the T-posed humanoid
    with 10 % missing: a 23 mm move at r = 8.5 mm, 2.7 r; the end was 9 % of the height off
    with a limit of 2 r).

    Parameters
    ----------
    points : (n, 3) mm ; labels : (n,) node of each point ; nodes : (N, 3) mm ;
    edges : (E, 2) ; radii : (N,) mm
    surface_edges : (F, 2) int64, optional, edges of D over `points`
    normals : (n, 3) float64, optional, unit normals of `points` (sign irrelevant)
    anchor_weight : float, pull to the estimate of step 2, as in `refine_embedding`

    Returns
    -------
    nodes : (N, 3) mm, end nodes moved
    """
    adj = adjacency_sets(len(nodes), edges)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(nodes) + 1))

    def members(vs: list[int]) -> np.ndarray:
        return np.concatenate([order[bounds[v]:bounds[v + 1]] for v in vs])

    out = nodes.copy()
    size = np.diff(bounds)
    for tip in [v for v in range(len(nodes)) if len(adj[v]) == 1]:
        spur = _spur(adj, size, tip)
        e = spur.pop()
        prev, cur, dist = e, next(x for x in adj[e] if x not in spur), 0.0
        first = cur
        path = spur + [e]
        r = float(max(radii[e], radii[first]))
        while True:
            dist += float(np.linalg.norm(nodes[cur] - nodes[prev]))
            path.append(cur)
            if dist >= 2 * r or len(adj[cur]) != 2:
                break
            nxt = [x for x in adj[cur] if x != prev][0]
            prev, cur = cur, nxt
        # a junction next to the end holds the body the limb leaves, not the limb (step 1)
        limb = path if len(adj[first]) <= 2 else spur + [e]
        ids = members(limb[:len(spur) + 2])
        if not r > 0 or len(ids) == 0:
            continue
        branch = members(limb)
        if surface_edges is not None:
            cut = members([cur])
            if dist >= 2 * r and len(adj[cur]) == 2:  # 2 r back inside the limb: cut across it
                across = _cross_section(points, members(path + [x for x in adj[cur] if x not in path]),
                                        nodes[cur], nodes[e])
                cut = across if len(across) else cut
            far = points[_geodesic_tip(points, surface_edges, np.union1d(branch, cut), cut, ids, nodes[cur])]
        else:
            far = points[ids[np.argmax(np.linalg.norm(points[ids] - nodes[cur], axis=1))]]
        axis = far - nodes[e]
        if np.linalg.norm(axis) < r:
            # the end node already sits at the tip: the way to it is its offset across the limb
            axis = far - nodes[cur]
        if np.linalg.norm(axis) == 0:
            continue
        axis /= np.linalg.norm(axis)
        rel = points[ids] - nodes[e]
        along = rel @ axis
        lateral = np.linalg.norm(rel - along[:, None] * axis, axis=1)
        near = along[(lateral < 0.5 * r) & (along > 0)]
        if len(near) < 3:
            continue
        apex = float(np.percentile(near, 90))
        reach = float((far - nodes[e]) @ axis)
        if apex < reach - r:
            # more than a cap short of the farthest point: a hole cut the part (step 2)
            near = near[near >= reach - r]
            if len(near) < 3:
                continue
            apex = float(np.percentile(near, 90))
        # radius of curvature of the tip: lateral² = 2 ρ δ − δ² at depth δ below the apex
        depth = apex - along
        cap = (depth > 0) & (depth < r)
        if cap.sum() >= 6:
            dd, ll = depth[cap], lateral[cap]
            rho = float((dd * (ll * ll + dd * dd)).sum() / (2 * (dd * dd).sum()))
            rho = min(max(rho, 0.25 * r), r)
        else:
            rho = r
        shift = apex - rho
        if abs(shift) > 4 * r:
            continue
        end = nodes[e] + shift * axis
        if normals is not None:
            below = apex - (points[branch] - nodes[e]) @ axis
            top = branch[(below > 0) & (below < CAP_DEPTH * r)]
            if len(top) >= 6:
                centre = refine_embedding(points[top], normals[top], np.zeros(len(top), np.int64),
                                          end[None], anchor_weight)[0]
                if np.linalg.norm(centre - nodes[e]) <= 4 * r:
                    end = centre
        out[tip] = end
    return out


def _spur(adj: list[set[int]], size: np.ndarray, tip: int) -> list[int]:
    """The end node `tip` and the nodes after it along its branch that each hold fewer than
    `SPUR_SHARE` × the median points (`size`: points per node) of the branch's nodes (the
    nodes of valence 2 from the tip on, and the tip), then the first node that does not
    (last): a strip of surface that the collapse left at the tip. Just [tip] when the tip
    holds its share."""
    branch = walk_branch(adj, tip, next(iter(adj[tip])))
    inner = branch[:-1] if len(adj[branch[-1]]) != 2 else branch
    typical = float(np.median(size[inner]))
    k = 0
    while k < len(inner) - 1 and size[inner[k]] < SPUR_SHARE * typical:
        k += 1
    return inner[:k + 1]


def _cross_section(points: np.ndarray, near: np.ndarray, back: np.ndarray, end: np.ndarray) -> np.ndarray:
    """The points of `near` (indices into `points`, mm) that lie behind the plane through
    `back` (mm) normal to the way from it to `end` (mm): the limb cut across there, the
    sources from which `refine_ends` measures how far along D its tip lies."""
    return near[(points[near] - back) @ (end - back) <= 0]


def _geodesic_tip(points: np.ndarray, surface_edges: np.ndarray, region: np.ndarray,
                  sources: np.ndarray, candidates: np.ndarray, origin: np.ndarray) -> int:
    """Point of `candidates` farthest along D (within `region`, which holds the sources and
    the candidates) from any of `sources`; of the candidates within `TIP_TIE` of that
    farthest distance, the one farthest in space from `origin` (mm)."""
    local = np.full(len(points), -1, np.int64)
    local[region] = np.arange(len(region))
    e = local[surface_edges]
    e = e[(e >= 0).all(1)]
    w = np.linalg.norm(points[region[e[:, 0]]] - points[region[e[:, 1]]], axis=1)
    g = sp.csr_matrix((np.maximum(w, 1e-9), (e[:, 0], e[:, 1])), shape=(len(region),) * 2)
    d = dijkstra(g, directed=False, indices=local[sources], min_only=True)[local[candidates]]
    d[~np.isfinite(d)] = -1.0
    far = float(d.max())
    # none reachable (all -1): all tied, the farthest in space
    tied = candidates[d >= ((1.0 - TIP_TIE) * far if far > 0 else far)]
    return int(tied[int(np.argmax(np.linalg.norm(points[tied] - origin, axis=1)))])
