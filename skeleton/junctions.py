"""Where branches meet: placing, splitting and merging the skeleton's branch nodes.

Step 3 and part of step 4 of `skeleton.simplification` (its docstring tells the whole
pipeline): `split_junctions` gives two branches of a fused junction (a hand resting on the
hip, run into the pelvis) their own node; `refine_junctions` puts each branch node where the
axes of its branches meet; `centre_junctions` moves it into the largest ball inscribed in
the junction where that is clearly deeper, then to the centre of that ball's top
(`ball_centre`); `merge_close_branch_nodes` merges
branch nodes closer than a few radii along the skeleton (one junction split in two).
All lengths are compared with the local radius, so every rule is scale free.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from skeleton.simplification import adjacency_edges, adjacency_sets, cycle_count, path_length, resolve_owners, walk_branch


def refine_junctions(nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray,
                     near: float = 1.0, far: float = 4.0, points: np.ndarray | None = None,
                     rank: int = 4) -> np.ndarray:
    """Move each branch node to where the axes of its branches meet.

    Around a junction the cross-sections of the branches overlap, so a node centred on its
    own points drifts into the widest branch (0.5–1 radius on a Y of tubes). The branches
    away from the junction are clean: for each branch, a line is fitted (PCA) to its nodes
    between `near` and `far` × the junction radius along the skeleton (at least three nodes
    past `near` when the branch has them), and the node is put
    at the least-squares meeting point of those lines, weakly held at its old position for
    the directions the lines leave free; a move of more than the junction's radius (nearly
    parallel branches, whose lines meet far away) is not made, nor any move when no two of
    the lines cross at more than 30°: nearly parallel lines meet nowhere, and the
    least-squares point is only their mean across (hand on hip, 0.3 % noise, seed 7: once
    `split_junctions` had given the hip its node, the pelvis kept the spine and the right
    leg, and was moved half way across to the right hip, 0.21 r deep, where
    `centre_junctions` merged it as a shallow node into the hip: two branch nodes, the
    pelvis 4.8 % of the height from the nearest. Of the 189 cases of seeds 7–15, 20k points,
    the rule keeps one node in 83, each a humanoid's pelvis with its spine and legs, which
    the lines had moved 0.26–5.2 % of the height (median 2.1 %); `centre_junctions` then
    takes it into its ball, and but for that case its error changes by at most 0.32 % of
    the height, either way).

    Given the input `points`, no move is made to where the lines meet outside the shape:
    there the depth (distance to the `rank`-th nearest point) climbs out of a window of
    2 r round the meeting point (`_climb_to_ball`), as it does where the outside opens
    wider than that (not in a narrow crotch). Quadruped, clean, seed 18: the lines moved
    the hips node, 0.67 r deep and 8.95 % of the height from the hips joint, 15 mm down
    (z 114.4 → 99.8 mm, the joint at 119) to 1.2 mm under the belly, from where the depth
    climbs out of windows of 1, 2 and 3 r (16.5, 32.0, 48.9 mm deep on their faces) and
    `centre_junctions` finds no ball: 12.4 %; now 2.24 %.

    Parameters
    ----------
    nodes : (N, 3) mm ; edges : (E, 2) ; radii : (N,) mm
    points : (n, 3) mm, optional, the input points (no test of the shape without them)
    rank : int, the depth is the distance to the rank-th nearest point

    Returns
    -------
    nodes : (N, 3) mm, branch nodes moved, others unchanged
    """
    adj = adjacency_sets(len(nodes), edges)
    out = nodes.copy()
    tree = None if points is None else cKDTree(points)
    for b in [v for v in range(len(nodes)) if len(adj[v]) > 2]:
        axes = _branch_axes(nodes, adj, b, near * radii[b], far * radii[b])
        # lines that are all nearly parallel (a spine and a leg) meet nowhere
        if any(_crossing(di, dj) for k, (_, _, di) in enumerate(axes) for (_, _, dj) in axes[k + 1:]):
            x = lines_meet(axes, nodes[b], 0.05)
            # nearly parallel branches (two legs) meet far away or nowhere, and lines can
            # meet outside the shape: keep the node
            if np.linalg.norm(x - nodes[b]) <= radii[b] and (
                    tree is None or _climb_to_ball(tree, x, float(radii[b]), rank) is not None):
                out[b] = x
    return out


def lines_meet(axes: list[tuple[int, np.ndarray, np.ndarray]], x: np.ndarray, hold: float) -> np.ndarray:
    """The least-squares meeting point (3,) mm of the lines `axes` (`_branch_axes`: first
    node, centre (3,) mm, unit direction (3,) each), held at `x` (3,) mm by `hold` × the
    number of lines for the directions the lines leave free."""
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    for _, c, d in axes:
        proj = np.eye(3) - np.outer(d, d)
        A += proj
        rhs += proj @ c
    return np.linalg.solve(A + hold * len(axes) * np.eye(3), rhs + hold * len(axes) * x)


def _branch_axes(nodes: np.ndarray, adj: list[set[int]], b: int, lo: float,
                 hi: float, shift: bool = False) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Axis of each branch at branch node `b`: a PCA line through the branch's nodes between
    `lo` and `hi` mm from `b` along the skeleton (at least three past `lo` when it has them).
    With `shift`, a branch whose first node past `lo` lies at s > lo is read from s to
    s + hi − lo: over the same stretch of its own nodes.

    Returns (first node of the branch, centre (3,) mm, unit direction (3,) pointing towards
    `b`) for each branch with at least two such nodes.
    """
    axes = []
    for first in adj[b]:
        path, prev, cur, dist, top = [], b, first, 0.0, hi
        while True:
            dist += float(np.linalg.norm(nodes[cur] - nodes[prev]))
            if shift and not path and dist > lo:
                top = hi + dist - lo
            if dist > top and len(path) >= 3:
                break
            if dist >= lo:
                path.append(cur)
            nxt = [x for x in adj[cur] if x != prev]
            if len(adj[cur]) != 2:
                break
            prev, cur = cur, nxt[0]
        if len(path) < 2:
            continue
        pts = nodes[path]
        c = pts.mean(0)
        d = np.linalg.svd(pts - c)[2][0]
        axes.append((first, c, d if (nodes[b] - c) @ d >= 0 else -d))
    return axes


