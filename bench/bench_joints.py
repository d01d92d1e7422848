"""Joint detection on extracted skeletons (issue 6) against the previous version (peer).

For each pose set and seed: every pose of the procedural humanoid is sampled into a cloud
(`sim.figures.sample_cloud`, 0.5 mm noise), its curve skeleton extracted
(`skeleton.extract.extract_skeleton`), the union skeleton built and joints detected, by
this tree's `skeleton.union` / `skeleton.joints` and by the peer: the same two modules as
they were at commit PEER (loaded from git, run on the same skeletons; they import this
tree's matching and branches modules, called with ``break_cycles=False`` as matching was
then).

All distances are taken in the union's reference pose, against that pose's true joints;
the tolerance is 3 % of the figure's rest-pose height (299 mm: 8.97 mm). The figure has 22
rig nodes: 17 articulations (pelvis, spine, chest, neck, head and, per side, shoulder,
elbow, wrist, hip, knee, ankle) and 5 ends (head, hands, feet). Figures, one JSON line each,
per pose set and seed:
- ``found``: fraction of the nine listed joints (neck, shoulders, elbows, hips, knees) with a
  detection within the tolerance (the issue asks ≥ 0.9, i.e. all nine);
- ``false``: detections farther than the tolerance from every one of the 17 articulations
  of the figure: not a true joint at all. This is the issue's "false joint" (at most one);
  a detection near an end counts as false;
- ``off_listed``: detections farther than the tolerance from every listed joint, which
  includes ``false`` and the detections of real articulations the issue does not list
  (wrists, ankles, spine, chest, head: they do turn in these poses), counted separately as
  ``unlisted = off_listed - false``;
- ``found_8``: ``found`` without the neck; ``mean_mm``: mean distance of the found joints;
and per pose set the mean over seeds and the number of seeds meeting the issue's figure
(found ≥ 0.9 and false ≤ 1). With ``--explain``, one line per detection names the nearest
of the 22 rig nodes and its distance, and one line per missed listed joint says why: no
shared union node within the tolerance (the skeleton does not pass there), the largest bend
change of the nodes within the tolerance under the threshold (not turned enough in these
poses), or turned enough but the detection placed too far.

The default pose set is nod, walk, wave, crouch: every listed joint turns by more than the
20 degree threshold in at least one pose but the left elbow (14 degrees in walk, so it can
only be placed by symmetry); nod is the only pose that turns the neck.

Other pose sets (``--poses``): nod,walk,wave,hand_on_hip, where the left hand rests on the
hip and its skeleton closes a loop through the arm (matched as a tree broken off the hip,
`skeleton.matching.match_skeletons`' break_cycles); the hips turn only in walk there, by 20
(left) and 17 (right) degrees, at the 20 degree threshold. walk,wave,crouch, the service
demo's poses: none turns the neck joint itself (wave and crouch turn the head joint, 11 mm
above it, and a detection there may land within the tolerance of the neck: at 20k points,
seeds 0-7, the neck is found in 7 of 8 scan sets).

Skeletons are cached in bench/out/joints-skeletons/ (or --cache DIR) keyed by pose, points,
seed and noise (delete the files, or name a new directory, after changing extraction).
Run: .venv/bin/python bench/bench_joints.py [--points 20000] [--seeds 0,1] [--explain] [--cache DIR]
     [--poses nod,walk,wave,crouch[;rest,tpose,walk,wave...]] [--reference walk]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PEER = "e2f5eb8"
TRUE_JOINTS = ["neck", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
               "l_hip", "r_hip", "l_knee", "r_knee"]
POSE_SETS = "nod,walk,wave,crouch"
CACHE = ROOT / "bench" / "out" / "joints-skeletons"


def skeleton_of(pose: str, points: int, seed: int, noise_mm: float,
                cache: Path = CACHE) -> tuple[np.ndarray, np.ndarray]:
    """Extracted skeleton (nodes, edges) of the humanoid in `pose`, cached on disk."""
    path = cache / f"{pose}-{points}-{seed}-{noise_mm}.npz"
    if not path.exists():
        from sim.figures import make_figure, sample_cloud
        from skeleton.extract import extract_skeleton
        pts, _ = sample_cloud(make_figure("humanoid", pose), points, noise_mm=noise_mm, seed=seed)
        s = extract_skeleton(pts)
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(path, nodes=s.nodes, edges=s.edges)
    with np.load(path) as z:
        return z["nodes"], z["edges"]


def peer_modules() -> tuple[types.ModuleType, types.ModuleType]:
    """skeleton.union and skeleton.joints as of commit PEER, under other module names (the
    peer's joints module imports its own union)."""
    mods = []
    tmp = Path(tempfile.mkdtemp(prefix="peer-joints-"))
    for name in ("union", "joints"):
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{PEER}:skeleton/{name}.py"],
                             check=True, capture_output=True, text=True).stdout
        src = src.replace("from skeleton.union import", "from peer_skeleton_union import")
        (tmp / f"peer_skeleton_{name}.py").write_text(src)
        spec = importlib.util.spec_from_file_location(f"peer_skeleton_{name}", tmp / f"peer_skeleton_{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[f"peer_skeleton_{name}"] = mod
        spec.loader.exec_module(mod)
        mods.append(mod)
    return mods[0], mods[1]


def score(union_mod, joints_mod, skels, figs, tol: float, reference: int | None = None,
          **options) -> dict:
    """Found fraction, false joints (see the module docstring), mean distance and the
    explanation lines of one detection (`reference`: the union's reference input, default
    the union's own choice; `options` go to `union_skeleton`)."""
    u = union_mod.union_skeleton(skels, **options, **({} if reference is None else {"reference": reference}))
    j = joints_mod.detect_joints(u)
    ref = figs[u.reference]
    names = ref.joint_names
    truth = np.array([ref.joints[names.index(n)] for n in TRUE_JOINTS])
    articulation = np.array([not n.endswith("_end") for n in names])
    found_xyz = j.xyz().reshape(-1, 3)
    d = np.linalg.norm(truth[:, None] - found_xyz[None], axis=2).reshape(len(truth), -1)
    nearest = d.min(axis=1) if found_xyz.size else np.full(len(truth), np.inf)
    hit = nearest < tol
    d_all = np.linalg.norm(ref.joints[:, None] - found_xyz[None], axis=2).reshape(len(names), -1)
    off_listed = int((d.min(axis=0) >= tol).sum()) if found_xyz.size else 0
    false = int((d_all[articulation].min(axis=0) >= tol).sum()) if found_xyz.size else 0
    explain = []
    for k in range(len(found_xyz)):
        i = int(np.argmin(d_all[:, k]))
        kind = ("listed" if names[i] in TRUE_JOINTS else "end: false" if not articulation[i]
                else "unlisted articulation")
        if d_all[i, k] >= tol:
            kind = "false" if not (d_all[articulation, k] < tol).any() else kind
        explain.append((f"detection {k} ({'symmetry' if j.by_symmetry[k] else f'{j.score_deg[k]:.0f} deg'}): "
                        f"nearest rig node {names[i]}", float(d_all[i, k]), kind))
    node_score = getattr(j, "node_score_deg", None)
    ref_pos = u.positions[u.reference]
    shared = u.shared()
    for n, x, dn in zip(TRUE_JOINTS, truth, nearest):
        if dn < tol:
            continue
        dist = np.linalg.norm(ref_pos - x, axis=1)
        near = shared & (dist < tol)
        if not near.any():
            why = f"no shared union node within tolerance (nearest {dist[shared].min():.1f} mm)"
        elif node_score is not None and node_score[near].max() <= getattr(j, "threshold_deg", 20.0):
            why = f"largest bend change within tolerance {node_score[near].max():.1f} deg, under the threshold"
        elif node_score is not None:
            why = f"bend change {node_score[near].max():.1f} deg within tolerance, detection placed too far"
        else:
            why = "nearest detection too far"
        explain.append((f"missed {n}: {why}; nearest detection", float(dn), "missed"))
    return {"found": float(hit.mean()), "found_8": float(hit[1:].mean()), "false": false,
            "off_listed": off_listed, "unlisted": off_listed - false,
            "mean_mm": float(nearest[hit].mean()) if hit.any() else float("nan"),
            "reference": int(u.reference), "explain": explain}


def line(figure: str, value: float, unit: str, peer_value: float) -> str:
    """One JSON figure; NaN (no joint found) and undefined ratios are null."""
    finite = lambda x: x is not None and bool(np.isfinite(x))
    ratio = value / peer_value if finite(value) and finite(peer_value) and peer_value != 0 else None
    return json.dumps({"figure": figure, "value": round(value, 4) if finite(value) else None, "unit": unit,
                       "peer": f"scanrig skeleton/union.py+joints.py @ {PEER}",
                       "peer_value": round(peer_value, 4) if finite(peer_value) else None,
                       "ratio": round(ratio, 3) if ratio is not None else None})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--noise-mm", type=float, default=0.5)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--poses", default=POSE_SETS, help="pose sets: comma-separated poses, sets separated by ';'")
    ap.add_argument("--explain", action="store_true", help="one line per detection and per missed joint")
    ap.add_argument("--cache", type=Path, default=CACHE, help="directory of the cached skeletons")
    ap.add_argument("--reference", help="pose to take as the union's reference (ours only; the peer's "
                    "union has no such option), default the union's own choice")
    args = ap.parse_args()
    from sim.figures import make_figure
    from skeleton import joints as our_joints
    from skeleton import union as our_union
    peer_union, peer_joints = peer_modules()
    tol = 0.03 * make_figure("humanoid", "rest").height_mm
    seeds = [int(s) for s in args.seeds.split(",")]
    pose_sets = [tuple(ps.split(",")) for ps in args.poses.split(";")]
    figs = {p: make_figure("humanoid", p) for ps in pose_sets for p in ps}
    for poses in pose_sets:
        ours_all, peer_all = [], []
        for seed in seeds:
            skels = [skeleton_of(p, args.points, seed, args.noise_mm, args.cache) for p in poses]
            fs = [figs[p] for p in poses]
            if args.reference is not None and args.reference not in poses:
                raise SystemExit(f"--reference {args.reference}: not one of the poses {','.join(poses)}")
            ref = None if args.reference is None else poses.index(args.reference)
            ours = score(our_union, our_joints, skels, fs, tol, ref)
            peer = score(peer_union, peer_joints, skels, fs, tol, break_cycles=False)
            ours_all.append(ours)
            peer_all.append(peer)
            tag = f"{'+'.join(poses)} seed={seed} n={args.points} ref={poses[ours['reference']]}"
            print(line(f"joints found within 3% of height [{tag}]", ours["found"], "fraction", peer["found"]))
            print(line(f"joints found within 3% of height, neck excluded [{tag}]", ours["found_8"], "fraction",
                       peer["found_8"]))
            print(line(f"false joints (near no articulation of the figure) [{tag}]", ours["false"], "count",
                       peer["false"]))
            print(line(f"detections near no listed joint (false + unlisted articulations) [{tag}]",
                       ours["off_listed"], "count", peer["off_listed"]))
            print(line(f"detections of unlisted articulations (wrist, ankle, spine, chest, head) [{tag}]",
                       ours["unlisted"], "count", peer["unlisted"]))
            print(line(f"mean distance of found joints [{tag}]", ours["mean_mm"], "mm", peer["mean_mm"]))
            if args.explain:
                for text, value, kind in ours["explain"]:
                    print(json.dumps({"figure": f"{text} [{tag}]", "value": round(value, 1), "unit": "mm",
                                      "note": kind}))
        tag = f"{'+'.join(poses)} seeds={args.seeds} n={args.points}"
        for key, unit in (("found", "fraction"), ("found_8", "fraction"), ("false", "count"),
                          ("off_listed", "count"), ("unlisted", "count")):
            print(line(f"mean {key} [{tag}]", float(np.mean([o[key] for o in ours_all])), unit,
                       float(np.mean([o[key] for o in peer_all]))))
        meets = lambda rs: float(sum(r["found"] >= 0.9 and r["false"] <= 1 for r in rs))
        print(line(f"seeds meeting found>=0.9 and false<=1 [{tag}]", meets(ours_all), "count", meets(peer_all)))


if __name__ == "__main__":
    main()
