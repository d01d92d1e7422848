"""Local one-ring Delaunay triangulations and the point-cloud cotangent Laplacian."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from skeleton.errors import InputError
from skeleton.laplacian import cotangent_laplacian, one_ring_areas
from skeleton.neighbourhood import default_k, knn, local_delaunay_one_rings, tangent_frames

from skeleton_shapes import Y_SHAPE, capsule_union


def test_default_k_follows_the_paper():
    assert default_k(100) == 8 and default_k(500) == 10 and default_k(600) == 12 and default_k(10**6) == 12


def test_knn_excludes_the_point_itself_and_rejects_bad_k():
    pts = np.random.default_rng(0).normal(size=(50, 3))
    d, idx = knn(pts, 5)
    assert idx.shape == (50, 5) and not (idx == np.arange(50)[:, None]).any()
    assert (np.diff(d, axis=1) >= 0).all()
    with pytest.raises(InputError, match="k=50"):
        knn(pts, 50)


def test_one_rings_equal_scipy_delaunay_of_each_projected_neighbourhood():
    pts = capsule_union(Y_SHAPE, 1500, seed=3)
    k = 10
    rings = local_delaunay_one_rings(pts, k)
    _, nb = knn(pts, k)
    frames = tangent_frames(pts, nb)
    expected = set()
    for i in range(len(pts)):
        uv = np.vstack([[0.0, 0.0], (pts[nb[i]] - pts[i]) @ frames[i, :2].T])
        ids = np.r_[i, nb[i]]
        for s in Delaunay(uv).simplices:
            if 0 in s:
                expected.add((i, frozenset(ids[s])))
    got = {(int(t[0]), frozenset(t.tolist())) for t in rings.triangles}
    assert got == expected
    # D holds every edge of every ring triangle, once
    e = {tuple(sorted(p)) for t in rings.triangles.tolist() for p in ((t[0], t[1]), (t[1], t[2]), (t[0], t[2]))}
    assert e == set(map(tuple, rings.edges.tolist()))


def _hex_lattice(m: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(m), np.arange(m))
    x = i + 0.5 * (j % 2)
    y = j * np.sqrt(3) / 2
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(m * m)]) * 10.0   # 10 mm spacing


def test_cotangent_laplacian_of_equilateral_lattice_is_closed_form():
    pts = _hex_lattice(16)
    rings = local_delaunay_one_rings(pts, 8)
    L = cotangent_laplacian(pts, rings.triangles).toarray()
    centre = np.array([75.0, 8 * np.sqrt(3) / 2 * 10, 0.0])
    interior = np.nonzero(np.linalg.norm(pts - centre, axis=1) < 40)[0]
    w = 2 / np.sqrt(3)   # cot 60° + cot 60°
    for i in interior:
        row = L[i]
        nbrs = np.nonzero(row)[0]
        nbrs = nbrs[nbrs != i]
        assert len(nbrs) == 6
        np.testing.assert_allclose(np.linalg.norm(pts[nbrs] - pts[i], axis=1), 10.0)
        np.testing.assert_allclose(row[nbrs], w, rtol=1e-9)
        assert row[i] == pytest.approx(-6 * w)
    # linear precision: L annihilates the coordinates at interior points
    np.testing.assert_allclose((L @ pts)[interior], 0.0, atol=1e-9)
    areas = one_ring_areas(pts, rings.triangles)
    np.testing.assert_allclose(areas[interior], 6 * np.sqrt(3) / 4 * 100.0)
