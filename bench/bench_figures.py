"""Benchmark of the procedural figures (sim.figures): meshing time, size and accuracy.

Prints one JSON object per line:
- ``mesh_build_s``: `make_figure` end to end (parts, box-limited field, marching cubes, weights)
  at several resolutions, against the naive peer that evaluates every part over the whole
  grid before the same marching cubes;
- ``triangles``: triangle count per resolution, against the renderer benchmark's 200k target;
- ``surface_rms_mm``: RMS of the implicit field at the mesh vertices (the distance of the mesh
  to the true surface), against the voxel size.

Run: ``.venv/bin/python bench/bench_figures.py [--body humanoid] [--pose walk]``.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from skimage import measure

from sim.figures import make_figure
from sim.figures.surface import parts_bounds, union_field


def emit(figure: str, value: float, unit: str, peer: str, peer_value: float, **extra: object) -> None:
    print(json.dumps({"figure": figure, "value": round(value, 4), "unit": unit, "peer": peer,
                      "peer_value": round(peer_value, 4), "ratio": round(peer_value / value, 3),
                      "load1": round(os.getloadavg()[0], 2), **extra}), flush=True)


def dense_mesh_s(parts, blend_mm: float, res: float) -> float:
    """Seconds to mesh the parts by evaluating all of them on every voxel (the naive peer)."""
    t = time.perf_counter()
    margin = 2.0 * blend_mm + 2.0 * res
    lo, hi = parts_bounds(parts)
    axes = [np.arange(lo[d] - margin, hi[d] + margin, res) for d in range(3)]
    field = np.empty([len(a) for a in axes], dtype=np.float32)
    for i, x in enumerate(axes[0]):  # one slab at a time keeps the temporaries small
        grid = np.stack(np.meshgrid([x], axes[1], axes[2], indexing="ij"), -1).reshape(-1, 3)
        field[i] = union_field(grid, parts, blend_mm).reshape(field.shape[1:])
    measure.marching_cubes(field, 0.0, spacing=(res,) * 3, method="lewiner")
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--body", default="humanoid")
    ap.add_argument("--pose", default="walk")
    ap.add_argument("--resolutions", default="1.5,1.0,0.78")
    args = ap.parse_args()
    for res in [float(r) for r in args.resolutions.split(",")]:
        t = time.perf_counter()
        fig = make_figure(args.body, args.pose, resolution_mm=res)
        build = time.perf_counter() - t
        extra = {"body": args.body, "pose": args.pose, "resolution_mm": res}
        emit("mesh_build_s", build, "s", "dense grid, all parts on every voxel",
             dense_mesh_s(fig.parts, fig.blend_mm, res), **extra)
        emit("triangles", float(len(fig.faces)), "triangles", "renderer benchmark target", 200000.0, **extra)
        rms = float(np.sqrt(np.mean(fig.field(fig.vertices) ** 2)))
        emit("surface_rms_mm", rms, "mm", "voxel size", res, **extra)


if __name__ == "__main__":
    main()
