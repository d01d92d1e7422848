"""Holes of a cloud filled with helper points before it is skeletonised (`skeleton.holes`)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sim.figures import make_figure, sample_cloud
from sim.figures.sampling import _holes
from sim.figures.surface import vertex_normals
from skeleton import holes
from skeleton.extract import run_extraction
from skeleton.holes import fill_points, oriented_normals

from skeleton_shapes import end_gap


def _hole_balls(fig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Centres (H, 3) mm and radii (H,) mm of the balls `sample_cloud` removes at 10 %
    missing and `seed` (the same generator, so the same balls)."""
    normals = vertex_normals(fig.vertices, fig.faces)
    return _holes(fig, normals, 0.1, 0.05 * fig.height_mm, np.random.default_rng([seed, 1]))


@pytest.mark.parametrize("noise", [0.0, 0.003])
def test_a_cloud_without_holes_gets_no_fill(noise, monkeypatch):
    # Past the probes' gate (PROBE_MIN = 0: the Poisson surface is made): clean, the widest
    # gaps between samples stay under the hole depth; with noise of 0.3 % of the height, the
    # Poisson surface runs inside the noise's band. Either way nothing is added, so the
    # skeleton is the one without the fill.
    monkeypatch.setattr(holes, "PROBE_MIN", 0)
    fig = make_figure("humanoid", "wave")
    pts, _ = sample_cloud(fig, 20000, noise_mm=noise * fig.height_mm, seed=40)
    assert len(fill_points(pts)) == 0


def test_probes_are_found_in_holes_and_not_off_a_noisy_surface():
    # Wave seed 40: clean no probe; with 0.3 % noise none either (its 270 empty probes all
    # leave the surface, along tangent planes tilted by the noise); with 10 % missing more
    # than PROBE_MIN: the Poisson surface is made for the holes cloud alone.
    fig = make_figure("humanoid", "wave")
    found = []
    for noise, missing in ((0.0, 0.0), (0.003, 0.0), (0.0, 0.1)):
        pts, _ = sample_cloud(fig, 20000, noise_mm=noise * fig.height_mm, missing_fraction=missing, seed=40)
        tree = cKDTree(pts)
        spacing = float(tree.query(pts, 2)[0][:, 1].mean())
        found.append(len(holes.hole_probes(pts, oriented_normals(pts, tree)[1], tree, spacing)))
    assert found[0] == 0 and found[1] < holes.PROBE_MIN <= found[2]


def test_the_fill_lies_in_the_holes():
    # Rest with 10 % missing, seed 40: two holes at the right shoulder cut the arm off the
    # body. Every fill point lies in a hole ball (an arm turned inside out by one sign of
    # the normals for the whole cloud put 1633 of them on a sheet beside it), the fill
    # covers the holes, and most of it lies on the true surface: within 1.5 spacings (1.0 mm),
    # under half a cell of the Poisson octree (2.3 mm).
    fig = make_figure("humanoid", "rest")
    pts, _ = sample_cloud(fig, 20000, missing_fraction=0.1, seed=40)
    fill = fill_points(pts)
    centres, radii = _hole_balls(fig, 40)
    spacing = float(cKDTree(pts).query(pts, 2)[0][:, 1].mean())
    inside = (np.linalg.norm(fill[:, None] - centres[None], axis=2) < radii + 2 * spacing).any(axis=1)
    assert inside.all()
    assert len(fill) > 500
    surface, _ = sample_cloud(fig, 200000, seed=0)
    assert np.median(cKDTree(surface).query(fill)[0]) < 1.5 * spacing


def test_normals_point_out_of_every_part_of_the_cloud():
    # Six spheres apart: each is a graph of its own and is turned outward on its own.
    rng = np.random.default_rng(3)
    centres = np.array([[i * 100.0, (i % 2) * 50.0, 0.0] for i in range(6)])
    radii = np.array([10.0, 20.0, 15.0, 30.0, 12.0, 25.0])
    parts = []
    for c, r in zip(centres, radii):
        v = rng.normal(size=(1500, 3))
        parts.append(c + r * v / np.linalg.norm(v, axis=1, keepdims=True))
    pts = np.vstack(parts)
    normals, frames = oriented_normals(pts, cKDTree(pts))
    owner = np.repeat(np.arange(6), 1500)
    outward = np.einsum("ij,ij->i", normals, pts - centres[owner]) / radii[owner]
    assert outward.min() > 0.9
    assert np.allclose(np.einsum("nij,nj->ni", frames, normals), 0.0, atol=1e-9)


def test_a_filled_hole_gives_the_raised_arm_back_and_nodes_list_input_points_only():
    # Wave with 10 % missing, seed 34: without the fill a hole cut the raised arm and the
    # skeleton had 4 ends, 3 branch nodes and a cycle (end 9.6 % of the height off); filled,
    # 5 ends, 2 branch nodes, every end within 2 %. The fill's points are in no node.
    fig = make_figure("humanoid", "wave")
    pts, _ = sample_cloud(fig, 20000, missing_fraction=0.1, seed=34)
    res = run_extraction(pts, fill_holes=True)
    s = res.skeleton
    assert res.filled > 0
    assert (len(s.ends()), len(s.branch_nodes()), s.cycle_count()) == (5, 2, 0)
    for name in ("head_end", "l_hand_end", "r_hand_end", "l_foot_end", "r_foot_end"):
        assert end_gap(s, fig, name) < 2.0, name
    ids = np.concatenate(s.points + [res.skipped_points])
    assert np.array_equal(np.sort(ids), np.arange(len(pts)))
    assert sum(res.component_sizes) == len(pts)


def _uneven_ellipsoid(n: int = 5000) -> np.ndarray:
    """(n, 3) mm: an ellipsoid (semi-axes 40, 40, 80 mm) sampled with a density that falls
    as exp(2 (z / 80 − 1)) from its top down: nearest-neighbour distances 0.18-2.71 of
    their mean (5th to 95th percentile), a closed surface without a hole."""
    rng = np.random.default_rng(5)
    v = rng.normal(size=(20 * n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v[rng.random(len(v)) < np.exp(2.0 * (v[:, 2] - 1.0))][:n]
    return v * np.array([40.0, 40.0, 80.0])


def test_sparse_regions_of_an_uneven_sample_are_no_holes(monkeypatch):
    # Past the probes' gate (PROBE_MIN = 0). In units of the mean spacing the Poisson
    # surface between the sparse points at the bottom lies "deep" in a hole (700 fill
    # points); in units of the local spacing around each vertex it is nowhere deep.
    monkeypatch.setattr(holes, "PROBE_MIN", 0)
    pts = _uneven_ellipsoid()
    assert len(fill_points(pts)) == 0
    monkeypatch.setattr(holes, "local_spacing", lambda at, tree, gaps: np.full(len(at), gaps.mean()))
    assert len(fill_points(pts)) > 300

