"""bench/compare_skeleton.py: two runs of the skeleton bench compared case by case, on JSON
lines written as bench_skeleton.py's `emit` writes them."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"
TARGETS = ("topology", "structure", "junctions_within_2pct")


def _run_file(path: Path, cases: dict[str, dict]) -> Path:
    """A bench output with one block of lines per case: counts, figures, meets/<target>."""
    lines = []
    for case, c in cases.items():
        for key in ("ends", "branch_nodes", "cycles", "node_err_p95_pct", "junction_err_pct", "end_err_pct"):
            lines.append({"figure": f"skeleton/{case}/{key}", "value": c[key], "unit": "x"})
        for t in TARGETS:
            lines.append({"figure": f"skeleton/{case}/meets/{t}", "value": int(t in c["meets"]), "unit": "bool"})
        if "note" in c:
            lines.append({"figure": f"skeleton/{case}/structure_diff", "value": 1, "unit": "chains",
                          "note": c["note"]})
    lines.append({"figure": "skeleton/all/cases_meeting/topology", "value": 1, "unit": "of 2 cases"})
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\nnot a JSON line: a log line\n")
    return path


def _case(ends, branches, junction, meets, note=None):
    c = {"ends": ends, "branch_nodes": branches, "cycles": 0, "node_err_p95_pct": 0.8,
         "junction_err_pct": junction, "end_err_pct": 1.0, "meets": meets}
    if note:
        c["note"] = note
    return c


def _compare(*args: str) -> str:
    proc = subprocess.run([sys.executable, str(BENCH / "compare_skeleton.py"), *args],
                          capture_output=True, text=True, check=True)
    return proc.stdout


def test_totals_and_changed_cases(tmp_path):
    same = _case(5, 2, 1.2, TARGETS)
    a = _run_file(tmp_path / "a.jsonl", {"humanoid/rest/clean": same,
                                          "humanoid/wave/missing10%": _case(5, 2, 2.5, TARGETS[:2])})
    b = _run_file(tmp_path / "b.jsonl", {"humanoid/rest/clean": same,
                                          "humanoid/wave/missing10%": _case(6, 2, 1.5, TARGETS[2:],
                                                                            note="extra chain a-b")})
    out = _compare(str(a), str(b))
    assert "2 cases in both" in out
    assert "topology                                          2 ->     1  (-1)" in out
    assert "junctions_within_2pct                             1 ->     2  (+1)" in out
    changed = out.split("changed cases")[1]
    assert "humanoid/rest/clean" not in changed            # nothing of it moved
    assert "humanoid/wave/missing10%: +junctions_within_2pct -topology -structure" in changed
    assert "A (5, 2, 0) p95=0.80 junction=2.50 end=1.00" in changed
    assert "B (6, 2, 0) p95=0.80 junction=1.50 end=1.00  [extra chain a-b]" in changed


def test_runs_split_over_files_and_failing(tmp_path):
    one = _run_file(tmp_path / "one.jsonl", {"quadruped/rest/clean": _case(6, 2, 4.3, TARGETS[:2])})
    two = _run_file(tmp_path / "two.jsonl", {"humanoid/rest/clean": _case(5, 2, 1.2, TARGETS)})
    run = f"{one},{two}"
    out = _compare(run, run, "--failing", "junctions_within_2pct")
    assert "2 cases in both" in out
    failing = out.split("missing junctions_within_2pct:")[1].strip().splitlines()
    assert failing == ["quadruped/rest/clean: (6, 2, 0) p95=0.80 junction=4.30 end=1.00  "
                       "misses junctions_within_2pct"]


def test_unknown_target_is_named(tmp_path):
    run = str(_run_file(tmp_path / "a.jsonl", {"humanoid/rest/clean": _case(5, 2, 1.2, TARGETS)}))
    proc = subprocess.run([sys.executable, str(BENCH / "compare_skeleton.py"), run, run, "--failing", "topo"],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert "unknown target topo; known: topology, structure, junctions_within_2pct" in proc.stderr