def split_junctions(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
                    radii: np.ndarray, near: float = 1.0, far: float = 4.0, apart: float = 0.75,
                    reach: float = 2.0, before: float = 0.5, rank: int = 4,
                    depth_range: tuple[float, float] = (0.5, 0.95), thinner: float = 0.85,
                    through: float = 0.5, shallower: float = 0.8, passes: float = 1.0,
                    past: float = 1.0, handle_depth: float = 0.35,
                    shallow_way: float = 0.6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split off a junction that the collapse fused into a neighbouring one.

    Where a handle of the shape rests on a limb next to a junction (a hand on the hip, an
    arm's breadth from the pelvis), the collapse can run the handle's branch into the body's
    junction, which then has one branch too many (the pelvis with a spine, two legs and the
    hand). The handle and the limb it touches still show where their own junction is: their
    axes (`refine_junctions`' lines, fitted between `near` and `far` × the node radius r)
    meet there, beside the node. Two axes that pass more than r/2 apart are read again, each
    branch from its first node past `near` × r over the same (`far` − `near`) × r of its own
    nodes (`_branch_axes`' `shift`): where that node lies farther out (the collapse put the
    branch's near part into the fused node) the window holds only a few nodes, and their
    scatter tilts the axis. Hand on hip, 0.3 % noise, seed 63, where the hand's first
    node lay 3.15 r out, its three nodes within 4 r, 8.5 mm along, tilted the hand's axis
    13° out of the body's plane (2° over 3.15–6.15 r), and its pair with the left leg passed
    0.63 r apart at the hip (two branch nodes, the hip 6.84 % of the height from the
    nearest; now 1.89 %). Over hand on hip, seeds 1–60 (180 clouds), no other cloud
    changes. Read so for every pair, the axes lost two hips that had been split (noise s2:
    the hand's truer axis met the left leg's, tilted by its top node, 0.39 r deep; noise
    s51: the two arms' met 0.54 r deep beside the chest, a fourth branch node) in 1–54.
    For each node of valence ≥ 4 and each pair of its
    branches whose axes cross at more than 30° and come within 0.5 r of each other, the
    meeting point m qualifies when

    - it lies between `apart` × r and `reach` × r from the node (not the node itself);
    - it is past the node's projection by at most `before` × r on either axis, and level
      with it (within `before` × r) on at least one: beside the node, not beyond it (the
      arms of a chest meet above the head) nor ahead of it on both (that is only a
      misplaced node, which `refine_junctions` moves). For a pair holding a handle, only
      the handle's own axis counts: m is past the node on it by at most `before` × r (the
      handle ends at its junction), while the limb it rests on may run past a node that the
      collapse fused below the hip or in the crotch. Over hand on hip, seeds 1–27, all three
      conditions (81 clouds), the hips the old test vetoed lay 0.50–0.95 r past such nodes
      on the leg's axis and 0.59–1.25 r before them on the hand's (clean s18, s26, noise
      s24, holes s24), and this changes the qualifying pairs of no other node; the chests
      that a looser test for both axes split (the neck and a looped arm, clean s6, s16) have
      the arm's own axis 0.75–1.10 r past the node. But the limb runs past the node by at
      most `past` × r, the node's own cross-section: farther, m lies across the body's
      junction from the limb, not beside it (10 % missing, seed 60: the right arm's axis
      runs through the chest node and 1.75 r on, to where it meets the looped left arm's at
      the left shoulder, 0.73 r deep: a chest in two, once the spine is no handle, below);
    - no other branch's axis passes within `passes` × r of m (where a third axis passes
      too, as the trunk's does where both arms of a T-pose cross it, the whole junction
      is at m: a third axis through the junction's cross-section, of radius r); for a pair
      holding a handle (one of its branches on a cycle through the node), not every other
      branch's axis passes within `apart` × r. With `apart` (0.75) for both, the T pose's
      chest, clean, seed 46, was split: the left arm's and the neck's axes met 1.33 r
      above the node, 0.79 r deep, the spine's axis 0.94 r from there and the right arm's,
      bent down to the node, 1.08 r (three branch nodes, a second chest node 12.5 mm above
      the first); with r, over the bench at seeds 46–48, 52–54 and 58–60 (189 clouds, all
      figures and conditions) no other case changes, nor any hand on hip cloud of seeds
      1–19 (57);
    - its depth (distance to the `rank`-th nearest input point) is within `depth_range`
      × r: inside the shape, and in a part thinner than the node's cross-section (a
      limb's); two halves of one junction (a split chest) share its widest ball. For a
      pair holding a handle, at least `handle_depth` × r and at most `thinner` × the
      depth of the ball that the depth's steepest ascent from the node reaches within
      `reach` × r (`_ball_depth`). r is the fused node's, the pelvis's, and the hip where
      the hand rests is a limb's junction: with 0.3 % noise, seeds 81 and 176, the hand's
      and the left leg's axes met 1.44 and 0.95 r from the fused node, 0.40 and 0.48 r
      deep, under `depth_range[0]` (0.5), and the hip stayed fused into the pelvis (two
      branch nodes, the hip 6.41 and 6.82 % of the height from the nearest). Such a
      shallow m must be reached by the limb off the cycle through a way no narrower than
      `shallow_way` (not `through`, below) × the depth on its axis: with 0.3 % noise,
      seed 67, the looped arm's and the head's axes met in the neck, 1.10 r from the chest
      node, 0.47 r deep, the head's way narrowing to 0.51 of its axis's depth, and the
      chest was split in two (four branch nodes); the legs' ways to the hips of s81 and
      s176 narrow to 0.71 and 0.78 (0.64–1.00 on seeds 1–33, below);
    - a pair without a handle is two limbs: each of its branches leads from the node to
      an end (valence 1). A branch that leads on to another junction (a chest's spine, to
      the pelvis) ends at the node, and a meeting point on it only cuts the node's junction
      in two: an arm's axis, fitted past the shoulder, runs on into the trunk and meets the
      spine's below or beside the chest node (wave, clean, seed 36: 0.88 r from the node,
      0.83 r deep, and a second chest node 19 mm below the first, three branch nodes; wave
      with noise, seed 11, likewise, 0.89 r from the node). The hips split off without a
      handle, where a hole cut it (hand on hip with holes, seeds 1–42: s6, s7, s17, s29,
      s36), are a hand's stump and the left leg, both ending; every other split without a
      handle on seeds 1–33 (crouch with noise s2 and holes s16, walk with noise s10, rest
      with noise s25, wave with noise s11, at 7fd70eb) was a chest's. The crouch's two
      were merged back by the later steps; now their chests are 2.51 and 1.95 % from the
      joint (2.34 and 1.82 before); walk with noise, seed 42, 1.90 → 1.67 %;
    - each branch of the pair that is on no cycle through the node (the limb a handle
      rests on, or both of a pair without one) reaches m through its own tube: the least
      depth on the straight way from its axis's centre to m (at 21 points) is at least
      `through` × the depth at that centre. Less is a waist, and m lies in another part
      of the body than that branch: hand on hip with 10 % missing, seeds 16 and 18, where
      the looped arm's and the head's axes met in the neck, 1.31 and 0.94 r from the
      chest node, 0.53 and 0.85 r deep, and the chest was split in two (four branch
      nodes); the head's axis runs through the head, 1.18–1.24 r deep, and its way to m
      narrows to 0.42 of that in the neck. Over hand on hip, seeds 1–33, all three
      conditions (99 clouds), the left leg's way to the hip is 0.64–1.00 (the least with
      noise); of the 9 pairs without a handle that pass the other tests on the 252 clouds
      of seeds 1–12 (all seven figures and conditions), three have a way below half, all
      at chests (rest and wave with holes, seeds 3 and 4, meeting within `apart` × r of
      the node, which split nothing; crouch with noise, seed 7: its chest 2.31 → 2.36 %
      from the joint, failing before).

    A pair holds a handle when both its branches are on a cycle through the node, or one
    is and is the thinner (the depth at its axis's centre below the other's): a hand rests
    on a thigh. The trunk's branch on the cycle (the spine, on it only because the hand
    closes the loop through the trunk) is thicker than a limb, and with a limb it is no
    handle's pair. Hand on hip, 10 % missing, seed 60: at the chest node, the spine's axis
    0.89 r deep and the right arm's 0.57 r met 0.73 r from the node, so the node was taken
    for their junction and the head and the looped left arm went to a ball beside it: a
    chest in two (four branch nodes; now three). The looped branches at the fused hips of
    the hand on hip's clouds traced (noise s57, s63, s81, holes s53, s60, s80) are the
    hands, 0.25–0.36 r deep, against the legs' 0.53–0.73 r, and the spines, 0.79–0.96 r.

    Of the qualifying pairs, the one whose meeting point is deepest is peeled off (but a
    pair of the cycle's two branches, the hand and the spine, gives way to a handle
    resting on a limb at the same node: `_resting_first`): a new node at m takes the
    pair's two branches and those of the node's points nearer to m than to the node, and
    is joined to the node. Repeated while some node qualifies. When none of the node's
    points is nearer to m, the new node takes those of the moving branches' first nodes
    that are nearer to m than to their own node (`_points_nearer`): once a join has
    closed the hand's loop and the split runs again (`extract.centre_joined_junctions`),
    the node has been centred in the pelvis's ball and holds only the points round it.
    Hand on hip, 10 % missing, seed 42: the pelvis node's 1260 points all lay nearer to
    it than to where the hand's and the left leg's axes meet, 20 mm away, 0.76 r deep;
    the split was dropped and the hip stayed fused (two branch nodes, the hip 6.7 % of the
    height from the nearest; now 0.3 %).

    Measured on the bench's 21 cases (20k points), before the rule: on the hand-on-hip
    humanoid with noise and with holes, the hand and the left leg meet 1.0 r from the fused
    pelvis node, at the hip, at a depth of 0.61 and 0.86 r; at the chests of valence 4 the
    closest pairs meet 1.0–1.2 r from the node, but with a third axis through m (T-pose),
    at a depth of 1.06–1.2 r (hand-on-hip clean, wave with holes), or ahead of the node on
    both axes; no other node is split.

    A meeting point nearer than `apart` × r to the node makes the node the pair's own
    junction, and the other branches may have theirs beside it: the collapse fuses the
    pelvis into the hip as well as the hip into the pelvis (hand on hip, 0.3 % noise, seed
    6: one node of the spine, both legs and the hand, 1.2 % of the height from the hip
    joint, where the hand's and the left leg's axes meet 0.40 r from it; `centre_junctions`
    then took it with its four branches into the pelvis's ball, and the hip was lost, 6.67 %
    from the nearest branch node). Such a pair qualifies by the tests above but the first
    when the depth grows from the node out of a window of r round it and peaks within 2 r
    (`_ball_beside`; there the pelvis's ball, 1.43 r away, 1.30 r deep where the node is
    0.93 r), or peaks inside that window but farther from the node than m (the node lies
    nearer the pair's junction than the ball's), and neither of the pair's axes passes
    within `apart` × r of that peak (they end at the node): then the node's other branches
    are peeled off, to a new node at the peak. Hand on hip, 0.3 % noise, seed 36: the node
    of the spine, both legs and the hand, 2.2 % of the height from the hip joint, where the
    hand's and the left leg's axes meet 0.54 r from it, 0.85 r deep; the pelvis's ball
    peaks 0.83 r from it, 1.16 r deep, inside the window, and the hip had stayed fused (two
    branch nodes, the hip 6.73 % from the nearest); now 0.41 %. Over hand on hip, seeds
    1–42, all three conditions (126 clouds), the peak inside the window changes that
    cloud's skeleton only. Of the 126 cases of seeds 1–6 (20k points), four have a pair
    meeting within `apart` × r that passes the other tests: that hand on hip and three
    chests (human rest and wave with holes, seeds 3 and 4, the quadruped's with holes,
    seed 6); only at rest s3 does the depth grow out of the window too (the chest node
    sits 1 r above the chest's ball), and there the neck's axis runs 0.31 r from the
    ball's peak. A node less deep than `shallower` × the depth where its pair meets is not
    that pair's junction, though: it lies off their axes' junction, towards the shape's
    surface, and the pair is split off at m as one meeting beside the node (a node at the
    pair's junction is as deep as m, give or take the sampling). Hand on hip, 0.3 % noise, seed 23: the node of the spine,
    both legs and the hand, 0.48 r deep and 3.7 % of the height from the pelvis joint,
    whose hand's and left leg's axes meet 0.74 r from it, 0.72 r deep, 1.0 % from the hip
    joint; taken for the pair's own, with no ball beside it, the hip stayed fused (two
    branch nodes, the hip 6.58 % from the nearest); now 1.74 %. The other pairs meeting
    within `apart` × r that pass the other tests on the 252 clouds of seeds 1–12 (all
    seven figures and conditions; the hand on hip's noise s6 above, two chests of the
    humanoid and one of the quadruped) lie at nodes 0.93–1.23 r deep, deeper than their
    meeting points (0.59–0.93 r): the ratio is 0.67 at seed 23, 1.15–1.60 at the others.

    The handle's pairs are judged on their own because, on fresh seeds (7–15, 20k points,
    before the distinction), the hip was lost into the pelvis in 10 of the 27 hand-on-hip
    cases, and the tests had vetoed it in five of them: the spine, leaving the fused node at
    a slant, passed 0.06–0.27 r from the hip where the hand's and the left leg's axes meet
    (clean s8, s11, noise s13, s14), though the right leg passed 2.1–2.6 r from it; and the
    hip lay 0.96–1.00 r deep (clean s8, s14), over the 0.95 r bound. Against the ball the
    node climbs to, the hips where the split was wanted lie 0.56–0.79 of its depth deep, the
    halves of split chests 0.93–0.96 (hand on hip clean s8, walk with holes s15). Without
    the handle, the relaxed tests would split chests too: wave with holes s15, where the
    left arm, the neck and the spine meet 1.65 r from the node, the right arm 1.82 r away,
    exactly as the hip's three axes do (an extra branch node); a handle's cycle is what
    tells them apart.

    Parameters
    ----------
    points : (n, 3) mm ; labels : (n,) node of each point ; nodes : (N, 3) mm ;
    edges : (E, 2) ; radii : (N,) mm
    handle_depth : float, for a handle's pair, the least depth at m, × r
    shallow_way : float, `through` for a handle's pair meeting shallower than
        `depth_range[0]` × r
    thinner : float, for a handle's pair, the largest depth at m relative to the depth of
        the ball beside the node
    through : float, the least depth on a branch's way from its axis to m, relative to
        the depth on its axis
    shallower : float, a node less deep than this × the depth at a meeting point within
        `apart` × r of it is not that pair's junction
    passes : float, for a pair without a handle, a third branch's axis within this × r of
        the meeting point puts the whole junction there
    past : float, for a handle's pair, how far (× r) the limb it rests on may run past the
        node to the meeting point

    Returns
    -------
    labels : (n,) int64 ; nodes : (N', 3) mm ; edges : (E', 2) int64, with the new nodes
    appended after the N old ones
    """
    labels = labels.copy()
    nodes = nodes.copy()
    edges = edges.copy()
    tree = cKDTree(points)
    while True:
        adj = adjacency_sets(len(nodes), edges)
        best = None
        for b in [v for v in range(len(nodes)) if len(adj[v]) > 3]:
            r = float(radii[b])
            axes = _branch_axes(nodes, adj, b, near * r, far * r)
            own = {f: (c, d) for f, c, d in _branch_axes(nodes, adj, b, near * r, far * r, shift=True)}
            looped = {f: _on_cycle(len(nodes), edges, [b, f]) for f, _, _ in axes}
            limb = {f: _leads_to_end(adj, b, f) for f, _, _ in axes}
            girth = {f: _depth(tree, c, rank) for f, c, _ in axes}
            ball = here = None
            found = []
            for i in range(len(axes)):
                for j in range(i + 1, len(axes)):
                    (fi, ci, di), (fj, cj, dj) = axes[i], axes[j]
                    meeting = _meeting(ci, di, cj, dj)
                    if meeting is not None and np.linalg.norm(meeting[0] - meeting[1]) > 0.5 * r:
                        # axes that miss each other: read again over the branches' own nodes
                        (ci, di), (cj, dj) = own[fi], own[fj]
                        meeting = _meeting(ci, di, cj, dj)
                    if meeting is None:
                        continue
                    pi, pj, ti, tj = meeting
                    m = 0.5 * (pi + pj)
                    dist = float(np.linalg.norm(m - nodes[b]))
                    if np.linalg.norm(pi - pj) > 0.5 * r or dist > reach * r:
                        continue
                    # past the node on neither axis, level with it on one: beside the node
                    ahead_i, ahead_j = (nodes[b] - ci) @ di - ti, (nodes[b] - cj) @ dj - tj
                    # a handle resting on a limb is the thinner of the two (docstring)
                    handle = (looped[fi] and looped[fj]) or any(
                        looped[f] and not looped[g] and girth[f] < girth[g] for f, g in ((fi, fj), (fj, fi)))
                    if handle:
                        # a handle: its own axis alone (docstring)
                        if min(a for a, f in ((ahead_i, fi), (ahead_j, fj)) if looped[f]) < -before * r:
                            continue
                        # the limb it rests on runs past the node by at most the node's
                        # radius: farther, m lies across the body's junction (docstring)
                        if min((a for a, f in ((ahead_i, fi), (ahead_j, fj)) if not looped[f]), default=0.0) < -past * r:
                            continue
                    elif min(ahead_i, ahead_j) < -before * r or min(abs(ahead_i), abs(ahead_j)) > before * r:
                        continue
                    elif not (limb[fi] and limb[fj]):
                        # without a handle, a junction beside the node is two limbs'; a branch
                        # leading on to another junction (a chest's spine) ends at the node
                        continue
                    # where a third branch's axis passes too, the whole junction is at m and
                    # the node is only misplaced (`refine_junctions` moves it)
                    bound = (apart if handle else passes) * r
                    passing = [_off_axis(m, ck, dk) < bound for k, (_, ck, dk) in enumerate(axes) if k not in (i, j)]
                    if all(passing) if handle else any(passing):
                        continue
                    depth = _depth(tree, m, rank)
                    # the inscribed ball at m is a limb's, smaller than the node's cross-section;
                    # two halves of one junction (a split chest) share its widest ball
                    if handle:
                        if ball is None:
                            ball = _ball_depth(tree, nodes[b], reach * r, rank)
                        if not handle_depth * r <= depth <= thinner * ball:
                            continue
                    elif not depth_range[0] * r <= depth <= depth_range[1] * r:
                        continue
                    # a limb off the handle's cycle reaches m through its own tube, not
                    # through a waist from another part (the head, over the neck); more
                    # nearly so where m is shallower than a limb's bound (docstring)
                    way = through if depth >= depth_range[0] * r else shallow_way
                    if any(_waist_on_the_way(tree, c, m, rank, way) for f, c in ((fi, ci), (fj, cj))
                           if not looped[f]):
                        continue
                    moving, at = {fi, fj}, m
                    if here is None:
                        here = _depth(tree, nodes[b], rank)
                    if dist < apart * r and here >= shallower * depth:
                        # the pair meets at the node: the node is their junction, and the
                        # other branches' is a deeper ball beside it, if there is one
                        at = _ball_beside(tree, nodes[b], r, rank, beyond=dist)
                        moving = adj[b] - moving
                        # the pair ends at the node: the ball is on neither's axis
                        if at is None or min(_off_axis(at, ci, di), _off_axis(at, cj, dj)) <= apart * r:
                            continue
                    found.append((depth, moving, at, "both" if looped[fi] and looped[fj] else "resting" if handle else "limbs"))
            for depth, moving, at, _ in _resting_first(found):
                if best is None or depth > best[0]:
                    best = (depth, b, moving, at)
        if best is None:
            return labels, nodes, edges
        _, b, moving, m = best
        new = len(nodes)
        mine = np.nonzero(labels == b)[0]
        moved = mine[np.linalg.norm(points[mine] - m, axis=1) < np.linalg.norm(points[mine] - nodes[b], axis=1)]
        if len(moved) == 0:
            moved = _points_nearer(points, labels, nodes, adj[b] & moving, m)
        if len(moved) == 0 or len(moved) == len(mine):
            return labels, nodes, edges
        labels[moved] = new
        nodes = np.vstack([nodes, m])
        radii = np.append(radii, radii[b])
        rewired = [[new if (a == b and c in moving) else a, new if (c == b and a in moving) else c]
                   for a, c in edges.tolist()]
        edges = np.array(rewired + [[b, new]], np.int64)


def _points_nearer(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, owners: set[int],
                   m: np.ndarray) -> np.ndarray:
    """Indices of the points of the nodes `owners` nearer to `m` (3,) mm than to their own
    node (points (n, 3) mm, labels (n,), nodes (N, 3) mm)."""
    mine = np.nonzero(np.isin(labels, sorted(owners)))[0]
    return mine[np.linalg.norm(points[mine] - m, axis=1) < np.linalg.norm(points[mine] - nodes[labels[mine]], axis=1)]


def _resting_first(found: list[tuple[float, set[int], np.ndarray, str]]
                   ) -> list[tuple[float, set[int], np.ndarray, str]]:
    """The qualifying pairs of one node (`split_junctions`: depth at the meeting point, mm;
    branches to move; where to; the pair's kind: "both" branches on a cycle through the
    node, a handle "resting" on a branch off the cycle, or two "limbs"), without the "both"
    pairs when a "resting" pair qualifies too: a handle rests on a limb, and its junction
    is with that limb.

    The two looped branches at a fused hip are the hand and the spine, the two ends of the
    cycle that the hand closes through the trunk; their axes meet beside the pelvis as
    well, deeper than the hand's and the left leg's (the spine is the trunk), and peeling
    them off leaves the pelvis node with both legs and gives the hip the spine: the hip
    pair wired the other way round (hand on hip, 0.3 % noise, seeds 29, 72, 139, clean
    s158, 10 % missing s120; there the spine's and the hand's pair met 0.70–0.93 r deep,
    the hand's and the left leg's 0.57–0.75 r, both qualifying).
    """
    if any(kind == "resting" for *_, kind in found):
        return [f for f in found if f[3] != "both"]
    return found


def _depth(tree: cKDTree, x: np.ndarray, rank: int) -> float:
    """Depth (mm) at `x` (3,) mm: its distance to the `rank`-th nearest point of `tree`."""
    return float(tree.query(x, rank)[0][-1])


def _waist_on_the_way(tree: cKDTree, a: np.ndarray, b: np.ndarray, rank: int, through: float,
                      samples: int = 21) -> bool:
    """Whether the depth on the straight way from `a` to `b` (3,) mm (at `samples` points, a
    first) falls below `through` × the depth at a."""
    way = _depths_on_the_way(tree, a, b, rank, samples)
    return bool(way.min() < through * way[0])


def centre_junctions(points: np.ndarray, labels: np.ndarray, nodes: np.ndarray, edges: np.ndarray,
                     radii: np.ndarray, reach: float = 3.0, tolerance: float = 0.05, rank: int = 4,
                     samples: int = 10, gap: float = 0.25, waist: float = 0.1,
                     ball: float = 0.75, top: float = 0.1, shallow: float = 0.5,
                     only: np.ndarray | None = None, merge_factor: float = 2.5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Move each branch node to the centre of the largest ball inscribed in its junction.

    Where branches meet, the cross-sections overlap and no node is centred by its own
    points: the contraction leaves wide parts of the body (a torso) as sheets whose edges
    move under the flow (the crotch of two legs rises, the belly between a quadruped's legs
    sags), so the collapse puts the branch node anywhere on the sheet, and the axes of the
    branches (two legs and a trunk) are often near parallel and meet nowhere. The centre of
    a junction in the medial sense is the centre of its largest inscribed ball: the surface
    distance of the skeleton has its maximum where the branches' cross-sections merge into
    the widest one (the middle of a pelvis between two legs and a spine). The search runs
    over the skeleton within `reach` × the node's radius r (along the skeleton and in
    space), its edges sampled at `samples` points each, over the part of the skeleton
    nearer (along it) to this branch node than to any other, so that two junctions side by
    side (a hip where a hand rests, next to the pelvis) do not both move into the larger
    ball. The depth of a point is its
    distance to the `rank`-th nearest input point, which noise of a few points does not
    pull in. The deepest point counts only if it is a local maximum within r/2 and lies at
    least r/2 inside the search (on a trunk that thickens away from the junction the depth
    grows up to the edge of the search, which is no junction), a maximum among all the
    samples within the reach, not only the junction's own: at the border of its own part
    the depth of a hip beside a pelvis keeps growing into the pelvis's part, and that is
    the pelvis's ball (hand on hip, bench at 20k points: the left hip moved half way to
    the pelvis, 3.36 and 3.09 % of the height from its joint clean and with noise, where
    its branches' axes meet 0.52 and 1.41 % from it; now 0.52 and 1.78 %, no other
    junction of the 21 cases moves), and one not beyond a waist: a deeper ball past a
    narrowing of the body is another part of it. A sample counts only if the depth along
    the skeleton path to it, past r/2 from the node, stays above (1 − `waist`) × the lesser
    of the sample's depth and the deepest point within r/2 of the node, unless that point
    is less than r/2 deep (a node in a crotch, at the surface, lies in no ball yet). The
    quadruped's trunk has balls at the hips, spine and chest (21.8, 21.0 and 24.9 mm deep,
    from its mesh) with waists of 16.9 and 17.8 mm between them; on its noisy and holed
    clouds at seeds 2 and 3 (20k points) the hips node jumped 30–38 mm across the first
    waist into the spine's ball, 22–25 % of the height from the hips joint, 2.2–2.3 % with
    the rule; no other junction of the 63 cases of seeds 1–3 moves. The waist is read on
    the skeleton, whose edges can run below the trunk's axis: on the clean clouds of seeds 8
    and 13 the collapse left the hips node 11 mm low and 7–24 mm forward, between the
    balls of the hips and the spine (21.7–21.9 and 21.0 mm deep at the centres of their
    tops), its edges sampled the hips ball at 18.0 mm and crossed no waist on the way to
    the spine's, or one on the way to the hips', and the node went into the spine's ball,
    27 % of the height from the hips joint. So when the balls of the peaks within reach
    (`ball_centre`, depth at the centre of each top), within `top` of the deepest, include
    two with a narrowing between them (the depth on the straight segment between their
    centres below (1 − `waist`) × the shallower: two parts of the body), the junction's
    is the one nearest the hub of its branches (the mean of the points 2 r along each:
    where they come together, below the hips between the legs and the tail), and the node
    moves, when it is less deep than that ball by `tolerance`, to the sample within r of
    the ball's centre nearest to it, the skeleton's waist test put aside; those two cases
    2.36 and 2.42 % (bench 20k, seeds 7-15: no other case changes its targets; crouch with
    holes, seed 13, whose chest node lay between its chest and neck balls, stays at 2.04 %
    only because the node goes to the ball's centre, not to its deepest sample, which the
    skeleton missed). A node in no ball (the
    deepest point within r/2 of it less than r/2 deep) moves only into a ball at least
    `ball` × r deep: the junction's ball holds its branches' cross-sections and is about r
    deep, the tube of one branch about half that, and a node that the contraction left off
    the medial axis at the edge of its junction can find a tube deeper than itself within
    the reach. Over 103 moves (the bench's clean and 0.3 % noise cases, seeds 1–3, and nod,
    walk, wave, crouch with 0.5 mm noise, seeds 0–7, 20k points), six nodes in no ball
    moved: five 0.95–1.04 r deep (chests of rest, tpose and wave with noise, nod's neck,
    4.7–6.5 mm deep before, 1.1–2.0 r away), and the crouch's pelvis node at seed 4 (0.5 mm
    noise; 7.0 mm deep, r 17.2 mm, 11.6 mm from the pelvis joint) 36 mm down the right
    thigh to a point 8.6 mm = 0.50 r deep, 36 mm from the joint; it now stays. One case
    loses by it: crouch with 10 % missing, seed 3, whose chest node (3.7 mm deep, r 21.9 mm)
    had moved to a point 0.35 r deep that happened to lie nearer the chest joint (junction
    error 5.06 → 8.49 %, both beyond the 2 % target). The node
    moves only when its own depth is below (1 − `tolerance`) × that maximum, and then to
    the nearest point whose depth is above it: a tube or a trunk of even thickness has a
    flat depth along it, and there the node stays where `refine_junctions` (the branches'
    axes) put it.

    The skeleton need not pass through its junction's ball, and where a hole took part of
    the surface the depth beside it reads deep. So a node less than `shallow` × r deep
    (off the medial axis of all its branches, as in a crotch) whose depth climbs (steepest
    ascent in a window of r, else of 2 r round it: `_climb_to_ball`) to a ball at least
    `ball` × r deep, and within `tolerance` as deep as the deepest peak the skeleton's
    samples reach, takes that ball as its junction's, like the hub's choice above: it moves
    to the sample within r of the peak nearest to it. Outside the shape the depth grows out
    of both windows and the rule does not apply. Wave with 10 % missing, seed 19: the pelvis
    node lay in the crotch 0.32 r deep; its spine branch passed the pelvis's ball at 14.4 mm
    of its 15.7, and the node moved 30 mm up the spine to where a hole in the waist's back
    read 14.8 mm deep (pelvis 4.90 % of the height from its joint; now 1.53 %). Without the
    bound by the skeleton's peaks a climb can stop in a limb's tube: walk, clean, seed 11,
    whose pelvis node (0.30 r deep) climbs to the top of the left thigh (11.5 mm, 0.97 r),
    where the skeleton reaches the pelvis's ball; the node stayed in the crotch, 7.96 % off.

    Then, in its ball, the node goes to the centre of the ball's top (`ball_centre`: the
    centroid of the grid cells within `top` of the depth's peak, in a window of r
    round the node), off the skeleton's edges. Along the skeleton the node stops at the
    first sample on the plateau of the depth, wherever the collapse left it on the sheet.
    Bench, 63 cases of seeds 1–3 (20k points): the humanoid's pelvis nodes lay 0.4–2.8 %
    of the height from the joint (45 of 54 within 2 %), now 0.1–1.9 % (54); its chest
    nodes 0.3–8.5 % (13; 18 % on the wave with holes at seed 2, which loses its head), now
    1.4–3.0 % (41; the floor, the centre of the top on the mesh itself, is 1.5–2.2 %:
    bench_skeleton's junction_floor); cases meeting the junction target 14 → 39, the node
    p95 target 56 → 59, the others unchanged. Held-out seeds 4–6: 14 → 37, pelvis 40 → 51
    of 54, chest 16 → 42; node p95 52 → 54. The branches' axes do not place a junction
    better: where two of them meet (within 0.25 r, at more than 30°) inside the top, within
    r of the node, the meeting point is 2.3–3.3 % from the chest joint; the humanoid's arms
    leave the chest along the shoulders' line, 18 mm above the joint, and a quadruped's
    legs pass a leg's breadth beside its trunk's axis. A node whose depth grows out of the
    window (a hip beside a pelvis) or whose top is not enclosed (a junction of tubes of
    even thickness) stays. The quadruped's joints are not at its medial junctions (floor
    2.6 % at the hips, 4.3 % at the chest): there the nodes, which the collapse had left
    0.3–3.3 and 0.7–8.0 % off (11 and 7 of 18 within 2 %, seeds 1–6), are now 2.0–2.7 and
    4.1–4.6 % off (1 and 0).

    The node moves along the skeleton, so it can land on a node of one of its branches
    (the samples include the nodes themselves) or pass over some: on the bench's humanoid
    poses with noise of 0.5 mm at 20k points, two of 32 clouds (nod seed 1, crouch seed 2)
    had a branch node moved 7 and 11 mm exactly onto its valence-2 neighbour, an edge of
    length 0. The valence-2 nodes on the skeleton path from the node's old place to its
    new one, and a valence-2 neighbour left within `gap` × r of it, are therefore merged
    into the branch node (their points become its points, their other edges its edges):
    they stood for the part of the branch the junction now covers. A merge that would
    join two neighbours of the node (and so lose a cycle) is not made. After it, the
    shortest edge at a branch node of those 32 skeletons is 0.23 r; on the bench's 21 cases the
    junction and end errors are unchanged and the node p95 drops where a node folded
    back is gone (humanoid rest with noise 0.48 → 0.42 %, crouch with holes 1.48 → 1.38 %).

    Last, two neighbouring branch nodes left within `gap` × r of each other (the larger r)
    are one node at their midpoint, unless they share a neighbour (the merge would close
    a cycle of three into an edge) or one of them is a junction of its own beside the
    ball: two of its branches' axes crossed at its place before the move (within r/4,
    `_axes_cross_at`) and that place lies outside the ball (farther from the midpoint than
    the depth there); that node goes back to its place. A hip where the hand rests, beside
    a pelvis whose node the collapse left off its ball (hand on hip, seeds 7–15: clean s9,
    0.3 % noise s12 and s15, with holes s10), has the pelvis's ball in its own part of the
    skeleton, and both nodes climbed into it: two branch nodes, the hip 6.6–6.7 % from the
    nearest. Their axes had crossed 0.02–0.08 r from the hips, 1.12–1.49 ball depths from
    the ball's centre; of the 9 pairs merged in the 189 cases, no half of a chest has two
    axes crossing within 2 r of it. The collapse can leave a junction of four branches as
    two nodes of three, `merge_close_branch_nodes` merges them only when the path between
    them is short, and both halves then climb to the centre of the same ball. Bench, 20k
    points: the humanoid's chest as two nodes 0.4–0.5 mm apart on rest with 0.3 % noise at
    seed 6, hand on hip with noise at seed 2 and crouch with noise at seed 2 (topology
    right now, 58 → 59 of 63 on seeds 1–3, 53 → 54 on seeds 4–6); hand on hip, clean, seed
    2 had met the topology target only because its chest was two nodes where its left hip
    had gone into the pelvis (three branch nodes, as expected, two of them wrong): now it
    counts two. No other case changes.

    Then a branch node still less than `shallow` × r deep lies off the medial axis of all
    its branches (a node on a tube's axis is about r deep, one in a junction's ball
    deeper): it is where the collapse ran two branches together before they reached their
    junction, and it goes into the nearest branch node along the skeleton (within `reach` ×
    r), with the valence-2 nodes between them, unless that would lose a cycle (`_absorb`).
    The path between them may lie on a cycle: `merge_close_branch_nodes` does not merge
    across one, because a handle meets the body at a junction of its own (a hand on the
    hip, beside the pelvis), but that junction lies inside the shape, on its branches'
    axes. Bench, 20k points, after the steps above: the branch nodes of the 126 cases of
    seeds 1–6 are 0.73–1.57 r deep (the hip where a hand rests 0.84–1.21 r), but for one
    half of the hand on hip's chest, holding the neck and the hand's arm (0.3 % noise,
    seeds 3 and 6: 0.39 and 0.28 r deep, 1.77 and 1.56 r along the skeleton from the other
    half, on the hand's cycle); at seed 3 the chest then has its four branches and the
    topology is right, at seed 6 only with `split_junctions`' hip beside the pelvis (its
    three branch nodes had been a chest in two halves and the hip fused into the pelvis).
    A shallow node outside the shape (its depth climbs out of both windows of
    `_climb_to_ball`) is not merged: the contraction carried it out of the body with its
    branches, and its depth says nothing of whether they ran together. Crouch with 10 %
    missing, seeds 10 and 12: the pelvis node, with the legs and the spine, lay 0.26 and
    0.19 r deep in front of the belly (at s10 the climb leaves windows of 1, 2 and 3 r,
    20.0, 38.5 and 51.4 mm deep on their faces) and went into the chest 2.3 and 2.7 r
    along the skeleton: one branch node of valence 5, 28.0 and 31.5 % of the height from
    the pelvis joint; now two, the topology right, the pelvis node 12.5 and 11.7 % off (it
    finds no ball). Unless the path to the nearest junction lies on a cycle: there
    `merge_close_branch_nodes` did not judge the pair by its distance (a handle's own
    junction beside the body's), and a node outside the shape is no junction of a handle,
    which lies inside, on its branches' axes. Hand on hip, 0.3 % noise, seed 46: the
    collapse left the chest's upper half, with the looped arm and the head, 0.21 r deep in
    the crease between the neck and the left shoulder, 2.67 r along the cycle from the
    lower half (four branch nodes; now three, the chest 1.83 % from its joint). Over hand
    on hip, seeds 1–60 (180 clouds), that cloud alone changes. Nor does a node outside the
    shape stay when it and the nearest junction both have three branches: they are the two
    halves of a junction of four, as the crouch's pelvis and chest (three and four branches,
    merged a node of five) are not. Wave with 0.3 % noise,
    seed 86: the chest's half with the left arm and the head lay 1.5 mm outside, in the
    crease between the neck and the left shoulder, 0.25 r deep, 2.47 r along the spine from
    the other half (three branch nodes; now two).

    Last, two valence-3 nodes that the centring left within `merge_factor` × the larger r
    of each other along the skeleton (through valence-2 nodes, on no cycle), one of them
    placed and a limb of one running on past its node into the other (`_limb_runs_through`
    with `past`), are the halves of one junction of four that the collapse split
    (`_merge_centred_halves`):
    `merge_close_branch_nodes` judged their distance where the collapse had left them on the
    trunk's sheet, before they reached their balls. They become one node at their midpoint,
    which is then centred as above (its edges now run through the junction). Wave with 10 % missing, seed 86: the chest's halves (the left
    arm; the raised arm and the head) were 2.74 r apart along the spine before, 1.37 r
    after the centring, the raised arm's axis 0.58 r from the lower half (three branch
    nodes, the chest 2.86 % from the nearest; now two, 1.60 %). T pose with 10 % missing,
    seed 76: the right arm's half on the spine, 2.64 r from the chest's, 2.26 r once
    centred (three branch nodes; now two, the chest 2.26 %: its floor). Kept at the deeper
    half's place, a merged node on the spine can find no deeper ball along its edges (hand
    on hip with 10 % missing, seed 53: 8.75 % from the chest). Along a cycle the limb's
    reading does not tell the halves of a chest from a hip beside the pelvis once both are
    centred: hand on hip with 0.3 % noise, seeds 2 and 29, the left leg's axis, tilted 14°
    into the pelvis, passes 0.62 r from the pelvis node (merged: the hip fused, 6.9 and
    6.6 %), where the chest halves' limbs pass 0.60–0.75 r from the other half (holes s53,
    noise s103, which stay four branch nodes). At seed 29 the hip and the pelvis were on no
    cycle yet, 1.02 r apart, and a limb of the pelvis node passed 0.11 r from the hip node
    on the limb's own side, 58° off the line between them: a node beside the limb's root,
    which the axis passes on its way out (merged: the hip fused, 6.6 %); the halves' limbs
    run on past their node, 7–31° off that line. Full bench, 20k points, seeds 76–78 and
    85–90 (189 cases): topology 180 → 184 (wave with holes s86 and s90, with noise s86 by
    the shallow rule above, T pose with holes s76), junctions within 2 % 120 → 121, no
    target worse; at s90 only the count is right: the spine's half with the left arm went
    into the pelvis, whose leg's axis runs up the trunk past it (chest 3.93 % as before).
    Hand on hip, seeds 1–100, all three conditions (300 clouds): no case changes.
    Along a cycle the pair is read instead by its ball and by where its branches meet
    (`_halves`): the halves of one junction lie in one ball, the depth at their midpoint
    more than half their distance, and neither is a junction of its own, where two of its
    branches' axes (`_axes_cross_at` before the centring, over as many of a branch's nodes
    with `shift`) pass within r of each other and of the node. Hand on hip, the chest
    halves on the looped arm's cycle (clean s114, 0.3 % noise s103 and s170, 10 % missing
    s107): 0.9–1.2 r apart along it, the ball at their midpoint 13.3–15.2 mm deep where
    half their distance is 6.7–8.9 mm, and their branches' axes meet 2.1–3.6 r from either
    half. The hip beside the pelvis: the hand's and the left leg's axes meet 0.07–0.72 r
    from the hip node (those seeds and noise s2, s22, s63); where they meet farther, 1.41
    and 1.07 r (missing s4, noise s11), the hip node lies 9.2 and 8.4 mm deep, 25.2 and
    22.3 mm from the pelvis node, and the ball at their midpoint is 10.3 and 9.3 mm deep:
    two balls. The chest's half left on the spine 1.9–2.1 r from the other (missing s53,
    s176) lies in no ball with it (the depth at their midpoint 0.50 and 0.85 of half
    their distance), but the other half's limb runs into it: on a cycle, the limb's
    reading also makes two nodes halves when neither is a junction of its own (before:
    four branch nodes, the extra one 8.75 and 8.56 % of the height from any joint, the
    chest 5.00 and 1.85 % from the nearest; now three, junction Hausdorff errors 1.95 and
    1.80 %; the hips beside the pelvis that the limb's reading merged, noise s2 and s29,
    meet). Hand on hip, seeds 1–180, all three
    conditions (540 clouds): topology 518 → 521 (those four fixed; noise s81, whose hip
    the collapse had fused into the pelvis, 6.41 % off, had the right count only because
    its chest was in two: now one node, (4, 2, 1)); holes s105 (4, 4, 2) → (4, 3, 2);
    junctions, ends and p95 unchanged in count. Full bench, seeds 85–93 (189 cases): wave
    with holes s89, whose false cycle runs through the chest's halves, chest 2.16 → 1.98 %;
    no other figure changes.

    Measured on the procedural figures (bench/bench_skeleton.py, 20k points, 21 cases):
    the pelvis and hip junctions come within 2 % of their joints where they were 3–12 %
    off. A chest cannot come much nearer than 2 %: from the figures' meshes, the largest
    ball inscribed in the humanoid's chest is centred 6 mm above the chest joint, the
    quadruped's 8 mm behind it, and the depth between joint and centre is flat (15.3 and
    16.0 mm on the humanoid, within `tolerance`); the centre of the top is 1.5–2.2 % of the
    height from the humanoid's chest joint over the six poses, 4.3 % from the quadruped's.

    Parameters
    ----------
    points : (n, 3) mm, input points ; labels : (n,) node of each point ; nodes : (N, 3) mm ;
    edges : (E, 2) ; radii : (N,) mm
    reach : float, search radius in units of the branch node's radius (≥ 1)
    tolerance : float, relative depth below the deepest point at which the node moves
    rank : int, the distance to the surface is that of the rank-th nearest input point
    samples : int, points per edge at which the distance is evaluated
    gap : float, a neighbour nearer than `gap` × r to the moved node is merged into it
    waist : float, relative narrowing on the way to a deeper ball that makes it another part
    ball : float, least depth, in units of r, of the ball that a node in no ball moves into
    top : float, relative depth below the peak that still counts as the top of the ball
        (`ball_centre`'s tolerance)
    shallow : float, a branch node less deep than this × r is merged into the nearest one
    only : (K,) int, optional, the branch nodes to place (all when None); the others keep
        their places and still bound each node's own part of the skeleton
    merge_factor : float, two centred valence-3 halves of a junction nearer than this × r
        along the skeleton are merged (`SimplificationParams.merge_factor`'s default)

    Returns
    -------
    labels : (n,) int64 ; nodes : (N', 3) mm, branch nodes moved ; edges : (E', 2) int64 ;
    radii : (N',) mm, the rows of the nodes kept (N' = N less the merged nodes, in order)
    """
    out = nodes.copy()
    owner = np.arange(len(nodes))
    deg = np.bincount(edges.ravel(), minlength=len(nodes)) if len(edges) else np.zeros(len(nodes), int)
    branch = np.nonzero(deg > 2)[0]
    if len(branch) == 0:
        return labels.copy(), out, edges.copy(), radii.copy()
    adj = adjacency_sets(len(nodes), edges)
    crossed = {b: _axes_cross_at(nodes, adj, b, float(radii[b])) for b in branch.tolist()}
    meets = {b: _axes_cross_at(nodes, adj, b, float(radii[b]), at=1.0, apart=1.0, shift=True)
             for b in branch.tolist()}
    length = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1)
    g = sp.csr_matrix((np.maximum(length, 1e-9), (edges[:, 0], edges[:, 1])), shape=(len(nodes),) * 2)
    along, pred = dijkstra(g, directed=False, indices=branch, return_predecessors=True,
                           limit=reach * float(radii[branch].max()))
    tree = cKDTree(points)
    t = np.linspace(0.0, 1.0, samples + 1)[:, None, None]
    placed = set(branch.tolist() if only is None else np.asarray(only).tolist())
    for row, b in enumerate(branch.tolist()):
        if b not in placed:
            continue
        limit = reach * float(radii[b])
        near = along[row] <= limit
        pick = np.nonzero(near[edges[:, 0]] | near[edges[:, 1]])[0]
        sel, span = edges[pick], length[pick]
        cand = (nodes[sel[:, 0]][None] + t * (nodes[sel[:, 1]] - nodes[sel[:, 0]])[None]).reshape(-1, 3)
        # path distance of each sample from every branch node; a junction searches only
        # its own part of the skeleton (a hip next to a pelvis does not move into it)
        frac = t[:, :, 0]
        via0 = along[:, sel[:, 0]][:, None] + frac[None] * span
        via1 = along[:, sel[:, 1]][:, None] + (1.0 - frac[None]) * span
        path = np.minimum(via0, via1).reshape(len(branch), -1)
        # the node through which the path from b reaches each sample
        entry = np.where(via0[row] <= via1[row], sel[None, :, 0], sel[None, :, 1]).ravel()
        keep = (path[row] <= limit) & (np.linalg.norm(cand - nodes[b], axis=1) <= limit)
        own = np.concatenate([[True], (path[row] <= path.min(0))[keep]])
        on_edge = tree.query(cand, rank)[0][:, -1].reshape(samples + 1, len(pick))
        depth0 = _depth(tree, nodes[b], rank)
        window = 0.5 * float(radii[b])
        start = (path[row] <= window).reshape(on_edge.shape)
        # how deep the shape is at the node: the deepest point within r/2 of it (a node in a
        # crotch, at the surface, is deep only a little way in)
        there = max(depth0, float(on_edge[start].max(initial=0.0)))
        low = np.where(start, np.inf, on_edge)
        low = np.concatenate([[np.inf], _lowest_on_the_way(b, along[row], pred[row], sel, low)[keep]])
        cand, entry = np.vstack([nodes[b], cand[keep]]), np.concatenate([[b], entry[keep]])
        depth = np.concatenate([[depth0], on_edge.ravel()[keep]])
        # only a maximum inside the search counts: along a trunk that thickens away from
        # the junction the depth grows up to the edge of the search, which is no junction;
        # nor one at the border of the junction's own part, where the depth keeps growing
        # into the next junction's part (a hip beside a pelvis)
        pairs = cKDTree(cand).query_pairs(window, output_type="ndarray")
        around = depth.copy()
        np.maximum.at(around, pairs[:, 0], depth[pairs[:, 1]])
        np.maximum.at(around, pairs[:, 1], depth[pairs[:, 0]])
        peak = depth >= around
        # a deeper ball beyond a waist (the quadruped's spine, between its hips and chest) is
        # another part of the body, not this junction's
        level = (low >= (1.0 - waist) * np.minimum(there, depth)) | (there < window)
        anywhere = own & (np.linalg.norm(cand - nodes[b], axis=1) <= limit - window)
        if there < window:
            # a node in no ball moves only into the junction's ball, not along the tube of
            # one of its branches
            anywhere &= depth >= ball * float(radii[b])
        inside = anywhere & level
        ok = np.nonzero(peak & anywhere)[0]
        # (centre, depth) of the junction's ball, when a rule names one
        target = _junction_ball(tree, nodes, adj, b, float(radii[b]), cand, depth, ok, rank, shallow, ball,
                                tolerance, top, waist)
        if target is not None:
            inside = anywhere & (np.linalg.norm(cand - target[0], axis=1) <= float(radii[b]))
        ok = np.nonzero(peak & inside)[0]
        best = None
        if target is not None:
            # into that ball, at the sample nearest its centre
            if inside.any() and depth[0] < (1.0 - tolerance) * target[1]:
                good = np.nonzero(inside)[0]
                best = good[np.argmin(np.linalg.norm(cand[good] - target[0], axis=1))]
        elif len(ok) and depth[0] < (1.0 - tolerance) * depth[ok].max():
            good = np.nonzero(inside & (depth >= (1.0 - tolerance) * depth[ok].max()))[0]
            best = good[np.argmin(np.linalg.norm(cand[good] - nodes[b], axis=1))]
        if best is not None:
            out[b] = cand[best]
            # the nodes passed over, from the new place back to b
            passed, v = [], int(entry[best])
            while v != b and v >= 0:
                passed.append(v)
                v = int(pred[row, v])
            for v in passed[::-1]:
                if deg[v] == 2:
                    _absorb(b, v, adj, deg, owner)
        # now in the junction's ball: to the centre of its top, off the skeleton's edges
        centre = ball_centre(tree, out[b], float(radii[b]), top, rank)
        if centre is not None:
            out[b] = centre
        if np.array_equal(out[b], nodes[b]):
            continue
        # neighbours left beside the moved node
        for v in list(adj[b]):
            if deg[v] == 2 and np.linalg.norm(nodes[v] - out[b]) < gap * float(radii[b]):
                _absorb(b, v, adj, deg, owner)
    # two halves of one junction that went to the same ball are one node; but a junction
    # of two tubes beside the ball (a hip where a hand rests, by the pelvis) goes back
    for b in branch.tolist():
        for v in sorted(adj[b]):
            if (v > b and deg[v] > 2 and placed & {b, v}
                    and np.linalg.norm(out[v] - out[b]) < gap * float(max(radii[b], radii[v]))):
                mid = 0.5 * (out[b] + out[v])
                deep = _depth(tree, mid, rank)
                beside = [x for x in (b, v) if crossed[x] and np.linalg.norm(nodes[x] - mid) > deep]
                for x in beside:
                    out[x] = nodes[x]
                if not beside and _absorb(b, v, adj, deg, owner):
                    out[b] = mid
    # a branch node left near the surface is no junction of the shape: it goes into the
    # nearest junction along the skeleton; but not one outside the shape, which the
    # contraction carried out of the body with its branches, unless the way lies on a cycle
    # or both have three branches (two halves of a junction of four)
    for b in branch.tolist():
        if b in placed and owner[b] == b and deg[b] > 2 and _depth(tree, out[b], rank) < shallow * float(radii[b]):
            path = _path_to_junction(b, out, adj)
            if not path or path_length(out[path]) > reach * float(radii[b]):
                continue
            if (_climb_to_ball(tree, out[b], float(radii[b]), rank) is None
                    and not _on_cycle(len(nodes), adjacency_edges(adj), path)
                    and not deg[b] == deg[path[-1]] == 3):
                continue
            _absorb_path(path, adj, deg, owner)
    merged = _merge_centred_halves(tree, out, adj, deg, owner, radii, placed, meets, merge_factor, rank)
    kept = np.nonzero(owner == np.arange(len(nodes)))[0]
    if len(kept) == len(nodes):
        return labels.copy(), out, edges.copy(), radii.copy()
    remap = np.full(len(nodes), -1, np.int64)
    remap[kept] = np.arange(len(kept))
    e = owner[edges]
    e = np.unique(np.sort(e[e[:, 0] != e[:, 1]], axis=1), axis=0).reshape(-1, 2)
    result = remap[owner[labels]], out[kept], remap[e], radii[kept]
    if merged:
        # the merged halves' node into its junction's ball
        return centre_junctions(points, *result, reach, tolerance, rank, samples, gap, waist, ball, top, shallow,
                                only=remap[merged], merge_factor=0.0)
    return result


