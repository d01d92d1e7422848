"""Animation and skin-weight transfer figures (issue 7), one JSON line each.

- a real CMU BVH onto a skeleton extracted from a scanned-like cloud: time per clip;
- two humanoids of different proportions posed alike: bone rotation and end-effector error;
- skin weights by skeleton texture mapping against nearest-bone weights (the peer).

Run: .venv/bin/python bench/bench_transfer.py
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sim.figures import make_figure, sample_cloud
from skeleton.animation import Animation
from skeleton.bvh import read_bvh
from skeleton.extract import extract_skeleton
from skeleton.skinning import bone_weights
from skeleton.stm import transfer_skin_weights
from skeleton.transfer import transfer_animation

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
OTHER = {"arm_length": 1.15, "leg_length": 0.9, "girth": 1.1}
POSES = ["rest", "walk", "wave", "crouch", "tpose"]


def emit(**kw) -> None:
    print(json.dumps(kw), flush=True)


def real_bvh() -> None:
    fig = make_figure("humanoid", "rest")
    pts, _ = sample_cloud(fig, 20000, noise_mm=0.9, seed=0)
    skel = extract_skeleton(pts)
    for name in ("131_01.bvh", "131_03.bvh"):
        anim = Animation.from_bvh(read_bvh(DATA / "bvh" / name))
        t0 = time.perf_counter()
        res = transfer_animation(anim, skel.nodes, skel.edges)
        t = time.perf_counter() - t0
        emit(figure=f"transfer_time_{name}", value=round(t, 3), unit="s", frames=anim.n_frames,
             target_nodes=len(skel.nodes), driven_bones=int((res.source_joint >= 0).sum()),
             target="under 2 s")


def proportions() -> None:
    a = [make_figure("humanoid", p, resolution_mm=4) for p in POSES]
    b = [make_figure("humanoid", p, proportions=OTHER, resolution_mm=4) for p in POSES]
    quats = np.stack([Rotation.from_matrix(f.global_rotations).as_quat() for f in a])
    anim = Animation(a[0].joint_names, a[0].parents, a[0].rest_joints, quats,
                     np.stack([f.joints[f.root] for f in a]), np.arange(len(a)) * 0.5)
    res = transfer_animation(anim, b[0].rest_joints, np.array(b[0].bones))
    J, H = len(b[0].joint_names), b[0].height_mm
    ends = [i for i, n in enumerate(b[0].joint_names) if n.endswith("_end")]
    rot, eff = [], []
    for f, truth in enumerate(b):
        for v in range(J):
            u = b[0].parents[v]
            if u >= 0 and res.parents[v] == u:
                rot.append(np.degrees(Rotation.from_matrix(res.rotations[f, v].T @ truth.global_rotations[u]).magnitude()))
        eff += list(np.linalg.norm(res.positions[f, ends] - truth.joints[ends], axis=1) / H)
    emit(figure="bone_rotation_error_mean", value=round(float(np.mean(rot)), 3), unit="deg", target="under 3")
    emit(figure="end_effector_error_max", value=round(100 * float(np.max(eff)), 2), unit="% of height", target="under 3")
    emit(figure="end_effector_error_mean", value=round(100 * float(np.mean(eff)), 2), unit="% of height")


def weights() -> None:
    a = make_figure("humanoid", "rest", resolution_mm=2)
    b = make_figure("humanoid", "rest", proportions=OTHER, resolution_mm=2)
    J, V = len(a.joint_names), len(b.vertices)
    rest = Animation(a.joint_names, a.parents, a.rest_joints, np.tile([0, 0, 0, 1.0], (1, J, 1)),
                     a.rest_joints[[a.root]], np.zeros(1))
    t0 = time.perf_counter()
    wt = transfer_skin_weights(a.vertices, a.faces, a.weights.astype(float), rest, b.vertices, b.faces,
                               b.rest_joints, np.array(b.bones), target_root=b.root)
    t = time.perf_counter() - t0
    res = wt.transfer

    def as_joints(bones4, w4):
        def carrier(v):
            u = res.parents[v]
            while u >= J:
                u = res.parents[u]
            return u
        car = np.array([carrier(v) if res.parents[v] >= 0 else 0 for v in range(len(res.parents))])
        dense = np.zeros((V, J))
        for c in range(bones4.shape[1]):
            np.add.at(dense, (np.arange(V), car[bones4[:, c]]), w4[:, c])
        return dense

    err = 0.5 * np.abs(as_joints(wt.bones, wt.weights) - b.weights).sum(1).mean()
    bones = np.flatnonzero(res.parents >= 0)
    idx, w = bone_weights(b.vertices, res.rest[res.parents[bones]], res.rest[bones])
    naive = 0.5 * np.abs(as_joints(bones[idx], w) - b.weights).sum(1).mean()
    emit(figure="skin_weight_error_mean", value=round(float(err), 4), unit="half L1 per vertex",
         peer="nearest-bone weights", peer_value=round(float(naive), 4), ratio=round(float(naive / err), 2),
         reliable_fraction=round(float(wt.reliable.mean()), 4), seconds=round(t, 2), vertices=V, target="under 0.1")


if __name__ == "__main__":
    real_bvh()
    proportions()
    weights()
