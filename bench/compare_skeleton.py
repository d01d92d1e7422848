"""Compare two runs of bench/bench_skeleton.py case by case.

Each run is one or more of the bench's JSON-lines outputs (comma separated, so a run split
over several processes reads as one). Prints, for the cases both runs have, how many meet
each target (``skeleton/<case>/meets/<target>``) in A and in B, then every case whose
targets, counts (ends, branch nodes, cycles) or figures (node p95, worst junction and end
error, % of the height) changed, with B's structure note. ``--failing`` lists instead the
cases of B that miss a target, with their counts, errors and notes.

Run: ``python3 bench/compare_skeleton.py A.jsonl[,A2.jsonl] B.jsonl[,B2.jsonl] [--failing topology]``
(A may be the same as B to read one run's totals).
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

#: Figures compared per case: short label, and the change that counts (% of the height).
FIGURES = {"node_err_p95_pct": ("p95", 0.005), "junction_err_pct": ("junction", 0.005),
           "end_err_pct": ("end", 0.005)}
COUNTS = ("ends", "branch_nodes", "cycles")


def read_run(paths: str) -> dict[str, dict]:
    """Case name -> {"meets": {target: bool}, figure: value, "note": text} of one run."""
    cases: dict[str, dict] = defaultdict(lambda: {"meets": {}})
    for path in paths.split(","):
        for number, line in enumerate(Path(path).read_text().splitlines(), 1):
            if not line.startswith("{"):
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise SystemExit(f"{path}:{number}: not a JSON line ({err})") from None
            name = row.get("figure", "")
            if not name.startswith("skeleton/") or name.startswith("skeleton/all/"):
                continue
            head, _, key = name[len("skeleton/"):].rpartition("/")
            if head.endswith("/meets"):
                cases[head[:-len("/meets")]]["meets"][key] = bool(row["value"])
            elif key == "structure_diff":
                cases[head]["note"] = row.get("note", "")
            elif key in FIGURES or key in COUNTS:
                cases[head][key] = row["value"]
    return {case: c for case, c in cases.items() if c["meets"]}


def counts(case: dict) -> str:
    return "(" + ", ".join(str(int(case.get(k, -1))) for k in COUNTS) + ")"


def describe(case: dict) -> str:
    figures = " ".join(f"{label}={case[k]:.2f}" for k, (label, _) in FIGURES.items() if k in case)
    return f"{counts(case)} {figures}" + (f"  [{case['note']}]" if case.get("note") else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="run A: JSON-lines files, comma separated")
    ap.add_argument("b", help="run B: JSON-lines files, comma separated")
    ap.add_argument("--failing", metavar="TARGET", help="list B's cases that miss TARGET ('any' for any)")
    args = ap.parse_args()
    a, b = read_run(args.a), read_run(args.b)
    both = sorted(set(a) & set(b))
    if not both:
        raise SystemExit("the two runs have no case in common")
    targets = list(b[both[0]]["meets"])
    if args.failing and args.failing != "any" and args.failing not in targets:
        raise SystemExit(f"unknown target {args.failing}; known: {', '.join(targets)}")
    print(f"{len(both)} cases in both" + (f"; only in A: {len(set(a) - set(b))}" if set(a) - set(b) else "")
          + (f"; only in B: {len(set(b) - set(a))}" if set(b) - set(a) else ""))
    for t in targets:
        na = sum(a[c]["meets"].get(t, False) for c in both)
        nb = sum(b[c]["meets"].get(t, False) for c in both)
        print(f"  {t:45s} {na:5d} -> {nb:5d}" + (f"  ({nb - na:+d})" if nb != na else ""))
    if args.failing:
        print(f"\ncases of B missing {args.failing}:")
        for c in both:
            missed = [t for t in targets if not b[c]["meets"].get(t, False)]
            if (args.failing == "any" and missed) or args.failing in missed:
                print(f"  {c}: {describe(b[c])}  misses {', '.join(missed)}")
        return
    print("\nchanged cases (A -> B):")
    for c in both:
        ca, cb = a[c], b[c]
        gained = [t for t in targets if cb["meets"].get(t) and not ca["meets"].get(t)]
        lost = [t for t in targets if ca["meets"].get(t) and not cb["meets"].get(t)]
        moved = any(abs(ca.get(k, 0) - cb.get(k, 0)) > tol for k, (_, tol) in FIGURES.items())
        if gained or lost or moved or counts(ca) != counts(cb):
            flags = "".join(f" +{t}" for t in gained) + "".join(f" -{t}" for t in lost)
            print(f"  {c}:{flags}\n      A {describe(ca)}\n      B {describe(cb)}")


if __name__ == "__main__":
    main()
