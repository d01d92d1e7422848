"""Benchmark of the rendered-pattern simulator at full resolution (1920×1080 camera).

Prints one JSON object per line:
- ``cast_view_s``: one viewpoint's geometry cast over a ~200k-triangle mesh (target < 1 s on
  2 cores), against the target;
- ``render_frame_ms``: each further pattern frame (target < 40 ms), against the target and
  against the naive peer that re-casts the geometry for every pattern;
- ``view_42_patterns_s``: a whole viewpoint of 42 patterns (a Gray + phase set), cast once,
  against the naive peer (42 casts; extrapolated from `--naive-frames` measured frames).

Each figure also carries the 1-minute load average, since the wall-clock numbers depend on
it; `cpu_s` / `cpu_ms` are the process CPU time (all threads), steadier on a shared machine.

Run: ``.venv/bin/python bench/bench_render.py [--repeat 5] [--naive-frames 3]``.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from rig.head import HeadGeometry
from sim.render import RenderSettings, cast_view, render
from sim.scene import Scene


def bench_scene() -> tuple[Scene, str]:
    """A ~200k-triangle scene: the procedural humanoid when sim.figures is there, else a sphere."""
    try:
        from sim.figures import make_figure

        fig = make_figure("humanoid", "rest", resolution_mm=0.8)
        return Scene.from_arrays(fig.vertices, fig.faces, fig.albedo), f"humanoid:rest ({len(fig.faces)} triangles)"
    except ImportError:
        import open3d as o3d

        m = o3d.geometry.TriangleMesh.create_sphere(100.0, 224)
        m.translate([0.0, 0.0, 100.0])
        return Scene.from_open3d(m), f"sphere ({len(m.triangles)} triangles)"


def emit(figure: str, value: float, unit: str, peer: str, peer_value: float, **extra: object) -> None:
    print(json.dumps({"figure": figure, "value": round(value, 4), "unit": unit, "peer": peer,
                      "peer_value": round(peer_value, 4), "ratio": round(peer_value / value, 3),
                      "load1": round(os.getloadavg()[0], 2), **extra}), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed repetitions of each step")
    ap.add_argument("--naive-frames", type=int, default=3, help="frames timed for the re-casting peer")
    args = ap.parse_args()

    scene, what = bench_scene()
    head = HeadGeometry.default()
    t = time.perf_counter()
    scene.raycaster()
    bvh_s = time.perf_counter() - t
    settings = RenderSettings()
    rng = np.random.default_rng(0)
    w, h = head.projector.size
    patterns = [(np.arange(w) // (2 ** k) % 2 * 255).astype(np.uint8)[None, :].repeat(h, 0) for k in range(args.repeat + 1)]

    cast_view(scene, head, 0.0, 20.0)  # warm-up: thread pools, first-touch of the ray tables
    cast_wall, cast_cpu = [], []
    for i in range(args.repeat):
        t, c = time.perf_counter(), time.process_time()
        view = cast_view(scene, head, 10.0 * (i + 1), 20.0)
        cast_wall.append(time.perf_counter() - t)
        cast_cpu.append(time.process_time() - c)
    cast_s = float(np.median(cast_wall))
    emit("cast_view_s", cast_s, "s", "target", 1.0, scene=what, hit_fraction=round(float(view.hit.mean()), 3),
         cpu_s=round(float(np.median(cast_cpu)), 4), bvh_build_s=round(bvh_s, 3))

    render(view, patterns[0], settings, rng)
    frame_wall, frame_cpu = [], []
    for p in patterns[1:]:
        t, c = time.perf_counter(), time.process_time()
        render(view, p, settings, rng)
        frame_wall.append(time.perf_counter() - t)
        frame_cpu.append(time.process_time() - c)
    frame_ms = 1000 * float(np.median(frame_wall))
    emit("render_frame_ms", frame_ms, "ms", "target", 40.0, cpu_ms=round(1000 * float(np.median(frame_cpu)), 2))

    naive = []
    for k in range(args.naive_frames):
        t = time.perf_counter()
        render(cast_view(scene, head, 10.0, 20.0), patterns[k], settings, rng)
        naive.append(time.perf_counter() - t)
    naive_ms = 1000 * float(np.median(naive))
    emit("render_frame_ms", frame_ms, "ms", "naive_recast_per_pattern", naive_ms)

    n = 42
    ours = cast_s + n * frame_ms / 1000
    emit("view_42_patterns_s", ours, "s", "naive_recast_per_pattern", n * naive_ms / 1000)


if __name__ == "__main__":
    main()
