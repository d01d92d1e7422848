"""Curve skeletons and matching on real shapes (../shared/data), beside the procedural figures.

Simulated figures alone can hide what real data shows, so the extraction and the matching run
here on two public data sets (see ../shared/data/README.md):

- TOSCA meshes: cat, dog, david, victoria, four poses each, with the same vertex order in every
  pose. The cloud is one fixed subset of `--n` vertex ids per class, so point i is the same
  surface point in every pose. Limb tips are found once, in pose 0, by extreme coordinates
  (`landmarks`), and are the same vertices in the other poses. Figures per mesh:
  ends, branch nodes, independent cycles and components of the skeleton (the shapes have
  genus 0: every cycle is spurious); ``tips_reached``: the share of limb tips with a skeleton
  end within 6 % of the shape's height (an end sits about a limb radius inside its tip);
  ``contact_bridges``: the share of the edges of the global triangulation D that join
  points at least 3 times farther apart in pose 0 than in this one (no surface edge, which
  the near-isometric poses keep at its length: parts that touch in this pose), and ``bridges_within_sampling``: the share of those no longer,
  against the mean length of the edges at their ends, than the 95th percentile of the
  surface edges (a gap below the sampling, which no rule on the cloud alone can tell from
  the surface; `contact_bridges`);
  per pose pair (pose 0 onto each other pose, `skeleton.matching.match_skeletons`):
  ``tips_mapped``: of the tips reached in both poses by an end the match takes part in (it
  leaves fingers out as detail), the share whose end is matched to the other pose's end of
  the same tip (a left hand onto the left hand).
- Point sets of Cao et al. 2010 (cloudcontr): ends and cycles where the shape fixes them (a
  horse, camel and dinosaur have four legs, a head and a tail, except horse_v1987, which has
  no tail; the running man five limbs;
  the fertility statue has genus 4, the plate with nine handles genus 9); the others
  (woman, eagle, simple joint, ...) are reported without a target. The shapes known to
  have handles are extracted with ``SimplificationParams(keep_open_rings=True)`` (narrow
  handles kept; off elsewhere, since touching parts close such rings too).

Peer: pc-skeletor (bench_skeleton.run_peer, cached) on the same clouds: ends, cycles, tips.
Prints one JSON object per line; ``--quick`` runs one pose per TOSCA class and four point sets.

    .venv/bin/python bench/bench_real_shapes.py [--n 20000] [--quick] [--no-peer]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_skeleton import emit, run_peer, topology  # noqa: E402
from skeleton.extract import run_extraction  # noqa: E402
from skeleton.matching import match_skeletons  # noqa: E402
from skeleton.simplification import SimplificationParams  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
TOSCA = {"cat": ["cat0", "cat1", "cat2", "cat9"], "dog": ["dog0", "dog2", "dog7", "dog10"],
         "david": ["david0", "david6", "david11", "david12"],
         "victoria": ["victoria0", "victoria1", "victoria21", "victoria25"]}
#: Cao et al.'s point sets with the topology their shape fixes: (ends or None, cycles or None).
#: horse_v1987 is a horse without a tail (its rump is closed; seen on the cloud), so 5 ends.
CLOUDCONTR = {"horse_v1987": (5, 0), "noise/horse1": (6, 0), "noise/horse1_0.5": (6, 0),
              "noise/horse1_1": (6, 0), "camel3n": (6, 0), "camel5n": (6, 0),
              "noise/Dinopet_0.5": (6, 0), "runman1s1": (5, 0), "fertility_4n": (None, 4),
              "fertility_2n": (None, 4), "noise/distribution/fertility_nonuniform_8862": (None, 4),
              "9HandleTorus": (None, 9), "woman": (None, None), "eagle_v9928": (None, None),
              "simplejoint_v4770": (None, None)}
TIP_REACH = 0.06


def read_vertices(name: str) -> np.ndarray:
    import open3d as o3d
    return np.asarray(o3d.io.read_triangle_mesh(str(DATA / "tosca" / f"{name}.ply")).vertices)


def read_points(name: str) -> np.ndarray:
    import open3d as o3d
    return np.asarray(o3d.io.read_point_cloud(str(DATA / "cloudcontr" / f"{name}.ply")).points)


def landmarks(cls: str, V: np.ndarray) -> dict[str, int]:
    """Vertex ids of the limb tips in pose 0 of a TOSCA class (z up, feet at z ≈ 0).

    Humans stand in a T pose facing −y: head the highest vertex, hands the extremes in x,
    feet the most forward (−y) vertex of each half (x < 0, x > 0) below 10 % of the height.
    Animals stand along y, head at −y: head the extreme −y vertex, tail the extreme +y one,
    feet the lowest vertex of each quadrant (x sign, y against the centroid)."""
    h = np.ptp(V[:, 2])
    low = V[:, 2] < V[:, 2].min() + 0.1 * h
    ids = np.arange(len(V))
    if cls in ("david", "victoria"):
        out = {"head": int(V[:, 2].argmax()), "hand_l": int(V[:, 0].argmax()), "hand_r": int(V[:, 0].argmin())}
        for side, mask in (("foot_l", V[:, 0] > 0), ("foot_r", V[:, 0] < 0)):
            sel = ids[low & mask]
            out[side] = int(sel[V[sel, 1].argmin()])
        return out
    out = {"head": int(V[:, 1].argmin()), "tail": int(V[:, 1].argmax())}
    cy = V[:, 1].mean()
    for name, mask in (("foot_fl", (V[:, 0] > 0) & (V[:, 1] < cy)), ("foot_fr", (V[:, 0] < 0) & (V[:, 1] < cy)),
                       ("foot_hl", (V[:, 0] > 0) & (V[:, 1] > cy)), ("foot_hr", (V[:, 0] < 0) & (V[:, 1] > cy))):
        sel = ids[low & mask]
        out[name] = int(sel[V[sel, 2].argmin()])
    return out


def _claim(xyz: np.ndarray, ids: np.ndarray, tips: dict[str, np.ndarray], height: float) -> dict[str, int]:
    """Tip name → the id (of `ids`, at positions `xyz`) nearest it, for tips with one within
    TIP_REACH × height (an id claimed by two tips goes to the nearer)."""
    best: dict[int, tuple[float, str]] = {}
    if len(ids):
        for name, at in tips.items():
            d = np.linalg.norm(xyz - at, axis=1)
            k = int(d.argmin())
            if d[k] <= TIP_REACH * height and (ids[k] not in best or d[k] < best[ids[k]][0]):
                best[int(ids[k])] = (float(d[k]), name)
    return {name: i for i, (_, name) in best.items()}


def tip_ends(nodes: np.ndarray, edges: np.ndarray, tips: dict[str, np.ndarray], height: float
             ) -> dict[str, int]:
    """Tip name → the skeleton end node nearest it (`_claim`)."""
    ends = np.flatnonzero(np.bincount(np.asarray(edges).ravel(), minlength=len(nodes)) == 1)
    return _claim(nodes[ends], ends, tips, height)


def tip_leaves(graph, tips: dict[str, np.ndarray], height: float) -> dict[str, int]:
    """Tip name → index of the leaf key node of a matched graph (`skeleton.branches.CollapsedGraph`)
    nearest it (`_claim`)."""
    leaves = np.flatnonzero(graph.valence == 1)
    return _claim(graph.xyz[leaves], leaves, tips, height)


def contact_bridges(pts: np.ndarray, pts0: np.ndarray) -> tuple[float, float]:
    """Edges of D that join parts touching in this pose (module docstring).

    Parameters
    ----------
    pts : (n, 3) the cloud in this pose ; pts0 : (n, 3) the same points in pose 0

    Returns
    -------
    (share of D's edges that are bridges, share of the bridges within the sampling)
    """
    from skeleton.neighbourhood import default_k, local_delaunay_one_rings
    e = local_delaunay_one_rings(pts, default_k(len(pts))).edges
    length = np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1)
    length0 = np.linalg.norm(pts0[e[:, 0]] - pts0[e[:, 1]], axis=1)
    bridge = length0 > 3 * length
    if not bridge.any():
        return 0.0, 0.0
    deg = np.bincount(e.ravel(), minlength=len(pts))
    mean_at = np.bincount(e.ravel(), np.repeat(length, 2), minlength=len(pts)) / np.maximum(deg, 1)
    rel = length / np.minimum(mean_at[e[:, 0]], mean_at[e[:, 1]])
    return float(bridge.mean()), float((rel[bridge] <= np.quantile(rel[~bridge], 0.95)).mean())


def tosca(args: argparse.Namespace) -> None:
    reached_all, mapped_all, peer_reached = [], [], []
    for cls, poses in TOSCA.items():
        V0 = read_vertices(poses[0])
        ids = np.sort(np.random.default_rng(1).choice(len(V0), min(args.n, len(V0)), replace=False))
        tip_ids = landmarks(cls, V0)
        height = float(np.ptp(V0[:, 2]))
        skeletons = {}
        for pose in poses[:1] if args.quick else poses:
            V = read_vertices(pose)
            pts = V[ids]
            tips = {k: V[v] for k, v in tip_ids.items()}
            t = time.perf_counter()
            sk = run_extraction(pts).skeleton
            seconds = time.perf_counter() - t
            skeletons[pose] = (sk, tips)
            topo = topology(sk.nodes, sk.edges)
            reached = tip_ends(sk.nodes, sk.edges, tips, height)
            peer = run_peer(pts, height) if args.peer else None
            ptopo = topology(*peer[:2]) if peer else None
            preached = tip_ends(peer[0], peer[1], tips, height) if peer else None
            for key in ("ends", "branch_nodes", "cycles", "components"):
                emit(f"real/tosca/{pose}/{key}", topo[key], "count", ptopo[key] if ptopo else None)
            emit(f"real/tosca/{pose}/tips_reached", len(reached) / len(tips), "fraction",
                 len(preached) / len(tips) if peer else None)
            emit(f"real/tosca/{pose}/seconds", seconds, "s", peer[2] if peer else None)
            if pose != poses[0]:
                share, within = contact_bridges(pts, V0[ids])
                emit(f"real/tosca/{pose}/contact_bridges", share, "fraction of D's edges")
                emit(f"real/tosca/{pose}/bridges_within_sampling", within, "fraction of the bridges")
            reached_all.append(len(reached) / len(tips))
            if peer:
                peer_reached.append(len(preached) / len(tips))
        if args.quick:
            continue
        sk0, tips0 = skeletons[poses[0]]
        for pose in poses[1:]:
            sk, tips = skeletons[pose]
            m = match_skeletons(sk0.nodes, sk0.edges, sk.nodes, sk.edges)
            # The ends the match saw (fingers are detail it leaves out: a hand's end is then
            # its junction), each claimed by the nearest tip.
            end0, end1 = tip_leaves(m.a, tips0, height), tip_leaves(m.b, tips, height)
            both = [t for t in end0 if t in end1]
            ok = sum(m.best.assignment[end0[t]] == end1[t] for t in both)
            frac = ok / len(both) if both else 0.0
            emit(f"real/tosca/{poses[0]}->{pose}/tips_mapped", frac, f"fraction of {len(both)} tips")
            mapped_all.append(frac)
    emit("real/tosca/all/tips_reached_mean", float(np.mean(reached_all)), "mean over meshes",
         float(np.mean(peer_reached)) if len(peer_reached) == len(reached_all) else None)
    if mapped_all:
        emit("real/tosca/all/tips_mapped_mean", float(np.mean(mapped_all)), "mean over pose pairs")


def cloudcontr(args: argparse.Namespace) -> None:
    names = ["noise/horse1", "camel3n", "runman1s1", "fertility_4n"] if args.quick else list(CLOUDCONTR)
    met, targets, peer_met = 0, 0, 0
    for name in names:
        pts = read_points(name)
        size = float(np.ptp(pts, axis=0).max())
        t = time.perf_counter()
        want_ends, want_cycles = CLOUDCONTR[name]
        handles = SimplificationParams(keep_open_rings=bool(want_cycles))
        sk = run_extraction(pts, components="largest", simplification=handles).skeleton
        seconds = time.perf_counter() - t
        topo = topology(sk.nodes, sk.edges)
        peer = run_peer(pts, size) if args.peer else None
        ptopo = topology(*peer[:2]) if peer else None
        for key in ("ends", "branch_nodes", "cycles", "components"):
            emit(f"real/cloudcontr/{name}/{key}", topo[key], "count", ptopo[key] if ptopo else None)
        emit(f"real/cloudcontr/{name}/seconds", seconds, "s", peer[2] if peer else None)
        if want_ends is None and want_cycles is None:
            continue
        ok = (want_ends is None or topo["ends"] == want_ends) and \
            (want_cycles is None or topo["cycles"] == want_cycles) and topo["components"] == 1
        pok = ptopo is not None and (want_ends is None or ptopo["ends"] == want_ends) and \
            (want_cycles is None or ptopo["cycles"] == want_cycles) and ptopo["components"] == 1
        emit(f"real/cloudcontr/{name}/topology_ok", int(ok), "bool", int(pok) if peer else None)
        met, targets, peer_met = met + ok, targets + 1, peer_met + pok
    emit("real/cloudcontr/all/topology_ok", met, f"of {targets} shapes with a known topology",
         peer_met if args.peer else None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="TOSCA: vertices per cloud")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-peer", dest="peer", action="store_false")
    ap.add_argument("--only", choices=["tosca", "cloudcontr"])
    args = ap.parse_args()
    if args.only != "cloudcontr":
        tosca(args)
    if args.only != "tosca":
        cloudcontr(args)


if __name__ == "__main__":
    main()