def _merge_centred_halves(tree: cKDTree, x: np.ndarray, adj: list[set[int]], deg: np.ndarray, owner: np.ndarray,
                          radii: np.ndarray, placed: set[int], meets: dict[int, bool], merge_factor: float,
                          rank: int) -> list[int]:
    """Merge two valence-3 nodes that came out of the centring as halves of one junction
    (`centre_junctions`' docstring): joined by a path through valence-2 nodes shorter than
    `merge_factor` × the larger radius (`radii` (N,) mm), one of them `placed`, read as
    halves by `_halves` (`meets`: whether two axes of a node's branches met within its
    radius before the centring). Shortest pair (in radii) first, and a node is tried in
    one merge only. The shallower (depth at its place) goes into the deeper with the nodes
    between (`_absorb`: `adj`, `deg` and `owner` change in place; not merged when a second
    way of two edges joins them, whose cycle the merge would lose), and the deeper, its
    radius kept, moves to their midpoint in `x` (N, 3) mm, the placed nodes. Returns the
    merged nodes."""
    done: set[int] = set()
    merged: list[int] = []
    while True:
        best = None
        for b in np.nonzero((owner == np.arange(len(x))) & (deg == 3))[0].tolist():
            for first in sorted(adj[b]):
                path = walk_branch(adj, b, first)
                c = path[-1]
                if c <= b or deg[c] != 3 or not placed & {b, c} or done & {b, c}:
                    continue
                ratio = path_length(x[path]) / float(max(radii[b], radii[c]))
                if ratio < merge_factor and (best is None or ratio < best[0]) and _halves(tree, x, adj, radii, meets, path, rank):
                    best = (ratio, path)
        if best is None:
            return merged
        path = best[1]
        done |= {path[0], path[-1]}
        if _depth(tree, x[path[0]], rank) > _depth(tree, x[path[-1]], rank):
            path = path[::-1]
        if not _absorb_path(path, adj, deg, owner):
            continue  # a second way between them of two edges: the merge would lose that cycle
        x[path[-1]] = 0.5 * (x[path[0]] + x[path[-1]])
        merged.append(path[-1])


