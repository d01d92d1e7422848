"""Skeleton data model: topology counts and the scanrig.skeleton/v1 file form."""
from __future__ import annotations

import json

import numpy as np
import pytest

from skeleton.errors import FormatError
from skeleton.model import FORMAT, Skeleton


def _star_with_loop() -> Skeleton:
    # hub 0 with three arms (1, 2, 3) and a loop 0-4-5-0
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [-1, -1, 0]], float)
    edges = [[0, 1], [0, 2], [0, 3], [0, 4], [4, 5], [5, 0]]
    return Skeleton(nodes=nodes, edges=edges, root=0,
                    points=[[0], [1, 2], [3], [], [4], [5, 6]], radii=[1, 2, 3, 4, 5, 6])


def test_counts_ends_branches_cycles_components():
    s = _star_with_loop()
    assert s.degrees().tolist() == [5, 1, 1, 1, 2, 2]
    assert s.ends().tolist() == [1, 2, 3]
    assert s.branch_nodes().tolist() == [0]
    assert s.cycle_count() == 1
    assert s.component_count() == 1
    forest = Skeleton(nodes=np.zeros((4, 3)), edges=[[0, 1], [2, 3]])
    assert forest.component_count() == 2 and forest.cycle_count() == 0


def test_save_load_roundtrip(tmp_path):
    s = _star_with_loop()
    path = tmp_path / "s.json"
    s.save(path)
    doc = json.loads(path.read_text())
    assert doc["format"] == FORMAT and doc["units"] == "mm" and doc["root"] == 0
    assert doc["nodes"][1] == {"id": 1, "xyz": [1.0, 0.0, 0.0], "radius": 2.0, "points": [1, 2]}
    back = Skeleton.load(path)
    np.testing.assert_array_equal(back.nodes, s.nodes)
    np.testing.assert_array_equal(back.edges, s.edges)
    np.testing.assert_array_equal(back.radii, s.radii)
    assert [p.tolist() for p in back.points] == [p.tolist() for p in s.points]


def test_load_accepts_nodes_in_any_order_and_without_optional_fields():
    doc = {"format": FORMAT, "units": "mm", "root": 1,
           "nodes": [{"id": 1, "xyz": [1, 2, 3]}, {"id": 0, "xyz": [0, 0, 0]}], "edges": [[0, 1]]}
    s = Skeleton.from_json(doc)
    assert s.nodes[1].tolist() == [1, 2, 3] and s.root == 1
    assert np.isnan(s.radii).all() and all(len(p) == 0 for p in s.points)


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(format="scanrig.skeleton/v2"), "format"),
    (lambda d: d.update(units="m"), "units"),
    (lambda d: d["nodes"][0].update(id=7), "id 7"),
    (lambda d: d["nodes"][1].update(id=0), "appears twice"),
    (lambda d: d["nodes"][0].update(xyz=[0, 0]), "'xyz'"),
    (lambda d: d["nodes"][0].update(radius=-1), "'radius'"),
    (lambda d: d["nodes"][0].update(points=[1, -2]), "'points'"),
    (lambda d: d.update(edges=[[0, 6]]), "edge 0"),
    (lambda d: d.update(edges=[[1, 1]]), "itself"),
    (lambda d: d.update(edges=[[0, 1], [1, 0]]), "duplicate"),
    (lambda d: d.update(root=9), "root"),
])
def test_wrong_documents_raise_format_error_naming_the_field(mutate, message):
    doc = _star_with_loop().to_json()
    mutate(doc)
    with pytest.raises(FormatError, match=message):
        Skeleton.from_json(doc)


def test_load_rejects_non_json(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(FormatError, match="not valid JSON"):
        Skeleton.load(path)
