"""Point clouds sampled from a figure's surface, with scanner-like noise and holes."""
from __future__ import annotations

import numpy as np

from sim.figures.errors import FigureError
from sim.figures.figure import Figure
from sim.figures.surface import vertex_normals


def _surface_samples(
    fig: Figure, normals: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniform over the area (triangle by area, then uniform barycentric)."""
    v, f = fig.vertices, fig.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(f), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    wa, wb, wc = 1.0 - s, s * (1.0 - r2), s * r2  # Turk (1990), uniform in a triangle
    pts = wa[:, None] * a[tri] + wb[:, None] * b[tri] + wc[:, None] * c[tri]
    nrm = (
        wa[:, None] * normals[f[tri, 0]]
        + wb[:, None] * normals[f[tri, 1]]
        + wc[:, None] * normals[f[tri, 2]]
    )
    return pts, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def sample_cloud(
    fig: Figure,
    n: int,
    noise_mm: float = 0.0,
    missing_fraction: float = 0.0,
    seed: int = 0,
    hole_radius_mm: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` points uniformly (by area) from the figure's surface.

    Holes: balls of radius ``hole_radius_mm`` centred on random surface points remove the
    surface inside them, one after another, until ``missing_fraction`` of the area is gone
    (the last ball is shrunk so the fraction is met, measured on a dense reference sample);
    the ``n`` points are then uniform over the remaining surface. Noise: each point moves by
    an isotropic Gaussian with standard deviation ``noise_mm`` per axis; normals are not
    perturbed.

    Parameters
    ----------
    fig : Figure
    n : int
        Number of points returned (> 0).
    noise_mm : float
        Standard deviation of the Gaussian noise per axis, mm (>= 0).
    missing_fraction : float
        Fraction of the surface area removed, in [0, 0.9].
    seed : int
        Seed of the random generator; equal arguments give identical arrays. The noise-free
        points do not depend on ``noise_mm``.
    hole_radius_mm : float, optional
        Radius of the hole balls; default 5 % of the figure's height.

    Returns
    -------
    points : ndarray, shape (n, 3), float64, mm, world frame
    normals : ndarray, shape (n, 3), float64, unit outward surface normals
        (interpolated vertex normals).
    """
    if int(n) != n or n <= 0:
        raise FigureError(f"sample_cloud: n must be a positive integer, got {n!r}")
    if not np.isfinite(noise_mm) or noise_mm < 0:
        raise FigureError(f"sample_cloud: noise_mm must be >= 0, got {noise_mm!r}")
    if not 0.0 <= missing_fraction <= 0.9:
        raise FigureError(f"sample_cloud: missing_fraction must be in [0, 0.9], got {missing_fraction!r}")
    radius = 0.05 * fig.height_mm if hole_radius_mm is None else float(hole_radius_mm)
    if radius <= 0:
        raise FigureError(f"sample_cloud: hole_radius_mm must be > 0, got {hole_radius_mm!r}")
    n = int(n)
    rng = np.random.default_rng([seed, 0])
    normals = vertex_normals(fig.vertices, fig.faces)
    centres, radii = _holes(fig, normals, missing_fraction, radius, np.random.default_rng([seed, 1]))

    points = np.empty((0, 3))
    point_normals = np.empty((0, 3))
    while len(points) < n:
        batch = max(1024, int(1.2 * (n - len(points)) / (1.0 - missing_fraction)))
        p, q = _surface_samples(fig, normals, batch, rng)
        keep = _outside(p, centres, radii)
        points = np.concatenate([points, p[keep]])
        point_normals = np.concatenate([point_normals, q[keep]])
    points, point_normals = points[:n], point_normals[:n]
    if noise_mm > 0:
        points = points + np.random.default_rng([seed, 2]).normal(0.0, noise_mm, points.shape)
    return points, point_normals


def _outside(p: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    keep = np.ones(len(p), dtype=bool)
    for c, r in zip(centres, radii):  # one pass per hole, a few dozen at most
        keep &= np.sum((p - c) ** 2, axis=1) > r * r
    return keep


def _holes(
    fig: Figure, normals: np.ndarray, fraction: float, radius: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Hole balls (centres (H, 3), radii (H,)) removing ``fraction`` of the area."""
    if fraction == 0.0:
        return np.empty((0, 3)), np.empty(0)
    reference, _ = _surface_samples(fig, normals, 200_000, rng)
    gone = np.zeros(len(reference), dtype=bool)
    target = fraction * len(reference)
    centres, radii = [], []
    while gone.sum() < target:
        c = reference[rng.integers(len(reference))]
        d2 = np.sum((reference - c) ** 2, axis=1)
        fresh = ~gone & (d2 <= radius * radius)
        need = target - gone.sum()
        r = radius
        if fresh.sum() > need:
            # The smallest radius that removes just enough fresh reference points.
            r = float(np.sqrt(np.sort(d2[~gone])[int(np.ceil(need)) - 1]))
        gone |= d2 <= r * r
        centres.append(c)
        radii.append(r)
    return np.array(centres), np.array(radii)