def _halves(tree: cKDTree, x: np.ndarray, adj: list[set[int]], radii: np.ndarray, meets: dict[int, bool],
            path: list[int], rank: int) -> bool:
    """Whether the valence-3 nodes at the ends of `path` (at `x` (N, 3) mm) read as the
    halves of one junction (`_merge_centred_halves`): on no cycle, a limb of one runs into
    the other (`_limb_runs_through` with `past`); on a cycle, both lie in one ball (the
    depth at their midpoint, `rank`-th nearest point of `tree`, exceeds half their
    distance) or a limb of one runs into the other (as off a cycle), and neither is a
    junction of its own (`meets`: two of its branches' axes passed within its radius of
    each other and of it before the centring)."""
    b, c = path[0], path[-1]
    if _on_cycle(len(x), adjacency_edges(adj), path):
        return not (meets[b] or meets[c]) and (
            _depth(tree, 0.5 * (x[b] + x[c]), rank) > 0.5 * float(np.linalg.norm(x[b] - x[c]))
            or _limb_runs_through(x, adj, radii, b, c, past=True))
    return _limb_runs_through(x, adj, radii, b, c, past=True)


def _junction_ball(tree: cKDTree, nodes: np.ndarray, adj: list[set[int]], b: int, r: float,
                   cand: np.ndarray, depth: np.ndarray, ok: np.ndarray, rank: int, shallow: float,
                   ball: float, tolerance: float, top: float,
                   waist: float) -> tuple[np.ndarray, float] | None:
    """The ball that `centre_junctions` takes for branch node `b`'s junction when the
    skeleton's deepest samples do not settle it (its docstring): the ball a node less than
    `shallow` × r deep climbs to, or, of the balls of several peaks parted by a waist, the
    one nearest where the branches come together. `cand` (M, 3) mm are the node (first) and
    the skeleton's samples round it, `depth` (M,) mm their depths, `ok` the rows of the
    peaks that count, r (mm) the node's radius. Returns the ball's centre (3,) mm and depth
    (mm), or None."""
    if depth[0] < shallow * r:
        climbed = _climb_to_ball(tree, nodes[b], r, rank)
        if climbed is not None and climbed[1] >= max(ball * r, (1.0 - tolerance) * depth[ok].max(initial=0.0)):
            # a node off the medial axis: its junction's ball is where its depth climbs to,
            # whether or not the skeleton passes through it; not a limb's tube, less deep
            # than the deepest ball the skeleton reaches
            return climbed
    if len(ok) > 1:
        # balls of the peaks, and the one nearest where the branches come together
        hub = _branch_hub(nodes, adj, b, 2.0 * r)
        balls = [_ball_top(tree, cand[i], r, top, rank, depth[i]) for i in ok]
        ball_depth = np.array([bd for _, bd in balls])
        centres = np.array([c for c, _ in balls])
        contenders = np.nonzero(ball_depth >= (1.0 - top) * ball_depth.max())[0]
        ci = contenders[np.argmin(np.linalg.norm(cand[ok[contenders]] - hub, axis=1))]
        if any(_narrowing(tree, centres[ci], centres[k], rank) < (1.0 - waist) * min(ball_depth[ci], ball_depth[k])
               for k in contenders if k != ci):
            # two parts of the body: the junction's is the one its branches come to
            return centres[ci], float(ball_depth[ci])
    return None


