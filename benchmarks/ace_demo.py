"""ACE at demo scale: map one demo scene with a given encoder and relocalise its query scan.

    .venv/bin/python benchmarks/ace_demo.py [--encoder weights/ace_encoder_synth.pt] [--scenes 0,1]
                                            [--every 2] [--set mapping.epochs=8 ...] [--out F.json]

Scene ``i`` of the demo world (``configs/demo.yaml``: 180x240 frames, seed 0) is rendered under
``--world`` (default ``bench_out/ace_demo_world/``; another folder for other ``synth`` settings); a
head is trained with the demo preset's head, mapping and preprocessing settings (``--set`` overrides
them), then :func:`marepo.ace.quality.head_quality` relocalises every ``--every``-th query frame with
the demo RANSAC, and :func:`pipelines.stages.analysis.query_coordinate_error` measures the head's scene
coordinates on the query frames against the rendered depth's. Prints a table (median error,
strict-threshold percentages, mapping inlier ratio, the coordinates' median error and share within
10 cm, CPU and wall seconds) and writes ``--out`` (default ``bench_out/ace_demo.json``). The thresholds of
``tests/test_ace_mapping.py`` are set from its output.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import torch

from marepo.ace.mapping import train_head
from marepo.ace.quality import QualityThresholds, head_quality
from marepo.checkpoints import load_ace_encoder
from marepo.datasets import read_scene
from marepo.image import orient_scene
from marepo.datasets.synth import generate_scene
from pipelines.config import load_config
from pipelines.stages.analysis import query_coordinate_error
from pipelines.stages.evaluate import head_coordinates

CPU = torch.device("cpu")


def map_and_relocalise(cfg, encoder, root: Path, index: int, every: int) -> dict:
    scene = orient_scene(read_scene(generate_scene(dataclasses.replace(cfg.synth, scenes=index + 1), "mapfree", root,
                                                   index), "mapfree"), cfg.preprocess)
    cpu, wall = time.process_time(), time.perf_counter()
    head, stats = train_head(scene.scans[0].frames, encoder, cfg.head, cfg.mapping, cfg.preprocess, 0, CPU)
    train_cpu_s, train_wall_s = time.process_time() - cpu, time.perf_counter() - wall
    wall = time.perf_counter()
    report = head_quality(head, encoder, scene.scans[0].frames, scene.scans[1].frames[::every], cfg.preprocess,
                          cfg.ransac, CPU, QualityThresholds())
    coordinates = query_coordinate_error(cfg, head_coordinates(head.eval(), encoder.eval(), cfg, CPU),
                                         scene.scans[1].frames[::every], CPU)
    return {"coordinates": coordinates, "scene": scene.scene_id, "train_cpu_s": train_cpu_s, "train_wall_s": train_wall_s,
            "quality_wall_s": time.perf_counter() - wall, "buffer": stats.get("buffer"),
            **{k: v for k, v in report.items() if k not in ("problems",)}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoder", default=None, help="encoder weights (default: the demo preset's)")
    parser.add_argument("--scenes", default="0", help="comma-separated demo scene indices")
    parser.add_argument("--every", type=int, default=2, help="relocalise every N-th query frame")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", default="bench_out/ace_demo.json", help="where the JSON goes")
    parser.add_argument("--world", default="bench_out/ace_demo_world",
                        help="where the scenes are rendered (another folder for other synth settings)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config("demo", args.overrides)
    encoder_path = args.encoder or str(cfg.encoder.resolved_path())
    encoder = load_ace_encoder(encoder_path)
    results = [map_and_relocalise(cfg, encoder, Path(args.world), int(i), args.every)
               for i in args.scenes.split(",")]
    print(f"encoder {encoder_path}; overrides {args.overrides or 'none'}; {args.threads} threads")
    print(f"{'scene':8} {'median t':>9} {'median r':>9} {'10cm/5d':>8} {'50cm/5d':>8} {'inliers':>8} "
          f"{'sc median':>9} {'sc <10cm':>8} {'train cpu s':>11} {'train wall s':>12}")
    for r in results:
        pct = r.get("pct", {})
        print(f"{r['scene']:8} {r['median_t_m']:8.3f}m {r['median_r_deg']:8.2f}d {pct.get('10cm5deg', float('nan')):8.1f} "
              f"{pct.get('50cm5deg', float('nan')):8.1f} {r['inlier_ratio']:8.3f} {r['coordinates']['median_m']:8.3f}m "
              f"{100 * r['coordinates']['within']['0.1']:7.1f}% {r['train_cpu_s']:11.1f} "
              f"{r['train_wall_s']:12.1f}")
    if len(results) > 1:
        mean = {k: sum(f(r) for r in results) / len(results) for k, f in (
            ("t", lambda r: r["median_t_m"]), ("r", lambda r: r["median_r_deg"]),
            ("sc", lambda r: r["coordinates"]["median_m"]), ("sc10", lambda r: r["coordinates"]["within"]["0.1"]))}
        print(f"{'mean':8} {mean['t']:8.3f}m {mean['r']:8.2f}d {'':8} {'':8} {'':8} {mean['sc']:8.3f}m "
              f"{100 * mean['sc10']:7.1f}%")
    meta = {"encoder": encoder_path, "overrides": args.overrides, "threads": args.threads, "every": args.every,
            "machine": platform.machine(), "time": time.time()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "results": results}, indent=2, default=str) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
