"""Where could a branch node be put nearer the rig's joint? Estimators of the junction point
measured against the true branch joints of the skeleton bench's figures (issue #3, the
junction target), and how much the figure's surface says about where its joints are.

``--cases`` (default): for each bench case (`bench_skeleton.POSES` × `CONDITIONS` × seeds,
20k points) the skeleton is extracted once (``--cache DIR`` keeps it as .npz), then every
branch node is placed by each estimator below, and each true branch joint's error is the
distance to the nearest placed branch node, % of the figure's height (the bench's
``junction/<joint>``):

- ``final``: the node as `run_extraction` leaves it (today: `refine_junctions`, then
  `centre_junctions` / `ball_centre`);
- ``medial``: `skeleton.junctions.ball_centre` on the cloud from the node, its radius r as
  the window (the medial junction of the cloud);
- ``axes_<lo>-<hi>``: the least-squares meeting point of all its branches' lines (PCA of the
  skeleton's nodes from lo to hi along each branch, `skeleton.junctions._branch_axes`; ``d``
  is the node's depth, so ``d-d+3`` reads each branch beyond the junction's ball), held at
  the node by 10⁻³ of the lines' weight, made only where two lines cross at more than 30°;
- ``guarded_<lo>-<hi>``: the same, held at the node as `refine_junctions` is (0.05), and made
  only where it moves the node at most r and lies inside the shape (`_climb_to_ball`);
  ``conditioned_<lo>-<hi>_<c>`` only where, besides, the lines fix the point in every
  direction: the smallest eigenvalue of their summed projectors (I − d dᵀ) is at least c ×
  the number of lines (two lines alone: (1 − |cos θ|) / 2, so 0.3 needs θ ≥ 66°);
- ``ballless_<placement>``: that placement only at the branch nodes whose junction has no
  ball of its own (`ball_centre` finds no enclosed top: a hip beside the pelvis, but also
  a junction whose depth leaks out through a hole);
- ``near_lines_<q>``: the least-squares point of the lines that pass within q r of the node
  (the branches whose axes run through the junction's ball, a trunk's two halves), guarded
  as ``guarded``; ``nearest_line_<q>``: the node's foot on the nearest such line.

Per joint kind it prints the mean error, the cases within 2 % and how many nodes the
estimator moved; and, per estimator, the cases whose every true branch joint is within 2 %
(the bench's ``junctions_within_2pct``). Rows per joint go to ``--out`` (JSON lines).

``--surface``: for each figure pose and true branch joint, the round cones that start or end
at the joint are made to start at its medial junction instead (`skeleton_floors`), the
ellipsoids held, and the largest change of the body's field on the mesh's vertices is
printed (mm; the field is about the distance to the surface), with where the vertices that
moved over 0.25 mm are (by their nearest joint): the surface of a rig whose
bones meet at the medial junction, against the true one. Where that change is below the
scanner's noise, no estimator of the surface can tell the two joints apart.

Run: ``.venv/bin/python bench/junction_placement.py --seeds 1-30 [--cache /tmp/sk] [--out rows.jsonl]``,
``.venv/bin/python bench/junction_placement.py --surface``.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_skeleton import CONDITIONS, POSES  # noqa: E402
from sim.figures import make_figure, sample_cloud  # noqa: E402
from sim.figures.surface import RoundCone, union_field  # noqa: E402
from skeleton.extract import run_extraction  # noqa: E402
from skeleton.junctions import (_branch_axes, _climb_to_ball, _crossing, _depth, _off_axis,  # noqa: E402
                                ball_centre, lines_meet)
from skeleton.simplification import adjacency_sets  # noqa: E402
from skeleton_floors import dense_surface, medial_junctions, true_graph  # noqa: E402

#: A placement: (tree of the cloud, nodes (N, 3) mm, adjacency, radii (N,) mm, branch node)
#: → new position (3,) mm, or None to leave the node.
Placement = Callable[[cKDTree, np.ndarray, list, np.ndarray, int], "np.ndarray | None"]


def _span(lo: str, hi: str, tree: cKDTree, x: np.ndarray, r: float) -> tuple[float, float]:
    """The stretch (mm along each branch) a name like ``1-4`` or ``d-d+3`` stands for."""
    d = _depth(tree, x, 4)
    read = {"d": d, "d+2": d + 2 * r, "d+3": d + 3 * r}
    return tuple(read[s] if s in read else float(s) * r for s in (lo, hi))


def axes_meeting(lo: str, hi: str, guarded: bool, conditioned: float = 0.0) -> Placement:
    """``axes_<lo>-<hi>``, ``guarded_<lo>-<hi>`` or ``conditioned_<lo>-<hi>_<c>`` (module docstring)."""
    def place(tree, nodes, adj, radii, b):
        x, r = nodes[b], float(radii[b])
        axes = _branch_axes(nodes, adj, b, *_span(lo, hi, tree, x, r))
        if not any(_crossing(p[2], q[2]) for i, p in enumerate(axes) for q in axes[i + 1:]):
            return None
        if conditioned and np.linalg.eigvalsh(sum(np.eye(3) - np.outer(d, d) for _, _, d in axes))[0] \
                < conditioned * len(axes):
            return None
        p = lines_meet(axes, x, 0.05 if guarded else 1e-3)
        if guarded and (np.linalg.norm(p - x) > r or _climb_to_ball(tree, p, r) is None):
            return None
        return p
    return place


def near_lines(q: float, nearest_only: bool) -> Placement:
    """``near_lines_<q>`` or ``nearest_line_<q>`` (module docstring)."""
    def place(tree, nodes, adj, radii, b):
        x, r = nodes[b], float(radii[b])
        axes = sorted(_branch_axes(nodes, adj, b, r, 4.0 * r), key=lambda a: _off_axis(x, a[1], a[2]))
        near = [a for a in axes if _off_axis(x, a[1], a[2]) <= q * r]
        if nearest_only:
            return None if not near else near[0][1] + ((x - near[0][1]) @ near[0][2]) * near[0][2]
        if len(near) < 2:
            return None
        p = lines_meet(near, x, 0.05)
        return p if np.linalg.norm(p - x) <= r and _climb_to_ball(tree, p, r) is not None else None
    return place


def without_ball(place: Placement) -> Placement:
    """``ballless_<placement>``: `place` only at a branch node whose junction has no ball of
    its own (`ball_centre` finds no enclosed top round it: a hip beside the pelvis)."""
    def only(tree, nodes, adj, radii, b):
        return place(tree, nodes, adj, radii, b) if ball_centre(tree, nodes[b], float(radii[b])) is None else None
    return only


def medial(tree, nodes, adj, radii, b):
    """``medial`` (module docstring)."""
    return ball_centre(tree, nodes[b], float(radii[b]))


PLACEMENTS: dict[str, Placement | None] = {
    "final": None, "medial": medial,
    **{f"axes_{lo}-{hi}": axes_meeting(lo, hi, False) for lo, hi in (("1", "4"), ("2", "5"), ("d", "d+3"))},
    **{f"guarded_{lo}-{hi}": axes_meeting(lo, hi, True) for lo, hi in (("1", "4"), ("2", "5"), ("2", "6"),
                                                                       ("d", "d+3"))},
    "conditioned_2-6_0.3": axes_meeting("2", "6", True, 0.3),
    **{f"ballless_guarded_{lo}-{hi}": without_ball(axes_meeting(lo, hi, True)) for lo, hi in (("1", "4"), ("2", "5"),
                                                                                               ("2", "6"))},
    **{f"near_lines_{q}": near_lines(q, False) for q in (0.5, 1.0)},
    **{f"nearest_line_{q}": near_lines(q, True) for q in (0.25, 0.5)},
}


def skeleton_of(fig, body: str, pose: str, cname: str, noise: float, missing: float, seed: int,
                cache: Path | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The case's cloud (n, 3) mm and its skeleton's nodes (N, 3) mm, edges (E, 2), radii (N,) mm."""
    pts, _ = sample_cloud(fig, 20000, noise_mm=noise * fig.height_mm, missing_fraction=missing, seed=seed)
    f = None if cache is None else cache / f"{body}_{pose}_{cname}_{seed}.npz"
    if f is not None and f.exists():
        z = np.load(f)
        return pts, z["nodes"], z["edges"], z["radii"]
    sk = run_extraction(pts).skeleton
    if f is not None:
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(f, nodes=sk.nodes, edges=sk.edges, radii=sk.radii)
    return pts, sk.nodes, sk.edges, sk.radii