def ball_centre(tree: cKDTree, x: np.ndarray, r: float, tolerance: float = 0.1, rank: int = 4,
                steps: int = 6, grow: float = 2.0) -> np.ndarray | None:
    """Centre of the largest ball inscribed in the shape near `x`: the centroid of the top of
    the depth field around it.

    The depth of a point is its distance to the `rank`-th nearest input point (as in
    `centre_junctions`). It is evaluated on a cubic grid of half-size `r` centred on `x`,
    with spacing r / `steps`; from the grid's centre a steepest ascent over the 26
    neighbours of each cell climbs to a peak. If the peak lies on the grid's boundary, the
    depth keeps growing out of the window (a hip beside a pelvis, whose ball is the
    pelvis's): there is no ball of this junction and None is returned. Otherwise the top is
    the connected (26-neighbour) set of cells {depth ≥ (1 − `tolerance`) × peak} that holds
    the peak, and the answer its centroid. The top of a junction's depth field is a short
    ridge (on the medial sheet of a flattened torso; at 5 % on the bench's clouds it spans
    a standard deviation of 0.2–0.3 r along the ridge and one cell across) along which the
    depth varies by little more than the sampling: the peak alone wanders along the ridge,
    the centroid less so, and the more cells the top holds, the less. With 0.3 % noise the
    depth is 0.7–1.4 mm short of the distance to the surface, with a standard deviation of
    0.14–0.27 mm over the top (humanoid's chest and pelvis, quadruped's chest, 20k points
    against 400k; 0.01–0.03 mm clean): a tolerance of 10 % of a 15–25 mm peak (1.5–2.5 mm)
    is well above both.
    A top must be enclosed: where it reaches the window's boundary the search is made again
    in a window `grow` times as large, and if the top reaches that one's boundary too (or
    its peak lies on it) there is no ball either. In a tube of even thickness the top runs
    along the axis out of any window, and its centroid would pull a junction of tubes into
    the inner angle of its branches (a hip where a leg and a hand's tube meet at right
    angles: 4.5 mm towards the pelvis at 5 %, of a tube radius of 10 mm). Of the 270 branch
    nodes of the bench's skeletons (seeds 1–6, before this rule), 19 have their peak on the
    first window's boundary, 65 a top that reaches it (mostly along the long axis of a
    humanoid's chest or pelvis), and of these 7 a top that reaches the doubled window's.

    Measured on the bench's cases (20k points; cases meeting the junction target, of 63,
    14 before on seeds 1–3 and 14 on held-out seeds 4–6; the step applied to the finished
    skeletons' branch nodes): a tolerance of 4, 5, 6, 8, 10, 12 % gave 36, 37, 37, 39, 39,
    38 on seeds 1–3 and 33, 32, 34, 34, 37, 37 on seeds 4–6 (2 and 3 %: 31 and 35 on
    seeds 1–3); at 5 % and without the enclosure test, which changes none of these counts,
    a window of 0.75, 1, 1.25, 1.5 r gave 34, 37, 34, 37 on seeds 1–3 (at 1.5 r the
    hand-on-hip's left hips, whose depth grows into the pelvis, find peaks inside the
    window: their mean error 2.1 → 3.9 %); 4, 6, 8 steps: 39, 37, 35; rank 8: 39; the peak
    itself 26, a depth-weighted centroid 33, the point of the top nearest the node 17.

    Parameters
    ----------
    tree : kd-tree of the input points (n, 3) mm
    x : (3,) mm, where to start ; r : float, mm, half-size of the window (the node's radius)
    tolerance : float, relative depth below the peak that still counts as its top
    rank : int ; steps : int, cells from the centre to a face of the first grid
    grow : float, size of the second window relative to the first

    Returns
    -------
    (3,) float64 mm, or None when there is no enclosed top within the windows
    """
    for half, count in ((r, steps), (grow * r, int(round(grow * steps)))):
        grid, depth = _depth_grid(tree, x, half, count, rank)
        at = _climb(depth)
        if at is None:
            return None
        labels, _ = ndimage.label(depth >= (1.0 - tolerance) * depth[at], structure=np.ones((3, 3, 3)))
        top = labels == labels[at]
        if not (top[0].any() or top[-1].any() or top[:, 0].any() or top[:, -1].any()
                or top[:, :, 0].any() or top[:, :, -1].any()):
            return grid[top.ravel()].mean(0)
    return None


