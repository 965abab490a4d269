"""Synthetic-world rendering speed on one core: frames/s of the ray caster and of whole scenes on disk.

    .venv/bin/python benchmarks/render.py [--frames 6] [--sizes 540x720,240x320,180x240]

Prints a table and writes bench_out/render.json. Rendering is numpy, pinned to one thread here.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from marepo.datasets.synth import SynthConfig, generate_scene  # noqa: E402
from marepo.datasets.synth.raycast import Lighting, render  # noqa: E402
from marepo.datasets.synth.trajectory import scan_poses  # noqa: E402
from marepo.datasets.synth.world import build_world  # noqa: E402
from marepo.geometry import make_K  # noqa: E402


def render_fps(width: int, height: int, frames: int, scenes: int, supersample: int) -> tuple[float, float]:
    """Frames/s of ``render`` alone (no encoding) over ``scenes`` random scenes: ``(wall clock, CPU time)``.

    On a shared machine the CPU-time rate is the one to compare: it is what one uncontended core does.
    """
    total = 0.0
    cpu = 0.0
    defaults = SynthConfig()
    for seed in range(scenes):
        rng = np.random.default_rng(seed)
        world = build_world(rng, defaults.extent_m, defaults.objects)
        poses, _ = scan_poses(rng, world, frames + 1)
        light = Lighting.random(rng)
        K = make_K(1.1 * min(width, height), 1.1 * min(width, height), width / 2, height / 2)
        render(world, K, poses[0], width, height, light, rng, supersample=supersample)  # warm caches
        start, start_cpu = time.perf_counter(), time.process_time()
        for pose in poses[1:]:
            render(world, K, pose, width, height, light, rng, supersample=supersample)
        total += time.perf_counter() - start
        cpu += time.process_time() - start_cpu
    return scenes * frames / total, scenes * frames / cpu


def scene_fps(width: int, height: int, frames: int) -> tuple[float, float]:
    """Frames/s of ``generate_scene`` end to end (world, trajectories, render, JPEG + depth PNG, metadata)."""
    cfg = SynthConfig(scenes=1, frames_per_scan=frames, width=width, height=height)
    with tempfile.TemporaryDirectory() as tmp:
        start, start_cpu = time.perf_counter(), time.process_time()
        generate_scene(cfg, "mapfree", Path(tmp), 0)
        return 2 * frames / (time.perf_counter() - start), 2 * frames / (time.process_time() - start_cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=6, help="frames per scene and size")
    parser.add_argument("--scenes", type=int, default=3, help="random scenes per size")
    parser.add_argument("--sizes", default="540x720,240x320,180x240")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rows = []
    for size in args.sizes.split(","):
        width, height = (int(x) for x in size.split("x"))
        wall, cpu = render_fps(width, height, args.frames, args.scenes, 1)
        wall_ss, cpu_ss = render_fps(width, height, max(2, args.frames // 3), 1, 2)
        scene_wall, scene_cpu = scene_fps(width, height, args.frames)
        row = {"size": size, "render_fps_wall": wall, "render_fps_cpu": cpu, "render_ss2_fps_wall": wall_ss,
               "render_ss2_fps_cpu": cpu_ss, "scene_fps_wall": scene_wall, "scene_fps_cpu": scene_cpu}
        rows.append(row)
        print(f"{size:>8}  render {cpu:6.2f} fr/s CPU ({wall:5.2f} wall, {1000 / cpu:5.0f} ms)   "
              f"supersample 2: {cpu_ss:5.2f} CPU ({wall_ss:5.2f} wall)   "
              f"whole scene on disk: {scene_cpu:5.2f} CPU ({scene_wall:5.2f} wall)", flush=True)
    out = Path("bench_out")
    out.mkdir(exist_ok=True)
    report = {"benchmark": "render", "threads": 1, "machine": platform.processor() or platform.machine(),
              "cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0], "rows": rows}
    (out / "render.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out / 'render.json'} (1-min load average during the run: {report['load_avg_1min']:.1f})")


if __name__ == "__main__":
    main()
