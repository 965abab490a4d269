"""What a Ray driver's memory holds per task: RSS and Python heap growth against tasks submitted, by window.

    .venv/bin/python benchmarks/ray_driver_memory.py [--windows 32,1024] [--tasks 2400] [--every 600]
        [--arg-bytes 6000] [--out bench_out/ray_driver_memory.json]

Each window runs in a fresh process on a local Ray of one CPU: tasks with an argument the size of a map
unit's (its pickled ``StageDef`` + ``Unit``, ~6 KB at the scale benchmark's config) and a marker-sized
result are submitted as :mod:`orchestration.executor` submits them (at most ``window`` in flight, the next
as each returns, the result fetched and dropped). After every ``--every`` tasks the driver's resident set
(``/proc/self/statm``) and its Python heap (``tracemalloc``) are read against the values after the first
task. Growth of the RSS without growth of the Python heap is the core worker's native memory.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import os
import subprocess
import sys
import tracemalloc
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.scale import cpu_model  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def marker_result(arg: str, unit: int) -> dict:
    """A task's return value the size of a map unit's marker (8 object records)."""
    return {"unit": unit, "marker": {"objects": [{"key": f"heads/s{unit:05d}/part{i}", "sha256": "0" * 64,
                                                  "bytes": len(arg)} for i in range(8)]}}


def measure(window: int, tasks: int, every: int, arg_bytes: int) -> list[dict]:
    """Submit ``tasks`` tasks, at most ``window`` in flight; the growth after every ``every`` tasks."""
    import ray
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    task = ray.remote(max_calls=0)(marker_result).options(num_cpus=1, max_retries=3, retry_exceptions=True)
    arg = "x" * arg_bytes
    ray.get(task.remote(arg, -1))
    gc.collect()
    tracemalloc.start()
    rss0, rows, queue, inflight, done = rss_mb(), [], iter(range(tasks)), {}, 0
    while True:
        for unit in itertools.islice(queue, window - len(inflight)):
            inflight[task.remote(arg, unit)] = unit
        if not inflight:
            break
        ready, _ = ray.wait(list(inflight), num_returns=1)
        inflight.pop(ready[0])
        ray.get(ready[0])
        done += 1
        if done % every == 0 or done == tasks:
            gc.collect()
            rows.append({"tasks": done, "rss_growth_mb": round(rss_mb() - rss0, 2),
                         "python_heap_mb": round(tracemalloc.get_traced_memory()[0] / 2**20, 3)})
    ray.shutdown()
    return rows


def run_window(window: int, args) -> list[dict]:
    """:func:`measure` in a fresh process (an RSS high-water mark is per process)."""
    proc = subprocess.run([sys.executable, __file__, "--child", str(window), "--tasks", str(args.tasks),
                           "--every", str(args.every), "--arg-bytes", str(args.arg_bytes)],
                          capture_output=True, text=True, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    if proc.returncode != 0:
        sys.exit(f"window {window} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def table(results: dict[int, list[dict]]) -> str:
    windows = sorted(results)
    lines = ["| tasks | " + " | ".join(f"window {w}: RSS / Python heap, MB" for w in windows) + " |",
             "|---" * (len(windows) + 1) + "|"]
    for i, row in enumerate(results[windows[0]]):
        cells = [f"{results[w][i]['rss_growth_mb']:+.1f} / {results[w][i]['python_heap_mb']:+.2f}" for w in windows]
        lines.append(f"| {row['tasks']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--windows", default="32,1024", help="tasks in flight at most, one process each")
    parser.add_argument("--tasks", type=int, default=2400)
    parser.add_argument("--every", type=int, default=600)
    parser.add_argument("--arg-bytes", type=int, default=6000, help="size of each task's argument")
    parser.add_argument("--out", type=Path, default=REPO / "bench_out" / "ray_driver_memory.json")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        print(json.dumps(measure(args.child, args.tasks, args.every, args.arg_bytes)))
        return 0
    results = {w: run_window(w, args) for w in map(int, args.windows.split(","))}
    shown = table(results)
    print(f"Ray driver memory growth after the first task; {cpu_model()}, load {os.getloadavg()[0]:.1f}\n{shown}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"cpu": cpu_model(), "load_avg": os.getloadavg(), "arg_bytes": args.arg_bytes,
                                    "windows": {str(w): rows for w, rows in results.items()}, "table": shown},
                                   indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
