"""Benchmark of curve-skeleton extraction (skeleton.extract) against pc-skeletor 1.0.0.

Clouds are sampled from the procedural figures of `sim.figures` (humanoid in six poses,
quadruped at rest) clean, with Gaussian noise of 0.3 % of the height, and with 10 % of
the surface missing in patches. Both systems get the same points. Figures, per case:

- topology: ends, branch nodes and independent cycles equal to the ground truth's
  (the bones plus the loop-closing edges of the pose) — 1 or 0;
- structure (``structure_ok``): the topology's counts right AND the branches joined as in
  the truth (`structure_diff`) — 1 or 0. Both graphs are reduced to their key nodes
  (degree 1 or > 2) joined by chains of degree-2 nodes, a multigraph (two chains between
  the same pair count twice; a ring of degree-2 nodes only is a loop); the skeleton's
  ends are matched one to one to the true ends, its branch nodes to the true branch
  joints, by least total distance; the structure is right iff the matched key multigraphs
  are equal edge for edge (the humanoid's chest is one node of degree 4; in hand_on_hip
  the left hip is a key node of degree 3, the hand's chain ending there). Counts are not
  enough: wave with 10 % missing, seed 90, had five ends and two branch nodes as the
  truth has with the left arm hanging from the pelvis. A wrong structure prints
  ``structure_diff`` (value: lines) with a readable ``note``, e.g. "l_hand_end chain
  ends at pelvis, truth chest". At 14362cd (session 14), dev: counts right and structure
  wrong in 3 of the 252 cases of seeds 85-96 (rest and wave holes s90, hand on hip holes
  s95) and 8 of hand on hip's 540 (seeds 1-180, three conditions; its holes s95 is the
  full bench's), ten clouds; four of them (rest holes s90, hand on hip noise s29 and s139,
  clean s158) meet every other target;
- node error: distance of the skeleton nodes to the nearest true bone, mean and 95th
  percentile, % of the figure's height. The bones are not everywhere on the shape's
  medial axis: the quadruped's spine bone runs 2–4 mm (1.2–2.3 % of its height) above the
  middle of its trunk between y = −10 and 20 mm (top and bottom of the trunk measured on
  a 200k-point sample), so a centred curve skeleton has a p95 near 2 % there;
- junction error: for each true branch joint, the distance to the nearest skeleton branch
  node, the largest over the joints, % of height (100 when there is no branch node); each
  joint's own error is printed too (``junction/<joint>``). The true branch joints are the
  joints of degree > 2 in the bones plus the loop-closing edges: the humanoid's pelvis
  (spine, two legs) and chest (spine, neck, two clavicles), in hand_on_hip also the left
  hip (where the hand closes the loop); the quadruped's hips (spine, tail, two legs) and
  chest (spine, neck, two legs). Whether a curve skeleton can have them: the humanoid's
  pelvis joint is at the centre of its ellipsoid, where the branches' cross-sections
  merge, which is where a curve skeleton's junction is expected; the quadruped's hips joint
  is 4.5 mm below its ellipsoid's centre (2.4 % of its height). The chest joint is where
  the axes of the buried clavicle cones meet, 6 mm below the centre of the humanoid's chest
  ellipsoid (8 mm behind it in the quadruped); a curve skeleton of the surface sees the
  arms join somewhere in the chest volume between the two, so 1–3 % of the error at a
  chest is geometric rather than the extraction's. The metric is kept as it is (stricter);
  read the per-joint figures with that in mind, next to the floor below;
- junction floor (``junction_floor/<joint>``, computed once per figure pose and printed
  with each of its cases): how far each true branch joint is from the medial junction of
  the figure's own mesh, % of height: the estimator that places our branch nodes
  (`skeleton.junctions.ball_centre`, the centroid of the top of the depth field) run on a
  dense noiseless sample of the mesh (200k points) from the true joint, with the joint's
  depth as the window (`skeleton_floors.medial_junctions`). A branch node at the medial junction is that far from the joint
  however well it is extracted: pelvis 0.07–0.20 %, humanoid chest 1.5–1.8 % (crouch
  2.2 %), quadruped hips 2.6 %, chest 4.3 %. A joint whose depth grows out of the window
  (the hand-on-hip's left hip, beside the pelvis) has no junction ball of its own and no
  floor line. ``cases_meeting/junctions_within_2pct_of_truth_or_medial`` counts the cases
  whose every true branch joint has a branch node within 2 % of it or of that medial
  junction: the misses it leaves are the extraction's, not the floor's. No other placement
  tried does better (`bench/junction_placement.py`, session 15, seeds 1-30: cases with every
  branch joint within 2 %, 424 of 630 today, 0-345 where the branch axes' meeting point
  places the node, guarded or not, 424 at best with it only where there is no ball), and
  the surface hardly records where those joints are: with the bones started at the medial
  junction instead, the humanoid's mesh moves at most 1.04 mm (at the shoulders only), the
  crouch's 0.99 mm, the quadruped's 0.86 mm at the hips and 0.33 mm on 26 of 32,810
  vertices at the chest, against a 0.3 % noise of 0.55-1.06 mm (``--surface``);
- end error: the same for the true end joints and the skeleton's ends (each end's own
  error is printed too, ``end/<joint>``);
- end floor (``end_floor/<joint>``, printed where over 0.5 %): how far the cloud's tip of
  that limb lies behind the whole surface's, along the end bone, % of height
  (`skeleton_floors.retreated_tips`): a hole that took the tip leaves nothing a skeleton
  end could stand for nearer the true end. ``cases_meeting/ends_within_2pct_of_truth_or_tip``
  counts the cases whose every true end has a skeleton end within 2 % of it or of the end
  moved back by that retreat: the misses it leaves are the extraction's;
- junction / end Hausdorff error: the larger of that and the distance from each skeleton
  branch node (end) to the nearest true one, so that spurious branch nodes and ends count
  too (a skeleton with dozens of them scores well on the one-sided error alone);
- time, s.
Then our time against n (5k…100k, humanoid at rest) with the fitted exponent, and our peak
memory at 100k points, each run in a fresh process.

pc-skeletor runs as a subprocess in its own virtualenv (bench/.venv-pcskeletor, see
shared/PEERS.md). Its weights are tuned for metre-scale input and it drops contracted
points near the origin, so it is given the cloud scaled to a 1.8 m tall figure (the scale
at which the issue measured it) and shifted by 2 m on each axis; its nodes are mapped back.

Run: ``.venv/bin/python bench/bench_skeleton.py [--n 20000] [--quick] [--no-peer] [--seeds 1,2,3]
[--fill-holes] [--poses humanoid/hand_on_hip] [--conditions missing10%]`` (``--fill-holes``
measures the optional hole fill of `skeleton.holes`, off by default; the scaling figures are
always without it; ``--poses`` and ``--conditions`` run a part of the cases).
Prints one JSON object per line, whether each case meets each of the issue's targets
(``skeleton/<case>/meets/<target>``) and how many cases meet each
(``skeleton/all/cases_meeting/...``); ``bench/compare_skeleton.py A.jsonl B.jsonl`` compares
two runs case by case. Seed 1 alone is optimistic: run several seeds before
reading a figure as met. Seeds 1-6 have shaped the extraction's rules (1-3 to develop them,
4-6 measured after each change), so they flatter it: seeds 7-9, first run in session 5,
gave topology 53 of 63 cases where 1-3 and 4-6 gave 62 each with the same code. Judge a
change on seeds it was not developed on, and move to fresh ones once a set has steered a
rule. Session 6 developed on 7-15 and held 16-21 out (topology 111 -> 118 of 126 there,
no case worse). Session 7 developed on 1-21 and held 22-27 out (topology 112 -> 113 of 126
there: the rules of one session rarely reach the next seeds' faults); then 22-27 and 28-33
(hand on hip; 28-30 whole) checked one more rule. Holes fall on the same places of the body
for every pose at one seed, so count fixed seeds as well as cases. Session 8 developed on
1-33; its contraction change was measured on 1-39 (747 cases: topology 722 -> 730), its
three rules of pieces and junctions were held out of 34-42. Session 9 developed on 1-42
and held out 43-60 (topology 357 -> 361 of 378; the optional hole fill, 43-48: 117 -> 121
of 126) and hand on hip 61-75 (37 -> 38 of 45). Session 10 developed on 1-60 and held out
61-75 (topology 302 -> 304 of 315) and hand on hip 76-90 (36 -> 41 of 45). Session 11
developed on 1-75 and held out 76-84 (topology 182 -> 184 of 189, ends within 2 % of the
truth or the retreated tip 184 -> 189) and hand on hip 91-105 (39 -> 39 of 45). Session 12
developed on 1-84 (hand on hip alone: 1-105) and held out 85-90 (topology 118 -> 118 of 126)
and hand on hip 106-150 (124 -> 125 of 135). Session 13 developed on 1-90 (1-150) and held
out 91-96 (125 -> 126 of 126) and hand on hip 151-180 (83 -> 85 of 90); but the full bench's
hand_on_hip case at seed s is the same cloud as hand on hip alone's seed s (same figure,
same sampling), so its +1 there (holes s92) was a dev cloud: count those cases once, with
hand on hip alone. Session 14 developed on 1-180 in both and held out 181-189 (189 cases:
no case changed; topology and structure 184 of 189) and hand on hip 181-225 (135 clouds:
topology and structure 128 -> 130, junctions within 2 % 117, ends 125, p95 135, no count
worse). Session 15 developed on 1-189 (hand on hip alone: 1-225) and held out 190-198
without the hand on hip case (162 cases: topology 160 -> 160, structure 160 -> 160, ends
within 2 % of the truth or the tip 159 -> 160) and hand on hip 226-270 (135 clouds:
topology 129 -> 129, structure 127 -> 129); one more rule of that session (split_junctions
rerun after a join on a looped skeleton) was held out of hand on hip 271-300 (90 clouds:
topology 84 -> 85, holes s300) and the full bench's holes cases of 199-204 (36, no change).
Validate on 205 and up (hand on hip alone: 301 and up).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.figures import make_figure, sample_cloud  # noqa: E402
from skeleton.branches import collapse  # noqa: E402
from skeleton.extract import run_extraction  # noqa: E402
from skeleton_floors import dense_surface, medial_junctions, retreated_tips, true_graph  # noqa: E402

PEER = "pc-skeletor 1.0.0"
PEER_PYTHON = ROOT / "bench" / ".venv-pcskeletor" / "bin" / "python"
PEER_HEIGHT_M = 1.8
PEER_SHIFT_M = 2.0
CACHE = ROOT / "bench" / "out"

PEER_SCRIPT = r"""
import json, sys, time
import numpy as np, open3d as o3d
from pc_skeletor import LBC
pts = np.load(sys.argv[1])
pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
t = time.perf_counter()
lbc = LBC(point_cloud=pcd, down_sample=-1)
lbc.extract_skeleton()
lbc.extract_topology()
seconds = time.perf_counter() - t
json.dump({"seconds": seconds, "nodes": np.asarray(lbc.skeleton.points).tolist(),
           "edges": [[int(a), int(b)] for a, b in lbc.skeleton_graph.edges()]}, open(sys.argv[2], "w"))