def cases(args: argparse.Namespace) -> None:
    """The ``--cases`` measurement (module docstring)."""
    figures = {bp: make_figure(*bp) for bp in POSES}
    errors: dict[tuple[str, str], list[float]] = defaultdict(list)
    moved: dict[tuple[str, str], int] = defaultdict(int)
    meeting: dict[str, int] = defaultdict(int)
    n_cases = 0
    rows = []
    for seed in args.seeds:
        for (body, pose), fig in figures.items():
            _, gdeg = true_graph(fig)
            true_branches = np.nonzero(gdeg > 2)[0]
            for cname, noise, missing in CONDITIONS:
                pts, nodes, edges, radii = skeleton_of(fig, body, pose, cname, noise, missing, seed, args.cache)
                tree = cKDTree(pts)
                adj = adjacency_sets(len(nodes), edges)
                branch = [v for v in range(len(nodes)) if len(adj[v]) > 2]
                n_cases += 1
                row = {"case": f"{body}/{pose}/{cname}/seed={seed}"}
                for name, place in PLACEMENTS.items():
                    placed = [None if place is None else place(tree, nodes, adj, radii, b) for b in branch]
                    at = np.array([nodes[b] if p is None else p for b, p in zip(branch, placed)]).reshape(-1, 3)
                    worst = 0.0
                    for j in true_branches:
                        joint = f"{body}/{pose}/{fig.joint_names[j]}"
                        dist = np.linalg.norm(at - fig.joints[j], axis=1)
                        err = float(100 * dist.min() / fig.height_mm) if len(at) else 100.0
                        errors[(joint, name)].append(err)
                        moved[(joint, name)] += int(len(at) > 0 and placed[int(np.argmin(dist))] is not None)
                        row[f"{fig.joint_names[j]}/{name}"] = round(err, 3)
                        worst = max(worst, err)
                    meeting[name] += worst <= 2.0
                rows.append(row)
        print(f"seed {seed} done", file=sys.stderr, flush=True)
    if args.out:
        Path(args.out).write_text("".join(json.dumps(r) + "\n" for r in rows))
    joints = sorted({j for j, _ in errors})
    print("per joint: mean error % height / cases within 2 % / nodes the estimator moved")
    print(f"{'joint':28s} " + " ".join(f"{n:>18s}" for n in PLACEMENTS))
    for j in joints:
        cells = [f"{np.mean(errors[(j, n)]):.2f}/{sum(e <= 2 for e in errors[(j, n)])}/{moved[(j, n)]}"
                 for n in PLACEMENTS]
        print(f"{j:28s} " + " ".join(f"{c:>18s}" for c in cells))
    print(f"cases with every true branch joint within 2 % (of {n_cases}): "
          + ", ".join(f"{n} {meeting[n]}" for n in PLACEMENTS))


