"""Matching speed: pruned search vs the paper's plain exhaustive backtracking.

Prints one JSON line per figure. Run: .venv/bin/python bench/bench_matching.py
"""
from __future__ import annotations

import json
import time

import numpy as np

from skeleton.matching import match_skeletons

def random_tree(n_branch: int, rng: np.random.Generator, step: float = 5.0):
    """A tree of `n_branch` valence-3 branch nodes with random branch lengths (mm), each
    branch resampled every `step` mm; returns nodes, edges and the ids of key nodes."""
    key = [np.zeros(3)]
    parent = [-1]
    # Grow: each new key node hangs off a random leaf or branch node with free valence.
    children = {0: 0}
    while sum(1 for c in children.values() if c >= 2) < n_branch:
        open_nodes = [k for k, c in children.items() if c < 2 or (k == 0 and c < 3)]
        p = int(rng.choice(open_nodes))
        d = rng.normal(size=3)
        key.append(key[p] + d / np.linalg.norm(d) * rng.uniform(20, 80))
        parent.append(p)
        children[p] += 1
        children[len(key) - 1] = 0
    nodes, edges = list(key), []
    for c, p in enumerate(parent):
        if p < 0:
            continue
        k = max(int(np.linalg.norm(key[c] - key[p]) // step), 1)
        prev = p
        for t in np.linspace(0, 1, k + 1)[1:-1]:
            nodes.append(key[p] * (1 - t) + key[c] * t)
            edges.append((prev, len(nodes) - 1))
            prev = len(nodes) - 1
        edges.append((prev, c))
    return np.array(nodes), np.array(edges)

def timed(fn, repeat: int = 3) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out

def humanoid_pair() -> None:
    """Two humanoid skeletons extracted from clouds of different poses."""
    from sim.figures import make_figure, sample_cloud
    from skeleton.extract import extract_skeleton
    skels = []
    for pose in ("rest", "walk"):
        pts, _ = sample_cloud(make_figure("humanoid", pose), 20000, noise_mm=0.9, seed=0)
        skels.append(extract_skeleton(pts))
    (a, b) = skels
    t, m = timed(lambda: match_skeletons(a.nodes, a.edges, b.nodes, b.edges))
    te, me = timed(lambda: match_skeletons(a.nodes, a.edges, b.nodes, b.edges, exhaustive=True), repeat=1)
    print(json.dumps({"figure": "match_time_humanoid_extracted", "value": round(t * 1e3, 2), "unit": "ms",
                      "target": "under 20", "nodes": [len(a.nodes), len(b.nodes)], "searched": m.searched,
                      "peer": "exhaustive backtracking (paper)", "peer_value": round(te * 1e3, 2),
                      "ratio": round(te / t, 1), "same_best": me.best.assignment == m.best.assignment}), flush=True)


if __name__ == "__main__":
    humanoid_pair()
    rng = np.random.default_rng(1)
    for n_branch in (2, 3, 5, 10, 20, 30):
        na, ea = random_tree(n_branch, rng)
        nb = na + rng.normal(0, 0.5, na.shape)
        t, m = timed(lambda: match_skeletons(na, ea, nb, ea))
        line = {"figure": f"match_time_{n_branch}_branch_nodes", "value": round(t * 1e3, 2),
                "unit": "ms", "searched": m.searched, "error": round(m.best.error, 3)}
        if n_branch <= 3:
            te, me = timed(lambda: match_skeletons(na, ea, nb, ea, exhaustive=True), repeat=1)
            line.update(peer="exhaustive backtracking (paper)", peer_value=round(te * 1e3, 2),
                        ratio=round(te / t, 1), peer_searched=me.searched,
                        same_best=me.best.assignment == m.best.assignment)
        print(json.dumps(line), flush=True)