"""

MEMORY_SCRIPT = r"""
import resource, sys, time
sys.path.insert(0, sys.argv[1])
from sim.figures import make_figure, sample_cloud
from skeleton.extract import run_extraction
pts, _ = sample_cloud(make_figure("humanoid", "rest"), int(sys.argv[2]), seed=3)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter()
run_extraction(pts)
print(time.perf_counter() - t, before / 1024.0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
"""


def emit(figure: str, value: float, unit: str, peer_value: float | None = None,
         note: str | None = None) -> None:
    """Print one figure as a JSON line; `note` (a readable text, e.g. a structure diff)
    is added as a field of its own only when given."""
    ratio = None
    if peer_value is not None and peer_value != 0 and np.isfinite(peer_value):
        ratio = round(float(value) / float(peer_value), 4)
    line = {"figure": figure, "value": round(float(value), 4), "unit": unit,
            "peer": PEER if peer_value is not None else None,
            "peer_value": None if peer_value is None else round(float(peer_value), 4),
            "ratio": ratio}
    if note is not None:
        line["note"] = note
    print(json.dumps(line), flush=True)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) distance of points p (n, 3) to the nearest of the segments a[i]–b[i]."""
    ab = b - a
    t = np.clip(np.einsum("nsk,sk->ns", p[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    foot = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - foot, axis=2).min(1)


def topology(nodes: np.ndarray, edges: np.ndarray) -> dict[str, int]:
    """Ends, branch nodes, independent cycles and components of a skeleton graph (nodes
    without edges are in none)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    used = deg > 0
    g = csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(nodes),) * 2)
    comp = connected_components(g, directed=False)[1]
    n_comp = len(np.unique(comp[used]))
    return {"ends": int((deg == 1).sum()), "branch_nodes": int((deg > 2).sum()),
            "cycles": int(len(edges) - used.sum() + n_comp), "components": n_comp}


#: Stand-in key node of a ring of degree-2 nodes only (a component without ends or branch
#: nodes): each such ring is one loop on it.
RING = -1


def key_chains(edges: np.ndarray, n_nodes: int) -> list[tuple[int, int]]:
    """The graph's topological branches (`skeleton.branches.collapse`) as the pairs of key
    nodes (degree 1 or > 2) they join: one (a, b) pair per chain, a <= b, a == b for a loop
    from a key node back to itself; a multigraph, so two chains between the same pair are
    listed twice. A ring of degree-2 nodes only is one (RING, RING) loop. Nodes without
    edges are in none. The graph is simple (a `Skeleton`'s edges, pc-skeletor's networkx
    graph): `collapse` refuses a self-edge."""
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    if len(edges) == 0:
        return []
    graph = collapse(np.zeros((n_nodes, 3)), edges)     # positions do not matter here
    # a ring's key node is one of its degree-2 nodes (`collapse`)
    key = [RING if v == 2 else int(k) for k, v in zip(graph.key_nodes, graph.valence)]
    return [(min(key[a], key[b]), max(key[a], key[b])) for a, b in (br.ends for br in graph.branches)]


def _match_key_nodes(fig, nodes: np.ndarray, ours: np.ndarray, true_idx: np.ndarray,
                     kind: str) -> dict[int, str]:
    """Names of the skeleton's key nodes `ours` (one kind: ends or branch nodes), matched
    one to one to the true joints `true_idx` of the same kind by least total distance;
    a node left over is named for its kind and the nearest joint of any kind
    ("+end@l_wrist")."""
    from scipy.optimize import linear_sum_assignment
    names = {}
    if len(ours) and len(true_idx):
        cost = np.linalg.norm(nodes[ours][:, None] - fig.joints[true_idx][None], axis=2)
        for r, c in zip(*linear_sum_assignment(cost)):
            names[int(ours[r])] = fig.joint_names[true_idx[c]]
    for o in ours:
        if int(o) not in names:
            near = int(np.linalg.norm(fig.joints - nodes[o], axis=1).argmin())
            names[int(o)] = f"+{kind}@{fig.joint_names[near]}"
    return names


def structure_diff(fig, nodes: np.ndarray, edges: np.ndarray) -> list[str]:
    """How the skeleton's key multigraph differs from the truth's, one readable line per
    difference (empty when they are equal edge for edge).

    Both graphs are reduced to key nodes joined by chains (`key_chains`); the skeleton's
    ends and branch nodes are named for the true ends and branch joints they match
    (`_match_key_nodes`), so degree-2 nodes and the chains' lengths do not matter, only
    which key nodes each chain joins. A chain of ours whose key node also has a missing
    chain reads "l_hand_end chain ends at pelvis, truth chest" (an end's chain preferred
    as the anchor), followed by how far a matched node of it lies from its joint when that
    is over 2 % of the height and which joint it is nearest ("l_hip's node 24.9 % off, by
    chest": a match forced by the one-to-one assignment); the rest read "extra chain a-b"
    / "no chain a-b"."""
    gt_edges, gdeg = true_graph(fig)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    names = {RING: "ring"}
    names.update(_match_key_nodes(fig, nodes, np.nonzero(deg == 1)[0], np.nonzero(gdeg == 1)[0], "end"))
    names.update(_match_key_nodes(fig, nodes, np.nonzero(deg > 2)[0], np.nonzero(gdeg > 2)[0], "branch"))
    true_names = {RING: "ring", **{j: n for j, n in enumerate(fig.joint_names)}}

    def pairs(chains, label) -> Counter:
        return Counter(tuple(sorted((label[a], label[b]))) for a, b in chains)

    truth = pairs(key_chains(gt_edges, len(fig.joints)), true_names)
    ours = pairs(key_chains(edges, len(nodes)), names)
    missing, extra = list((truth - ours).elements()), list((ours - truth).elements())
    gap = {n: 100 * np.linalg.norm(nodes[i] - fig.joints[fig.joint_names.index(n)]) / fig.height_mm
           for i, n in names.items() if n in fig.joint_names}
    near = {n: fig.joint_names[int(np.linalg.norm(fig.joints - nodes[i], axis=1).argmin())]
            for i, n in names.items() if n in gap}
    ends = {fig.joint_names[j] for j in np.nonzero(gdeg == 1)[0]}
    lines = []
    for a, b in sorted(extra, key=lambda p: not (set(p) & ends)):
        shared = [(x, y) for x, y in ((a, b), (b, a)) if any(x in m for m in missing)]
        if not shared:
            lines.append(f"extra chain {a}-{b}")
            continue
        anchor, to = min(shared, key=lambda p: p[0] not in ends)
        m = next(m for m in missing if anchor in m)
        missing.remove(m)
        far = [f"{n}'s node {gap[n]:.1f} % off, by {near[n]}" for n in dict.fromkeys((anchor, to))
               if gap.get(n, 0) > 2.0]
        lines.append(f"{anchor} chain ends at {to}, truth {m[1] if m[0] == anchor else m[0]}"
                     + (f" ({', '.join(far)})" if far else ""))
    lines += [f"no chain {a}-{b}" for a, b in missing]
    return lines


def score(fig, nodes: np.ndarray, edges: np.ndarray) -> dict:
    """Quality figures of a skeleton graph against the figure's ground truth (module doc)."""
    gt_edges, gdeg = true_graph(fig)
    height = fig.height_mm
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    used = deg > 0
    topo = topology(nodes, edges)
    n_comp, cycles = topo["components"], topo["cycles"]
    ends, branches = np.nonzero(deg == 1)[0], np.nonzero(deg > 2)[0]
    d = _segment_distance(nodes[used], fig.joints[gt_edges[:, 0]], fig.joints[gt_edges[:, 1]])

    def worst_gap(true_idx: np.ndarray, ours: np.ndarray) -> float:
        if len(true_idx) == 0:
            return 0.0
        if len(ours) == 0:
            return 100.0
        gap = np.linalg.norm(fig.joints[true_idx][:, None] - nodes[ours][None], axis=2).min(1)
        return float(100 * gap.max() / height)

    def hausdorff(true_idx: np.ndarray, ours: np.ndarray) -> float:
        if len(true_idx) == 0 and len(ours) == 0:
            return 0.0
        if len(true_idx) == 0 or len(ours) == 0:
            return 100.0
        gap = np.linalg.norm(fig.joints[true_idx][:, None] - nodes[ours][None], axis=2)
        return float(100 * max(gap.min(0).max(), gap.min(1).max()) / height)

    true_ends, true_branches = np.nonzero(gdeg == 1)[0], np.nonzero(gdeg > 2)[0]
    topology_ok = int(len(ends) == len(true_ends) and len(branches) == len(true_branches)
                      and cycles == len(fig.extra_edges) and n_comp == 1)
    diff = structure_diff(fig, nodes, edges)
    by_joint = {fig.joint_names[j]: worst_gap(np.array([j]), branches) for j in true_branches}
    end_by_joint = {fig.joint_names[j]: worst_gap(np.array([j]), ends) for j in true_ends}
    return {
        "junction_by_joint": by_joint,
        "end_by_joint": end_by_joint,
        "junction_hausdorff_pct": hausdorff(true_branches, branches),
        "end_hausdorff_pct": hausdorff(true_ends, ends),
        "ends": len(ends), "true_ends": len(true_ends),
        "branch_nodes": len(branches), "true_branch_nodes": len(true_branches),
        "cycles": cycles, "true_cycles": len(fig.extra_edges),
        "topology_ok": topology_ok,
        "structure_ok": int(topology_ok == 1 and not diff),
        "structure_diff": diff,
        # a skeleton without an edge has no node on it: as far off as a missing end
        "node_err_mean_pct": float(100 * d.mean() / height) if len(d) else 100.0,
        "node_err_p95_pct": float(100 * np.percentile(d, 95) / height) if len(d) else 100.0,
        "junction_err_pct": worst_gap(true_branches, branches),
        "end_err_pct": worst_gap(true_ends, ends),
    }


def medial_ok(fig, nodes: np.ndarray, edges: np.ndarray, medial: dict[str, np.ndarray]) -> bool:
    """Whether every true branch joint has a branch node within 2 % of the height of the
    joint or of its medial junction (`medial_junctions`): the junction target with the
    floor taken out, so that its misses are the extraction's."""
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    branches = nodes[np.bincount(edges.ravel(), minlength=len(nodes)) > 2]
    _, gdeg = true_graph(fig)
    for j in np.nonzero(gdeg > 2)[0]:
        targets = [fig.joints[j]] + ([medial[fig.joint_names[j]]] if fig.joint_names[j] in medial else [])
        gap = min((np.linalg.norm(branches - t, axis=1).min() for t in targets), default=np.inf) \
            if len(branches) else np.inf
        if 100 * gap / fig.height_mm > 2.0:
            return False
    return True


def tips_ok(fig, nodes: np.ndarray, edges: np.ndarray, tips: dict[str, np.ndarray]) -> bool:
    """Whether every true end has a skeleton end within 2 % of the height of the end or of
    its retreated tip (`skeleton_floors.retreated_tips`): the end target with the holes'
    floor taken out, so that its misses are the extraction's."""
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    ends = nodes[np.bincount(edges.ravel(), minlength=len(nodes)) == 1]
    if len(ends) == 0:
        return False
    for name, tip in tips.items():
        end = fig.joints[fig.joint_names.index(name)]
        gap = min(np.linalg.norm(ends - end, axis=1).min(), np.linalg.norm(ends - tip, axis=1).min())
        if 100 * gap / fig.height_mm > 2.0:
            return False
    return True


def run_peer(pts_mm: np.ndarray, height_mm: float) -> tuple[np.ndarray, np.ndarray, float] | None:
    """pc-skeletor's skeleton graph of a cloud: nodes (mm), edges and its own run time (s).

    Results are cached in bench/out/ (git-ignored) by a hash of the input, since the peer
    takes tens of seconds per cloud and does not change between runs.
    """
    if not PEER_PYTHON.exists():
        return None
    scale = PEER_HEIGHT_M / height_mm          # metres per mm for a 1.8 m figure
    scaled = pts_mm * scale + PEER_SHIFT_M
    key = hashlib.sha256(np.ascontiguousarray(scaled).tobytes()).hexdigest()[:20]
    cache = CACHE / f"pcskeletor-{key}.json"
    if cache.exists():
        out = json.loads(cache.read_text())
    else:
        with tempfile.TemporaryDirectory() as tmp:
            src, dst = Path(tmp) / "in.npy", Path(tmp) / "out.json"
            np.save(src, scaled)
            proc = subprocess.run([str(PEER_PYTHON), "-c", PEER_SCRIPT, str(src), str(dst)],
                                  capture_output=True, text=True, timeout=1800)
            if proc.returncode != 0:
                print(json.dumps({"peer_error": proc.stderr.strip().splitlines()[-1:]}), file=sys.stderr)
                return None
            out = json.loads(dst.read_text())
        CACHE.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(out))
    nodes = (np.asarray(out["nodes"], float).reshape(-1, 3) - PEER_SHIFT_M) / scale
    return nodes, np.asarray(out["edges"], np.int64).reshape(-1, 2), float(out["seconds"])


#: The issue's targets, per case, and the junction and end targets with their floors taken
#: out (`medial_ok`, `tips_ok`).
TARGETS = {
    "topology": lambda r: r["topology_ok"] == 1,
    "structure": lambda r: r["structure_ok"] == 1,
    "node_mean_under_0.5pct": lambda r: r["node_err_mean_pct"] < 0.5,
    "node_p95_under_1.5pct": lambda r: r["node_err_p95_pct"] < 1.5,
    "junctions_within_2pct": lambda r: r["junction_err_pct"] <= 2.0,
    "junctions_within_2pct_of_truth_or_medial": lambda r: r["junction_medial_ok"],
    "ends_within_2pct": lambda r: r["end_err_pct"] <= 2.0,
    "ends_within_2pct_of_truth_or_tip": lambda r: r["tips_ok"],
}


#: The figure poses of the full bench, as (body, pose).
POSES = [("humanoid", p) for p in ("rest", "tpose", "walk", "wave", "hand_on_hip", "crouch")] + \
    [("quadruped", "rest")]
#: The sampling conditions: name, Gaussian noise (fraction of the height), missing fraction.
CONDITIONS = [("clean", 0.0, 0.0), ("noise0.3%", 0.003, 0.0), ("missing10%", 0.0, 0.1)]


def quality(args: argparse.Namespace) -> None:
    poses = [("humanoid", "rest"), ("humanoid", "hand_on_hip")] if args.quick else list(POSES)
    if args.poses:
        poses = [tuple(p.split("/")) for p in args.poses]
    conditions = [c for c in CONDITIONS if not args.conditions or c[0] in args.conditions]
    totals: dict[str, list] = {}
    meets: dict[str, list[bool]] = {name: [] for name in TARGETS}
    cases = [(body, pose, c, seed) for body, pose in poses for c in conditions for seed in args.seeds]
    figures = {bp: make_figure(*bp) for bp in poses}
    surfaces = {} if args.peer_only else {bp: dense_surface(fig) for bp, fig in figures.items()}
    medial = {bp: medial_junctions(figures[bp], surface) for bp, surface in surfaces.items()}
    for body, pose, (cname, noise, missing), seed in cases:
        fig = figures[(body, pose)]
        pts, _ = sample_cloud(fig, args.n, noise_mm=noise * fig.height_mm, missing_fraction=missing, seed=seed)
        if args.peer_only:
            run_peer(pts, fig.height_mm)
            continue
        t = time.perf_counter()
        res = run_extraction(pts, fill_holes=args.fill_holes)
        ours_t = time.perf_counter() - t
        ours = score(fig, res.skeleton.nodes, res.skeleton.edges)
        ours["seconds"] = ours_t
        ours["junction_medial_ok"] = medial_ok(fig, res.skeleton.nodes, res.skeleton.edges, medial[(body, pose)])
        tips = retreated_tips(fig, pts, surfaces[(body, pose)])
        ours["tips_ok"] = tips_ok(fig, res.skeleton.nodes, res.skeleton.edges, tips)
        peer = None
        if args.peer:
            out = run_peer(pts, fig.height_mm)
            if out is not None:
                peer = score(fig, out[0], out[1])
                peer["seconds"] = out[2]
        case = f"{body}/{pose}/{cname}/n={args.n}" + (f"/seed={seed}" if len(args.seeds) > 1 else "")
        for name, ok in TARGETS.items():
            meets[name].append(bool(ok(ours)))
            emit(f"skeleton/{case}/meets/{name}", meets[name][-1], "bool")
        for key, unit in (("topology_ok", "bool"), ("structure_ok", "bool"), ("ends", "count"),
                          ("branch_nodes", "count"), ("cycles", "count"), ("node_err_mean_pct", "% height"),
                          ("node_err_p95_pct", "% height"), ("junction_err_pct", "% height"),
                          ("end_err_pct", "% height"), ("junction_hausdorff_pct", "% height"),
                          ("end_hausdorff_pct", "% height"), ("seconds", "s")):
            emit(f"skeleton/{case}/{key}", ours[key], unit, None if peer is None else peer[key])
            totals.setdefault(key, []).append((ours[key], None if peer is None else peer[key]))
        if ours["structure_diff"]:
            emit(f"skeleton/{case}/structure_diff", len(ours["structure_diff"]), "chains",
                 note="; ".join(ours["structure_diff"]))
        for name, value in ours["junction_by_joint"].items():
            emit(f"skeleton/{case}/junction/{name}", value, "% height",
                 None if peer is None else peer["junction_by_joint"][name])
        for name, centre in medial[(body, pose)].items():
            floor = 100 * np.linalg.norm(centre - fig.joints[fig.joint_names.index(name)]) / fig.height_mm
            emit(f"skeleton/{case}/junction_floor/{name}", floor, "% height")
        for name, value in ours["end_by_joint"].items():
            emit(f"skeleton/{case}/end/{name}", value, "% height",
                 None if peer is None else peer["end_by_joint"][name])
        for name, tip in tips.items():
            retreat = 100 * np.linalg.norm(tip - fig.joints[fig.joint_names.index(name)]) / fig.height_mm
            if retreat > 0.5:
                emit(f"skeleton/{case}/end_floor/{name}", retreat, "% height")
        emit(f"skeleton/{case}/true_ends_branch_cycles",
             100 * ours["true_ends"] + 10 * ours["true_branch_nodes"] + ours["true_cycles"], "code")
    for name, oks in meets.items():
        emit(f"skeleton/all/cases_meeting/{name}", int(np.sum(oks)), f"of {len(oks)} cases")
    for key, pairs in totals.items():
        ours_v = float(np.mean([p[0] for p in pairs]))
        peer_vals = [p[1] for p in pairs if p[1] is not None]
        emit(f"skeleton/all/{key}_mean", ours_v, "mean over cases",
             float(np.mean(peer_vals)) if len(peer_vals) == len(pairs) else None)


def scaling(args: argparse.Namespace) -> None:
    sizes = [5000, 20000] if args.quick else [5000, 10000, 20000, 50000, 100000]
    times = []
    for n in sizes:
        proc = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT, str(ROOT), str(n)],
                              capture_output=True, text=True, timeout=1800, check=True)
        seconds, rss_before, rss_peak = map(float, proc.stdout.split())
        times.append(seconds)
        peer_t = None
        if args.peer and n in (15000, 20000, 30000):
            fig = make_figure("humanoid", "rest")
            pts, _ = sample_cloud(fig, n, seed=3)
            out = run_peer(pts, fig.height_mm)
            peer_t = None if out is None else out[2]
        emit(f"skeleton/time/humanoid/rest/n={n}", seconds, "s", peer_t)
        emit(f"skeleton/peak_rss/humanoid/rest/n={n}", rss_peak, "MiB")
    slope = np.polyfit(np.log(sizes), np.log(times), 1)[0]
    emit("skeleton/time_exponent", slope, "d log t / d log n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="points per cloud for the quality figures")
    ap.add_argument("--quick", action="store_true", help="two poses, two sizes")
    ap.add_argument("--no-peer", dest="peer", action="store_false", help="skip pc-skeletor")
    ap.add_argument("--only", choices=("quality", "scaling"), default=None)
    ap.add_argument("--peer-only", action="store_true", help="only fill the peer cache")
    ap.add_argument("--fill-holes", action="store_true",
                    help="run_extraction(fill_holes=True): fill the clouds' holes first (skeleton.holes)")
    ap.add_argument("--seeds", type=lambda v: [int(x) for x in v.split(",")], default=[1],
                    help="sampling seeds, comma separated (default 1); case names get /seed=S when several")
    ap.add_argument("--poses", type=lambda v: v.split(","), default=None,
                    help="body/pose pairs, comma separated (e.g. humanoid/hand_on_hip); default all")
    ap.add_argument("--conditions", type=lambda v: v.split(","), default=None,
                    help=f"conditions, comma separated, of {[c[0] for c in CONDITIONS]}; default all")
    args = ap.parse_args()
    known = {f"{b}/{p}" for b, p in POSES}
    for value, valid, what in ((args.poses, known, "pose"),
                               (args.conditions, {c[0] for c in CONDITIONS}, "condition")):
        bad = sorted(set(value or ()) - valid)
        if bad:
            ap.error(f"unknown {what} {', '.join(bad)}; known: {', '.join(sorted(valid))}")
    if args.only in (None, "quality"):
        quality(args)
    if args.only in (None, "scaling") and not args.peer_only:
        scaling(args)


if __name__ == "__main__":
    main()