def _crossing(di: np.ndarray, dj: np.ndarray) -> bool:
    """Whether two unit directions (3,) are more than 30° from parallel (either way)."""
    return float(di @ dj) ** 2 <= 0.75


def _meeting(ci: np.ndarray, di: np.ndarray, cj: np.ndarray,
             dj: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """Closest points of two axes (lines through `ci`, `cj` (3,) mm along the unit `di`,
    `dj`) that cross at more than 30°: the point of each (3,) mm and its parameter (mm
    along d from c); None for axes nearer to parallel."""
    if not _crossing(di, dj):
        return None
    cos = float(di @ dj)
    w = ci - cj
    ti = (cos * (dj @ w) - di @ w) / (1.0 - cos * cos)
    tj = ((dj @ w) - cos * (di @ w)) / (1.0 - cos * cos)
    return ci + ti * di, cj + tj * dj, ti, tj


def _axes_cross_at(nodes: np.ndarray, adj: list[set[int]], b: int, r: float, near: float = 1.0,
                   far: float = 4.0, at: float = 0.25, apart: float = 0.5, shift: bool = False) -> bool:
    """Whether two branches of branch node `b` cross at it: their axes (`_branch_axes`,
    between `near` and `far` × `r` mm, with its `shift`) at more than 30°, within `apart` ×
    r of each other, meeting within `at` × r of the node (nodes (N, 3) mm)."""
    axes = _branch_axes(nodes, adj, b, near * r, far * r, shift)
    for i in range(len(axes)):
        for j in range(i + 1, len(axes)):
            meeting = _meeting(axes[i][1], axes[i][2], axes[j][1], axes[j][2])
            if (meeting is not None and np.linalg.norm(meeting[0] - meeting[1]) <= apart * r
                    and np.linalg.norm(0.5 * (meeting[0] + meeting[1]) - nodes[b]) <= at * r):
                return True
    return False


def _off_axis(x: np.ndarray, c: np.ndarray, d: np.ndarray) -> float:
    """Distance (mm) of the point `x` (3,) from the line through `c` (3,) along the unit `d`."""
    w = x - c
    return float(np.linalg.norm(w - (w @ d) * d))


def _ball_beside(tree: cKDTree, x: np.ndarray, r: float, rank: int = 4, steps: int = 6,
                 grow: float = 2.0, beyond: float = np.inf) -> np.ndarray | None:
    """Peak of a deeper ball beside `x` (3,) mm: where the steepest ascent of the depth (as
    in `ball_centre`) from x stops in a window of half-size `grow` × `r` mm, when it leaves
    the window of half-size r (the depth keeps growing past r, as from a hip into the
    pelvis) but not the larger one, or where it stops inside the window of r when that is
    farther than `beyond` mm from x (x lies nearer something else at that distance: the
    junction where a pair of its branches meets); else None."""
    grid, depth = _depth_grid(tree, x, r, steps, rank)
    at = _climb(depth)
    if at is not None:
        peak = grid[np.ravel_multi_index(at, depth.shape)]
        return peak if np.linalg.norm(peak - x) > beyond else None
    grid, depth = _depth_grid(tree, x, grow * r, int(round(grow * steps)), rank)
    at = _climb(depth)
    return None if at is None else grid[np.ravel_multi_index(at, depth.shape)]


def _climb_to_ball(tree: cKDTree, x: np.ndarray, r: float, rank: int = 4, steps: int = 6,
                   grow: float = 2.0) -> tuple[np.ndarray, float] | None:
    """Peak (3,) mm and depth (mm) of the ball that the steepest ascent of the depth (as in
    `ball_centre`) from `x` (3,) mm reaches inside a window of half-size `r` mm, else inside
    one of half-size `grow` × r; None when it leaves both (outside the shape the depth grows
    without bound)."""
    for half, count in ((r, steps), (grow * r, int(round(grow * steps)))):
        grid, depth = _depth_grid(tree, x, half, count, rank)
        at = _climb(depth)
        if at is not None:
            return grid[np.ravel_multi_index(at, depth.shape)], float(depth[at])
    return None


def _depth_grid(tree: cKDTree, x: np.ndarray, half: float, count: int,
                rank: int) -> tuple[np.ndarray, np.ndarray]:
    """Cubic grid of half-size `half` mm centred on `x` (3,) mm, `count` cells from the
    centre to a face: its points ((2 count + 1)³, 3) mm and the depth at each (distance to
    the `rank`-th nearest point of `tree`), shaped (2 count + 1,) * 3."""
    n = 2 * count + 1
    ax = np.arange(-count, count + 1) * (half / count)
    grid = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3) + x
    return grid, tree.query(grid, rank)[0][:, -1].reshape(n, n, n)


