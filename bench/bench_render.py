"""Benchmark of the rendered-pattern simulator at full resolution (1920×1080 camera).

Prints one JSON object per line:
- ``cast_view_s``: one viewpoint's geometry cast over a ~200k-triangle mesh (target < 1 s on
  2 cores), against the target; at elevation 20° (table radius 200 mm) and at a table-filling
  60° (radius 400 mm), the latter also against the previous version's table (a triangle fan
  from the centre);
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


class FanTableScene(Scene):
    """The previous version's table: one fan of rim-fine slivers around the centre."""

    def table_mesh(self, max_chord_error_mm: float = 1e-3):
        r = self.table_radius_mm
        n = max(16, int(np.ceil(np.pi / np.arccos(max(0.0, 1.0 - max_chord_error_mm / r)))))
        a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        verts = np.vstack([np.zeros((1, 3)), np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], axis=1)])
        i = np.arange(n)
        return verts, np.stack([np.zeros(n, int), 1 + i, 1 + (i + 1) % n], axis=1).astype(np.int32)


def time_casts(scene: Scene, head: HeadGeometry, elevation_deg: float, repeat: int):
    """Median wall and CPU seconds of `repeat` casts at turntable 10°, 20°, ...; last view."""
    cast_view(scene, head, 0.0, elevation_deg)  # warm-up: thread pools, first-touch of ray tables
    wall, cpu = [], []
    for i in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        view = cast_view(scene, head, 10.0 * (i + 1), elevation_deg)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu)), view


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

    wide = Scene.from_arrays(scene.vertices, scene.faces, scene.albedo, table_radius_mm=400.0)
    fan = FanTableScene(scene.vertices, scene.faces, scene.albedo, table_radius_mm=400.0)
    wide_s, wide_cpu, wide_view = time_casts(wide, head, 60.0, args.repeat)
    fan_s, fan_cpu, _ = time_casts(fan, head, 60.0, args.repeat)
    cast_s, cast_cpu, view = time_casts(scene, head, 20.0, args.repeat)
    emit("cast_view_s", cast_s, "s", "target", 1.0, scene=what, elevation_deg=20,
         hit_fraction=round(float(view.hit.mean()), 3), cpu_s=round(cast_cpu, 4), bvh_build_s=round(bvh_s, 3))
    emit("cast_view_s", wide_s, "s", "target", 1.0, scene=what, elevation_deg=60,
         hit_fraction=round(float(wide_view.hit.mean()), 3), cpu_s=round(wide_cpu, 4))
    emit("cast_view_s", wide_s, "s", "previous_fan_table", fan_s, scene=what, elevation_deg=60,
         cpu_s=round(wide_cpu, 4), peer_cpu_s=round(fan_cpu, 4))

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
