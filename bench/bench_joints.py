"""Joint detection on extracted skeletons (issue 6) against the previous version (peer).

For each pose set and seed: every pose of the procedural humanoid is sampled into a cloud
(`sim.figures.sample_cloud`, 0.5 mm noise), its curve skeleton extracted
(`skeleton.extract.extract_skeleton`), the union skeleton built and joints detected, by
this tree's `skeleton.union` / `skeleton.joints` and by the peer: the same two modules as
they were at commit PEER (loaded from git, run on the same skeletons).

Figures, one JSON line each, per pose set and seed:
- ``found``: fraction of the true joints (neck, shoulders, elbows, hips, knees) with a
  detection within 3 % of the figure's height (its rest-pose height, 299 mm) in the
  union's reference pose;
- ``false``: detections farther than that from every one of those nine joints;
- ``false_rig``: detections farther than that from every joint of the figure's rig (wrists,
  ankles, spine, chest and head are real articulations the issue does not list);
- ``found_8``: the same without the neck, which no pose of the humanoid turns (its head
  turns about the "head" joint 11 mm higher, by at most 17 degrees);
- ``mean_mm``: mean distance of the found joints;
and per pose set the mean over seeds and the number of seeds meeting the issue's figure
(found ≥ 0.9 and false ≤ 1).

Skeletons are cached in bench/out/joints-skeletons/ (delete it after changing extraction).
Run: .venv/bin/python bench/bench_joints.py [--points 20000] [--seeds 0,1,2,3,4]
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

PEER = "3a26e0a"
TRUE_JOINTS = ["neck", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
               "l_hip", "r_hip", "l_knee", "r_knee"]
POSE_SETS = [("tpose", "walk", "wave", "crouch"), ("rest", "tpose", "walk", "wave"),
             ("rest", "walk", "wave", "crouch"), ("rest", "tpose", "wave", "crouch")]
CACHE = ROOT / "bench" / "out" / "joints-skeletons"


def skeleton_of(pose: str, points: int, seed: int, noise_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Extracted skeleton (nodes, edges) of the humanoid in `pose`, cached on disk."""
    path = CACHE / f"{pose}-{points}-{seed}-{noise_mm}.npz"
    if not path.exists():
        from sim.figures import make_figure, sample_cloud
        from skeleton.extract import extract_skeleton
        pts, _ = sample_cloud(make_figure("humanoid", pose), points, noise_mm=noise_mm, seed=seed)
        s = extract_skeleton(pts)
        CACHE.mkdir(parents=True, exist_ok=True)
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


def score(union_mod, joints_mod, skels, figs, tol: float) -> dict:
    """Found fraction, false joints (listed and rig) and mean distance of one detection."""
    u = union_mod.union_skeleton(skels)
    j = joints_mod.detect_joints(u)
    ref = figs[u.reference]
    truth = np.array([ref.joints[ref.joint_names.index(n)] for n in TRUE_JOINTS])
    rig = np.array([x for x, n in zip(ref.joints, ref.joint_names) if not n.endswith("_end")])
    found_xyz = j.xyz()
    if len(found_xyz) == 0:
        return {"found": 0.0, "found_8": 0.0, "false": 0, "false_rig": 0, "mean_mm": float("nan"), "reference": u.reference}
    d = np.linalg.norm(truth[:, None] - found_xyz[None], axis=2)
    hit = d.min(axis=1) < tol
    d_rig = np.linalg.norm(rig[:, None] - found_xyz[None], axis=2)
    return {"found": float(hit.mean()), "found_8": float(hit[1:].mean()), "false": int((d.min(axis=0) >= tol).sum()),
            "false_rig": int((d_rig.min(axis=0) >= tol).sum()),
            "mean_mm": float(d.min(axis=1)[hit].mean()) if hit.any() else float("nan"),
            "reference": int(u.reference)}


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
    ap.add_argument("--seeds", default="0,1,2,3,4")
    args = ap.parse_args()
    from sim.figures import make_figure
    from skeleton import joints as our_joints
    from skeleton import union as our_union
    peer_union, peer_joints = peer_modules()
    tol = 0.03 * make_figure("humanoid", "rest").height_mm
    seeds = [int(s) for s in args.seeds.split(",")]
    figs = {p: make_figure("humanoid", p) for ps in POSE_SETS for p in ps}
    for poses in POSE_SETS:
        ours_all, peer_all = [], []
        for seed in seeds:
            skels = [skeleton_of(p, args.points, seed, args.noise_mm) for p in poses]
            fs = [figs[p] for p in poses]
            ours = score(our_union, our_joints, skels, fs, tol)
            peer = score(peer_union, peer_joints, skels, fs, tol)
            ours_all.append(ours)
            peer_all.append(peer)
            tag = f"{'+'.join(poses)} seed={seed} n={args.points} ref={poses[ours['reference']]}"
            print(line(f"joints found within 3% of height [{tag}]", ours["found"], "fraction", peer["found"]))
            print(line(f"joints found within 3% of height, neck excluded [{tag}]", ours["found_8"], "fraction",
                       peer["found_8"]))
            print(line(f"false joints (not near a listed joint) [{tag}]", ours["false"], "count", peer["false"]))
            print(line(f"false joints (not near any rig joint) [{tag}]", ours["false_rig"], "count", peer["false_rig"]))
            print(line(f"mean distance of found joints [{tag}]", ours["mean_mm"], "mm", peer["mean_mm"]))
        tag = f"{'+'.join(poses)} seeds={args.seeds} n={args.points}"
        for key, unit in (("found", "fraction"), ("found_8", "fraction"), ("false", "count"),
                          ("false_rig", "count")):
            print(line(f"mean {key} [{tag}]", float(np.mean([o[key] for o in ours_all])), unit,
                       float(np.mean([o[key] for o in peer_all]))))
        meets = lambda rs: float(sum(r["found"] >= 0.9 and r["false"] <= 1 for r in rs))
        print(line(f"seeds meeting found>=0.9 and false<=1 [{tag}]", meets(ours_all), "count", meets(peer_all)))


if __name__ == "__main__":
    main()