def _ball_depth(tree: cKDTree, x: np.ndarray, half: float, rank: int = 4, steps: int = 12) -> float:
    """Depth (mm) of the ball that the steepest ascent of the depth (as in `ball_centre`)
    from `x` (3,) mm climbs to within a window of half-size `half` mm (`steps` cells from
    its centre to a face): where it stops, on the window's boundary if it gets there."""
    depth = _depth_grid(tree, x, half, steps, rank)[1]
    return float(depth[_ascend(depth)])


def _climb(depth: np.ndarray) -> tuple[int, ...] | None:
    """Steepest ascent of a depth grid (`_depth_grid`) over the 26 neighbours of each cell
    from its centre: the cell of the peak reached, or None when that lies on the grid's
    boundary (the depth keeps growing out of the window)."""
    at = _ascend(depth)
    if min(at) == 0 or max(at) == depth.shape[0] - 1:
        return None
    return at


def _ascend(depth: np.ndarray) -> tuple[int, ...]:
    """Cell where the steepest ascent of a depth grid over the 26 neighbours of each cell,
    from its centre, stops."""
    at = tuple(k // 2 for k in depth.shape)
    while True:
        box = tuple(slice(max(i - 1, 0), i + 2) for i in at)
        step = np.unravel_index(np.argmax(depth[box]), depth[box].shape)
        up = tuple(int(s.start + k) for s, k in zip(box, step))
        if depth[up] <= depth[at]:
            return at
        at = up


def _lowest_on_the_way(b: int, along: np.ndarray, pred: np.ndarray, sel: np.ndarray,
                       on_edge: np.ndarray) -> np.ndarray:
    """Lowest depth on the skeleton path from node `b` to each sample of the edges `sel`.

    The path runs along the shortest-path tree from b to one end of the sample's edge, then
    along the edge; of its two ends, the one that keeps the path deeper. Nodes the tree
    does not reach through `sel` block the path (−inf); b itself does not bound it (the
    caller gives the samples round b an infinite depth where they should not either).

    `along`, `pred` : (N,) path length from b and predecessor of each node (dijkstra);
    `on_edge` : (S + 1, M) depth of the samples t = 0 … 1 of the M edges `sel` (M, 2);
    Returns (S + 1) · M values, in the order of `on_edge.ravel()`.
    """
    edge_of = {(int(u), int(w)): i for i, (u, w) in enumerate(sel.tolist())}
    edge_of.update({(w, u): i for (u, w), i in list(edge_of.items())})
    low = np.full(len(along), -np.inf)
    low[b] = np.inf
    lowest = on_edge.min(0)
    for v in np.argsort(along).tolist():
        p = int(pred[v])
        if v != b and np.isfinite(along[v]) and p >= 0 and (p, v) in edge_of:
            low[v] = min(low[p], lowest[edge_of[(p, v)]])
    from_0 = np.minimum(np.minimum.accumulate(on_edge, axis=0), low[sel[:, 0]][None])
    from_1 = np.minimum(np.minimum.accumulate(on_edge[::-1], axis=0)[::-1], low[sel[:, 1]][None])
    return np.maximum(from_0, from_1).ravel()


def _path_to_junction(b: int, x: np.ndarray, adj: list[set[int]]) -> list[int]:
    """Nodes from branch node `b` through valence-2 nodes to the nearest other branch node
    along the skeleton (nodes at `x` (N, 3) mm), b first; [] when no branch leads to one."""
    best: list[int] = []
    for first in sorted(adj[b]):
        path = walk_branch(adj, b, first)
        if len(adj[path[-1]]) > 2 and path[-1] != b and (not best or path_length(x[path]) < path_length(x[best])):
            best = path
    return best


def _absorb(b: int, v: int, adj: list[set[int]], deg: np.ndarray, owner: np.ndarray) -> bool:
    """Merge node `v`, a neighbour of `b`, into `b` (in `adj`, `deg` and `owner`), unless they
    share a neighbour (the merge would lose a cycle). Returns whether it was merged."""
    if v not in adj[b] or owner[v] != v:
        return False
    others = adj[v] - {b}
    if others & adj[b]:
        return False
    owner[owner == v] = b
    for w in others:
        adj[w].discard(v)
        adj[w].add(b)
    adj[b] = (adj[b] - {v}) | others
    adj[v] = set()
    deg[b] += deg[v] - 2
    return True


def _absorb_path(path: list[int], adj: list[set[int]], deg: np.ndarray, owner: np.ndarray) -> bool:
    """Merge the nodes of `path` into its last node, from the one beside it back to the
    first (`_absorb`), all of them or none: `adj`, `deg` and `owner` change in place only
    when every merge is made. Returns whether they were."""
    trial = [set(a) for a in adj], deg.copy(), owner.copy()
    if not all(_absorb(path[-1], v, *trial) for v in path[-2::-1]):
        return False
    adj[:], deg[:], owner[:] = trial
    return True


def merge_close_branch_nodes(nodes: np.ndarray, edges: np.ndarray, radii: np.ndarray,
                             labels: np.ndarray, merge_factor: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge branch nodes joined by a skeleton path shorter than `merge_factor` × radius.

    A junction of four branches often comes out of the collapse as two valence-3 nodes a
    little apart; they are one junction if their distance along the skeleton is below the
    shape's local radius. A merge that would close or open a cycle is not done, nor one
    along a path that lies on a cycle: the cycles left at this stage are handles of the
    shape (a hand on the hip), and a handle meets the body at a junction of its own, next
    to the body's (the hip beside the pelvis, 1.3–1.7 radii apart). Unless a limb of one of
    the two (a branch that ends) runs into the other (`_limb_runs_through`: its axis passes
    within the node's radius r of the other node): then they are the halves of one junction
    that the collapse split along the cycle. A hip beside a pelvis has its own limb, the
    leg, beside the pelvis's, and neither runs into the other junction; the chest split in
    two along the looped arm's cycle has the head hanging from the upper half, and the head
    runs on into the lower, where the spine and the other arm meet. Hand on hip, clean
    seeds 39, 46, 60, 0.3 % noise s41, s49, 10 % missing s40, s54: the head's axis 0.41–0.89 r
    from the other half, four branch nodes. Over hand on hip seeds 1–60 (180 clouds: clean,
    0.3 % noise, 10 % missing), of the 80 pairs on a cycle within `merge_factor` at this
    stage, the 35 away from the chest (a hip and a pelvis) have no limb within 1.58 r of
    the other node; of the 45 at the chest, 23 have one within r (0.29–0.95 r; the others
    mostly come together later, in one ball, `centre_junctions`). Topology 160 -> 167 of
    180 (the seven above; none lost), junctions within 2 % 155 -> 154 (clean s11's hip
    1.58 -> 2.04 %: the looped arm hangs from the merged node, and its nodes move with the
    hand's axis), ends and node p95 unchanged. Merging along a cycle path can lose a cycle
    (two paths between the nodes), so the cycle count is checked; along a path on no
    cycle, a chain of bridges, the count cannot change.

    Returns
    -------
    labels, edges : as in `prune_short_branches`
    """
    n_nodes = len(nodes)
    adj = adjacency_sets(n_nodes, edges)
    deg = np.array([len(a) for a in adj])
    owner = np.arange(n_nodes)
    for b in np.nonzero(deg > 2)[0].tolist():
        for first in list(adj[b]):
            path = walk_branch(adj, b, first)
            cur = path[-1]
            if deg[cur] < 3 or cur == b:
                continue
            if path_length(nodes[path]) >= merge_factor * max(radii[b], radii[cur]):
                continue
            if _on_cycle(n_nodes, edges, path) and not _limb_runs_through(nodes, adj, radii, b, cur):
                continue
            ob, oc = owner[b], owner[cur]
            while owner[ob] != ob:
                ob = owner[ob]
            while owner[oc] != oc:
                oc = owner[oc]
            if ob == oc:
                continue
            trial = owner.copy()
            for v in path:
                r = v
                while trial[r] != r:
                    r = trial[r]
                trial[r] = ob
            if _cycles(resolve_owners(trial), edges) == _cycles(resolve_owners(owner), edges):
                owner = trial
    owner = resolve_owners(owner)
    e = owner[edges]
    e = np.unique(np.sort(e[e[:, 0] != e[:, 1]], axis=1), axis=0).reshape(-1, 2)
    return owner[labels], e


def _limb_runs_through(nodes: np.ndarray, adj: list[set[int]], radii: np.ndarray, b: int, c: int,
                       near: float = 1.0, far: float = 4.0, within: float = 1.0, past: bool = False) -> bool:
    """Whether a limb of branch node `b` or `c` (a branch leading to an end) has its axis
    (`_branch_axes` between `near` and `far` × the node's radius r) pass within `within` × r
    of the other node (nodes (N, 3) mm, radii (N,) mm): the limb runs into the other's
    junction, and the two are its halves. With `past`, only where the other node lies past
    the limb's node on that axis, away from the limb: a node on the limb's own side lies
    beside the limb's root, which its axis passes on the way out."""
    for x, y in ((b, c), (c, b)):
        r = float(radii[x])
        for first, centre, d in _branch_axes(nodes, adj, x, near * r, far * r):
            if (_leads_to_end(adj, x, first) and _off_axis(nodes[y], centre, d) < within * r
                    and (not past or (nodes[y] - nodes[x]) @ d > 0)):
                return True
    return False


def _leads_to_end(adj: list[set[int]], b: int, first: int) -> bool:
    """Whether the branch from node `b` through its neighbour `first` ends at an end node
    (valence 1): a limb, not a way on to another junction."""
    return len(adj[walk_branch(adj, b, first)[-1]]) == 1


def _on_cycle(count: int, edges: np.ndarray, path: list[int]) -> bool:
    """Whether the ends of `path` stay connected without the path's edges."""
    steps = {(min(a, b), max(a, b)) for a, b in zip(path[:-1], path[1:])}
    keep = np.array([(min(a, b), max(a, b)) not in steps for a, b in edges.tolist()], bool)
    e = edges[keep]
    g = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(count, count))
    comp = connected_components(g, directed=False)[1]
    return bool(comp[path[0]] == comp[path[-1]])


def _cycles(owner: np.ndarray, edges: np.ndarray) -> int:
    e = owner[edges]
    e = np.unique(np.sort(e[e[:, 0] != e[:, 1]], axis=1), axis=0).reshape(-1, 2)
    return cycle_count(len(owner), e)


def _branch_hub(nodes: np.ndarray, adj: list[set[int]], b: int, reach: float) -> np.ndarray:
    """Mean of the points `reach` mm along each branch of branch node `b` (or the branch's
    last node, of valence != 2, when it is shorter)."""
    tips = []
    for first in adj[b]:
        path = walk_branch(adj, b, first)
        steps = np.linalg.norm(np.diff(nodes[path], axis=0), axis=1)
        along = np.cumsum(steps)
        far = np.nonzero(along >= reach)[0]
        if len(far):
            i = int(far[0])
            f = (reach - (along[i - 1] if i else 0.0)) / max(float(steps[i]), 1e-12)
            tips.append(nodes[path[i]] + f * (nodes[path[i + 1]] - nodes[path[i]]))
        else:
            tips.append(nodes[path[-1]])
    return np.mean(tips, axis=0)


def _ball_top(tree: cKDTree, x: np.ndarray, r: float, top: float, rank: int,
              fallback: float) -> tuple[np.ndarray, float]:
    """Centre of the top of the ball at `x` (`ball_centre`) and the depth there (mm), or x
    and `fallback` when it has no enclosed top."""
    c = ball_centre(tree, x, r, top, rank)
    return (x, fallback) if c is None else (c, _depth(tree, c, rank))


def _narrowing(tree: cKDTree, a: np.ndarray, b: np.ndarray, rank: int, samples: int = 11) -> float:
    """Least depth (mm) on the straight segment from `a` to `b` (3,) mm, at `samples` points."""
    return float(_depths_on_the_way(tree, a, b, rank, samples).min())


def _depths_on_the_way(tree: cKDTree, a: np.ndarray, b: np.ndarray, rank: int, samples: int) -> np.ndarray:
    """Depths (samples,) mm (`_depth`) at `samples` points evenly along the straight segment
    from `a` to `b` (3,) mm, a first."""
    return tree.query(a + np.linspace(0.0, 1.0, samples)[:, None] * (b - a), rank)[0][:, -1]
