"""Where a finished map stage's wall clock went, from its own records (nothing is re-run).

    .venv/bin/python benchmarks/map_timeline.py RUN_FOLDER [RUN_FOLDER ...] [--out F.json]

For each local run folder (``<storage>/<run.name>``) reads every map unit's marker (``_markers/map/``:
start, end, seconds, precision) and head report (``heads/<scene>/<direction>.json``: buffer fill and
head steps) and prints one row per unit, in start order: when it started and ended (seconds from the
first unit's start), the buffer fill, the head steps, the rest of the training call (the head
formulation's measurement), and the unit's fixed part (scene read, encoder load, quality report,
writes). Then the stage: from the map stage's MLflow run to the first unit, the units' span, the time
one slot idles at the end (the last unit running alone), and the makespan the units' summed time
would take with every slot busy to the end. Writes the numbers to ``--out``
(default ``bench_out/map_timeline.json``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def unit_rows(run: Path) -> list[dict]:
    rows = []
    for path in sorted((run / "_markers" / "map").glob("*.json")):
        marker = json.loads(path.read_text())
        scene, direction = marker["unit"].split("/", 1)[1].split(".")
        report = json.loads((run / "heads" / scene / f"{direction}.json").read_text())
        fill_s = report["training"]["buffer"]["fill_s"]
        steps_s = report["training"]["train"]["train_s"]
        timings = marker["timings"]
        rows.append({"unit": f"{scene}.{direction}", "started": timings["started"], "finished": timings["finished"],
                     "unit_s": timings["seconds"], "fill_s": fill_s, "steps_s": steps_s,
                     "train_other_s": report["train_s"] - fill_s - steps_s,
                     "fixed_s": timings["seconds"] - report["train_s"], "precision": report["precision"]})
    if not rows:
        raise FileNotFoundError(f"{run}: no map unit markers under _markers/map/ (is it a run folder?)")
    return sorted(rows, key=lambda r: r["started"])


def stage_summary(run: Path, rows: list[dict], slots: int) -> dict:
    t0, t_end = rows[0]["started"], max(r["finished"] for r in rows)
    stage_start = json.loads((run / "map" / "mlflow_run.json").read_text())["created"]
    stage_end = json.loads((run / "map" / "_SUCCESS").read_text())["created"]
    second_last_end = sorted(r["finished"] for r in rows)[-2] if len(rows) > 1 else t_end
    total = {k: sum(r[k] for r in rows) for k in ("unit_s", "fill_s", "steps_s", "train_other_s", "fixed_s")}
    return {"stage_s": stage_end - stage_start, "before_first_unit_s": t0 - stage_start,
            "units_span_s": t_end - t0, "after_last_unit_s": stage_end - t_end,
            "last_unit_alone_s": t_end - second_last_end, "busy_makespan_s": total["unit_s"] / slots,
            "sum": total}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="local run folders")
    parser.add_argument("--slots", type=int, default=2, help="units running at once (CPUs / map.num_cpus)")
    parser.add_argument("--out", default="bench_out/map_timeline.json", help="where the JSON goes")
    args = parser.parse_args()
    result = {}
    for run in args.runs:
        rows = unit_rows(run)
        summary = stage_summary(run, rows, args.slots)
        t0 = rows[0]["started"]
        print(f"{run}  ({rows[0]['precision']})")
        print(f"{'unit':14} {'start':>7} {'end':>7} {'unit s':>7} {'fill':>6} {'steps':>6} {'other':>6} {'fixed':>6}")
        for r in rows:
            print(f"{r['unit']:14} {r['started'] - t0:7.1f} {r['finished'] - t0:7.1f} {r['unit_s']:7.1f} "
                  f"{r['fill_s']:6.1f} {r['steps_s']:6.1f} {r['train_other_s']:6.1f} {r['fixed_s']:6.1f}")
        s = summary["sum"]
        print(f"{'sum':14} {'':7} {'':7} {s['unit_s']:7.1f} {s['fill_s']:6.1f} {s['steps_s']:6.1f} "
              f"{s['train_other_s']:6.1f} {s['fixed_s']:6.1f}")
        print(f"stage {summary['stage_s']:.1f} s = {summary['before_first_unit_s']:.1f} before the first unit + "
              f"{summary['units_span_s']:.1f} units + {summary['after_last_unit_s']:.1f} after; last unit alone "
              f"{summary['last_unit_alone_s']:.1f} s; all {args.slots} slots busy throughout: "
              f"{summary['busy_makespan_s']:.1f} s\n")
        result[str(run)] = {"units": rows, **summary}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
