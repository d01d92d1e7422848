"""Curve skeletons of real shapes (../shared/data): what the extraction gets right on them.

Each case guards a rule measured on real data (bench/bench_real_shapes.py prints the
whole set): dog0 (TOSCA, 20k of its vertices, limb tips carried from bench_real_shapes
`landmarks`) needs `prune_short_branches`' length rule (8 ends without it) and
`merge_close_branch_nodes` (4 branch nodes without it); Cao et al.'s horse1 needs the
length rule (8 ends); their fertility statue (genus 4) needs `ring_is_open` in
`zip_spurious_cycles`, taken with ``keep_open_rings`` (3 cycles without it: one arm's ring,
whose radius is 1.8 of its nodes', was zipped); Cao's plate with nine holes needs the
collapse over one-ring faces with it (5 cycles with the ring rule alone, 2 with neither).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from bench_real_shapes import landmarks, read_points, read_vertices, tip_ends, topology  # noqa: E402
from skeleton.extract import run_extraction  # noqa: E402
from skeleton.simplification import SimplificationParams  # noqa: E402


def test_dog_standing_has_six_ends_no_cycle_and_reaches_every_tip():
    V = read_vertices("dog0")
    ids = np.sort(np.random.default_rng(1).choice(len(V), 20000, replace=False))
    sk = run_extraction(V[ids]).skeleton
    topo = topology(sk.nodes, sk.edges)
    assert (topo["ends"], topo["branch_nodes"], topo["cycles"], topo["components"]) == (6, 2, 0, 1)
    tips = {k: V[v] for k, v in landmarks("dog", V).items()}
    assert sorted(tip_ends(sk.nodes, sk.edges, tips, float(np.ptp(V[:, 2])))) == sorted(tips)


def test_horse_point_set_has_four_legs_a_head_and_a_tail():
    sk = run_extraction(read_points("noise/horse1")).skeleton
    topo = topology(sk.nodes, sk.edges)
    assert (topo["ends"], topo["cycles"], topo["components"]) == (6, 0, 1)


def test_fertility_statue_keeps_its_four_handles():
    sk = run_extraction(read_points("fertility_4n"), simplification=SimplificationParams(keep_open_rings=True)).skeleton
    topo = topology(sk.nodes, sk.edges)
    assert (topo["cycles"], topo["components"]) == (4, 1)


def test_plate_with_nine_holes_keeps_eight_of_its_rings():
    sk = run_extraction(read_points("9HandleTorus"), simplification=SimplificationParams(keep_open_rings=True)).skeleton
    topo = topology(sk.nodes, sk.edges)
    assert topo["cycles"] >= 8 and topo["components"] == 1
