"""ACE mapping in fp32 and in bf16, interleaved per scene: the demo head's relocalisation error and its
mapping time under each precision (the check behind ``precision: auto`` taking bf16 for mapping).

    .venv/bin/python benchmarks/ace_precision.py [--scenes 0,1,2,3,4] [--threads 1] [--out F.json]

Scene ``i`` of the demo world is mapped twice with the demo preset's head and mapping settings, once per
precision (fp32 first, then bf16, scene by scene so a slow minute hits both), on ``--threads`` threads as
one map unit runs (``map.num_cpus: 1``); every query frame is relocalised with the demo RANSAC
(:func:`ace_demo.map_and_relocalise`). Prints the table and writes ``--out``
(default ``bench_out/ace_precision.json``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from ace_demo import map_and_relocalise
from marepo.checkpoints import load_ace_encoder
from marepo.device import native_bf16
from pipelines.config import load_config

PRECISIONS = ("fp32", "bf16")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", default="0,1,2,3,4", help="comma-separated demo scene indices")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--world", default="bench_out/ace_demo_world", help="where the scenes are rendered")
    parser.add_argument("--out", default="bench_out/ace_precision.json", help="where the JSON goes")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for index in (int(i) for i in args.scenes.split(",")):
        for precision in PRECISIONS:
            cfg = load_config("demo", [f"mapping.precision={precision}"])
            encoder = load_ace_encoder(str(cfg.encoder.resolved_path()))
            rows.append({"precision": precision, **map_and_relocalise(cfg, encoder, Path(args.world), index, 1)})
    print(f"{'scene':8} {'precision':9} {'median t':>9} {'median r':>9} {'inliers':>8} {'train wall s':>12}")
    for r in rows:
        print(f"{r['scene']:8} {r['precision']:9} {r['median_t_m'] * 100:7.1f}cm {r['median_r_deg']:8.2f}d "
              f"{r['inlier_ratio']:8.3f} {r['train_wall_s']:12.1f}")
    for precision in PRECISIONS:
        mine = [r for r in rows if r["precision"] == precision]
        print(f"{precision}: mean of medians {sum(r['median_t_m'] for r in mine) / len(mine) * 100:.1f} cm / "
              f"{sum(r['median_r_deg'] for r in mine) / len(mine):.2f} deg, mapping "
              f"{sum(r['train_wall_s'] for r in mine) / len(mine):.1f} s per head")
    meta = {"threads": args.threads, "machine": platform.machine(), "native_bf16": native_bf16(), "time": time.time()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "results": rows}, indent=2, default=str) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
