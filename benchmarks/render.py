"""Synthetic-world rendering speed on one core: frames/s of the ray caster and of whole scenes on disk.

    .venv/bin/python benchmarks/render.py [--repeats 5] [--scenes 3] [--frames 6] [--sizes 540x720,240x320,180x240]

Prints a table and writes bench_out/render.json. Rendering is numpy, pinned to one thread here. Each
rate is the median of ``--repeats`` repeats per scene (all scenes pooled) with its min-max spread;
supersampling 1 and 2 of one frame run interleaved (marepo.timing).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from marepo.datasets.synth import SynthConfig, generate_scene  # noqa: E402
from marepo.datasets.synth.raycast import Lighting, render  # noqa: E402
from marepo.datasets.synth.trajectory import scan_poses  # noqa: E402
from marepo.datasets.synth.world import build_world  # noqa: E402
from marepo.geometry import make_K  # noqa: E402
from marepo.timing import DEFAULT_REPEATS, Timing, interleaved  # noqa: E402


def rates(timing: Timing, frames: int = 1) -> dict:
    """Frames/s of ``frames`` frames per timed call: median and min-max, by CPU time and by wall clock.
    On a shared machine the CPU-time rate is the one to compare: it is what one uncontended core does."""
    out = {}
    for clock in ("cpu", "wall"):
        st = timing.stats(clock)
        out[clock] = {"median": frames / st["median"], "min": frames / st["max"], "max": frames / st["min"],
                      "repeats": st["repeats"]}
    return out


def render_timings(width: int, height: int, scenes: int, repeats: int) -> dict[str, Timing]:
    """Seconds of ``render`` alone (no encoding) of one frame of each of ``scenes`` random scenes, at
    supersampling 1 and 2 interleaved, ``repeats`` times each (after a warm-up), pooled over scenes."""
    pooled = {"ss1": Timing(), "ss2": Timing()}
    defaults = SynthConfig()
    for seed in range(scenes):
        rng = np.random.default_rng(seed)
        world = build_world(rng, defaults.extent_m, defaults.objects)
        poses, _ = scan_poses(rng, world, 2)
        light = Lighting.random(rng)
        K = make_K(1.1 * min(width, height), 1.1 * min(width, height), width / 2, height / 2)
        variants = {f"ss{ss}": (lambda ss=ss: render(world, K, poses[1], width, height, light,
                                                     np.random.default_rng(0), supersample=ss)) for ss in (1, 2)}
        for name, timing in interleaved(variants, repeats).items():
            pooled[name].wall_s += timing.wall_s
            pooled[name].cpu_s += timing.cpu_s
    return pooled


def scene_timing(width: int, height: int, frames: int, repeats: int) -> Timing:
    """Seconds of ``generate_scene`` end to end (world, trajectories, render, JPEG + depth PNG, metadata)."""
    cfg = SynthConfig(scenes=1, frames_per_scan=frames, width=width, height=height)
    with tempfile.TemporaryDirectory() as tmp:
        def one() -> None:
            generate_scene(cfg, "mapfree", Path(tmp) / "run", 0)
            shutil.rmtree(Path(tmp) / "run")  # a fresh scene every repeat
        return interleaved({"scene": one}, repeats, warmup=0)["scene"]


def _fps(rate: dict) -> str:
    cpu, wall = rate["cpu"], rate["wall"]
    return f"{cpu['median']:5.2f} fr/s CPU ({cpu['min']:.2f}-{cpu['max']:.2f}; wall {wall['median']:.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=6, help="frames per scan of the whole-scene measurement")
    parser.add_argument("--scenes", type=int, default=3, help="random scenes per size (render alone)")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="timed repeats per scene and measurement")
    parser.add_argument("--sizes", default="540x720,240x320,180x240")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rows = []
    for size in args.sizes.split(","):
        width, height = (int(x) for x in size.split("x"))
        timings = render_timings(width, height, args.scenes, args.repeats)
        row = {"size": size, "render_fps": rates(timings["ss1"]), "render_ss2_fps": rates(timings["ss2"]),
               "scene_fps": rates(scene_timing(width, height, args.frames, args.repeats), 2 * args.frames)}
        rows.append(row)
        print(f"{size:>8}  render {_fps(row['render_fps'])}   supersample 2: {_fps(row['render_ss2_fps'])}   "
              f"whole scene on disk: {_fps(row['scene_fps'])}", flush=True)
    out = Path("bench_out")
    out.mkdir(exist_ok=True)
    report = {"benchmark": "render", "threads": 1, "repeats": args.repeats, "machine": platform.processor() or platform.machine(),
              "cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0], "rows": rows}
    (out / "render.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out / 'render.json'} (1-min load average during the run: {report['load_avg_1min']:.1f})")


if __name__ == "__main__":
    main()
