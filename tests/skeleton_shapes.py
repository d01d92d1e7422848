"""Closed-form shapes sampled for the skeleton tests: capsule unions and a torus; and how
far a skeleton's ends lie from a figure's end joints (`end_gap`); a figure's skeleton as
the bench samples it (`figure_skeleton`).

Each sampler returns points uniformly distributed by area on the surface, in mm, with the
shape's exact curve skeleton (segments, or the torus' core circle) to test against.
"""
from __future__ import annotations

import numpy as np


def _capsule_surface(a: np.ndarray, b: np.ndarray, r: float, n: int, rng: np.random.Generator) -> np.ndarray:
    axis = b - a
    length = np.linalg.norm(axis)
    u = axis / length
    t = np.cross(u, [1.0, 0.0, 0.0])
    if np.linalg.norm(t) < 1e-6:
        t = np.cross(u, [0.0, 1.0, 0.0])
    t /= np.linalg.norm(t)
    s = np.cross(u, t)
    side, caps = 2 * np.pi * r * length, 4 * np.pi * r * r
    nc = int(round(n * side / (side + caps)))
    th = rng.uniform(0, 2 * np.pi, nc)
    z = rng.uniform(0, length, nc)
    tube = a + z[:, None] * u + r * (np.cos(th)[:, None] * t + np.sin(th)[:, None] * s)
    v = rng.normal(size=(n - nc, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    sphere = np.where(((v @ u) >= 0)[:, None], b + r * v, a + r * v)
    return np.vstack([tube, sphere])


def segment_distance(p: np.ndarray, segments: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Distance of each point (n, 3) to the nearest of the segments, mm."""
    d = np.full(len(p), np.inf)
    for a, b in segments:
        a, b = np.asarray(a, float), np.asarray(b, float)
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1)
        d = np.minimum(d, np.linalg.norm(p - (a + t[:, None] * ab), axis=1))
    return d


def capsule_union(capsules: list[tuple[tuple, tuple, float]], n: int, seed: int = 0) -> np.ndarray:
    """n points on the boundary of a union of capsules (a, b, radius), mm."""
    rng = np.random.default_rng(seed)
    areas = [2 * np.pi * r * np.linalg.norm(np.subtract(b, a)) + 4 * np.pi * r * r for a, b, r in capsules]
    parts = []
    for i, (a, b, r) in enumerate(capsules):
        p = _capsule_surface(np.asarray(a, float), np.asarray(b, float), r, int(1.4 * n * areas[i] / sum(areas)), rng)
        inside = np.zeros(len(p), bool)
        for j, (a2, b2, r2) in enumerate(capsules):
            if j != i:
                inside |= segment_distance(p, [(a2, b2)]) < r2
        parts.append(p[~inside])
    pts = np.vstack(parts)
    rng.shuffle(pts)
    return pts[:n]


#: A Y of capsules, 640 mm tall: stem (0,0,0)–(0,0,400) r 40, two arms to (±200, 0, 600) r 30.
Y_SHAPE = [((0, 0, 0), (0, 0, 400), 40.0), ((0, 0, 400), (200, 0, 600), 30.0), ((0, 0, 400), (-200, 0, 600), 30.0)]


def torus(R: float, r: float, n: int, seed: int = 0) -> np.ndarray:
    """n points uniform by area on a torus about the z axis (core radius R, tube r), mm."""
    rng = np.random.default_rng(seed)
    # rejection on the area element (R + r cos v)
    u = rng.uniform(0, 2 * np.pi, 4 * n)
    v = rng.uniform(0, 2 * np.pi, 4 * n)
    keep = rng.uniform(0, R + r, 4 * n) < R + r * np.cos(v)
    u, v = u[keep][:n], v[keep][:n]
    return np.column_stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)])


def end_gap(skeleton, fig, name: str) -> float:
    """Distance of the `skeleton`'s end nearest to the joint `name` of the figure `fig`
    (`sim.figures`), % of the figure's height."""
    tip = fig.joints[fig.joint_names.index(name)]
    return float(100 * np.linalg.norm(skeleton.nodes[skeleton.ends()] - tip, axis=1).min() / fig.height_mm)


def figure_skeleton(body: str, pose: str, seed: int, noise: float = 0.0, missing: float = 0.0):
    """The skeleton `run_extraction` gives for a 20k-point cloud of a procedural figure
    (`sim.figures`), the bench's sampling: Gaussian noise `noise` × the height (mm), and
    a fraction `missing` of the surface taken in patches. Returns (skeleton, figure)."""
    from sim.figures import make_figure, sample_cloud
    from skeleton.extract import run_extraction
    fig = make_figure(body, pose)
    pts, _ = sample_cloud(fig, 20000, noise_mm=noise * fig.height_mm, missing_fraction=missing, seed=seed)
    return run_extraction(pts).skeleton, fig