def surface(_: argparse.Namespace) -> None:
    """The ``--surface`` measurement (module docstring)."""
    for body, pose in POSES:
        fig = make_figure(body, pose)
        base = union_field(fig.vertices, fig.parts, fig.blend_mm)
        medial_at = medial_junctions(fig, dense_surface(fig))
        for name, centre in medial_at.items():
            joint = fig.joints[fig.joint_names.index(name)]
            parts = [replace(p, a=centre if np.allclose(p.a, joint) else p.a,
                             b=centre if np.allclose(p.b, joint) else p.b) if isinstance(p, RoundCone) else p
                     for p in fig.parts]
            change = np.abs(union_field(fig.vertices, parts, fig.blend_mm) - base)
            where = np.linalg.norm(fig.vertices[change > 0.25][:, None] - fig.joints[None], axis=2).argmin(1)
            by_joint = {fig.joint_names[k]: int(c) for k, c in zip(*np.unique(where, return_counts=True))}
            print(f"{body}/{pose}/{name}: joint to medial junction {np.linalg.norm(centre - joint):.1f} mm "
                  f"({100 * np.linalg.norm(centre - joint) / fig.height_mm:.2f} %); surface change max "
                  f"{change.max():.2f} mm, over 0.25 mm at {int((change > 0.25).sum())} of {len(change)} vertices "
                  f"(by nearest joint: {by_joint}); "
                  f"0.3 % noise is {0.003 * fig.height_mm:.2f} mm", flush=True)


def _seeds(text: str) -> list[int]:
    """``1-30`` or ``1,2,3``."""
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--surface", action="store_true", help="the surface-change measurement")
    ap.add_argument("--seeds", type=_seeds, default=[1, 2, 3])
    ap.add_argument("--cache", type=Path, default=None, help="directory of the skeletons (.npz)")
    ap.add_argument("--out", default=None, help="JSON lines, one per case")
    args = ap.parse_args()
    (surface if args.surface else cases)(args)


if __name__ == "__main__":
    main()
