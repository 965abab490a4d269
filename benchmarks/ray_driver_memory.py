"""What a Ray driver's memory holds per task: RSS and Python heap growth against tasks submitted, by window.

    .venv/bin/python benchmarks/ray_driver_memory.py [--windows 32,1024] [--tasks 2400] [--every 600]
        [--arg-bytes 6000] [--task-s 0] [--out bench_out/ray_driver_memory.json]

Each window runs in a fresh process on a local Ray of one CPU: tasks with an argument the size of a map
unit's (its pickled ``StageDef`` + ``Unit``, ~6 KB at the scale benchmark's config) and a marker-sized
result are submitted as :mod:`orchestration.executor` submits them (at most ``window`` in flight, the next
as each returns, the result fetched and dropped). After every ``--every`` tasks the driver's resident set
(``/proc/self/status``, by kind: anonymous, file pages, shared memory), its Python heap
(``tracemalloc``) and glibc's bytes in use by ``malloc`` (``mallinfo2``) are read against their values
after the first task. RSS growth without Python heap growth is native memory: the core worker's where
``malloc``'s bytes in use grow too, freed memory the allocator keeps where they do not. ``--task-s`` makes
each task take that long, to tell growth per task from growth per second (a map unit of the scale
benchmark takes ~0.8 s).
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.scale import cpu_model  # noqa: E402
from benchmarks.scale_probe import malloc_in_use_mb, rss_parts_mb  # noqa: E402


def marker_result(arg: str, unit: int, task_s: float = 0.0) -> dict:
    """A task's return value the size of a map unit's marker (8 object records), after ``task_s`` s."""
    time.sleep(task_s)
    return {"unit": unit, "marker": {"objects": [{"key": f"heads/s{unit:05d}/part{i}", "sha256": "0" * 64,
                                                  "bytes": len(arg)} for i in range(8)]}}


def measure(window: int, tasks: int, every: int, arg_bytes: int, task_s: float) -> list[dict]:
    """Submit ``tasks`` tasks, at most ``window`` in flight; the growth after every ``every`` tasks."""
    import ray
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    task = ray.remote(max_calls=0)(marker_result).options(num_cpus=1, max_retries=3, retry_exceptions=True)
    arg = "x" * arg_bytes
    ray.get(task.remote(arg, -1))
    gc.collect()
    tracemalloc.start()
    parts0, malloc0 = rss_parts_mb(), malloc_in_use_mb()
    rows, queue, inflight, done = [], iter(range(tasks)), {}, 0
    while True:
        for unit in itertools.islice(queue, window - len(inflight)):
            inflight[task.remote(arg, unit, task_s)] = unit
        if not inflight:
            break
        ready, _ = ray.wait(list(inflight), num_returns=1)
        inflight.pop(ready[0])
        ray.get(ready[0])
        done += 1
        if done % every == 0 or done == tasks:
            gc.collect()
            malloc, parts = malloc_in_use_mb(), rss_parts_mb()
            rows.append({"tasks": done, "rss_growth_mb": round(sum(parts.values()) - sum(parts0.values()), 2),
                         "python_heap_mb": round(tracemalloc.get_traced_memory()[0] / 2**20, 3),
                         "malloc_growth_mb": None if malloc is None else round(malloc - malloc0, 2),
                         **{f"{name}_growth_mb": round(mb - parts0[name], 2) for name, mb in parts.items()}})
    ray.shutdown()
    return rows


def run_window(window: int, args) -> list[dict]:
    """:func:`measure` in a fresh process (an RSS high-water mark is per process)."""
    proc = subprocess.run([sys.executable, __file__, "--child", str(window), "--tasks", str(args.tasks),
                           "--every", str(args.every), "--arg-bytes", str(args.arg_bytes),
                           "--task-s", str(args.task_s)],
                          capture_output=True, text=True, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    if proc.returncode != 0:
        sys.exit(f"window {window} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _cell(row: dict) -> str:
    malloc = "n/a" if row["malloc_growth_mb"] is None else f"{row['malloc_growth_mb']:+.1f}"
    kinds = ("RssAnon", "RssFile", "RssShmem")
    parts = "/".join(f"{row.get(f'{name}_growth_mb', float('nan')):+.1f}" for name in kinds)
    return f"{row['rss_growth_mb']:+.1f} ({parts}) / {row['python_heap_mb']:+.2f} / {malloc}"


def table(results: dict[int, list[dict]]) -> str:
    windows = sorted(results)
    header = " | ".join(f"window {w}: RSS (anon/file/shmem) / Python heap / malloc in use, MB" for w in windows)
    lines = [f"| tasks | {header} |",
             "|---" * (len(windows) + 1) + "|"]
    for i, row in enumerate(results[windows[0]]):
        cells = [_cell(results[w][i]) for w in windows]
        lines.append(f"| {row['tasks']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--windows", default="32,1024", help="tasks in flight at most, one process each")
    parser.add_argument("--tasks", type=int, default=2400)
    parser.add_argument("--every", type=int, default=600)
    parser.add_argument("--arg-bytes", type=int, default=6000, help="size of each task's argument")
    parser.add_argument("--task-s", type=float, default=0.0, help="seconds each task takes")
    parser.add_argument("--out", type=Path, default=REPO / "bench_out" / "ray_driver_memory.json")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        print(json.dumps(measure(args.child, args.tasks, args.every, args.arg_bytes, args.task_s)))
        return 0
    results = {w: run_window(w, args) for w in map(int, args.windows.split(","))}
    shown = table(results)
    print(f"Ray driver memory growth after the first task ({args.task_s:g} s each); {cpu_model()}, "
          f"load {os.getloadavg()[0]:.1f}\n{shown}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"cpu": cpu_model(), "load_avg": os.getloadavg(), "arg_bytes": args.arg_bytes,
                                    "task_s": args.task_s,
                                    "windows": {str(w): rows for w, rows in results.items()}, "table": shown},
                                   indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
