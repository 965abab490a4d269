"""The README's main command, timed: ``marepo synth`` + ``marepo run`` from nothing, then a rerun.

Runs both as real subprocesses in a fresh folder (own dataset, run storage and SQLite MLflow), reads
each stage's time from the run's summary, and times the rerun that only checks storage (everything
skipped). The issue's target: synth + run of ``configs/demo.yaml`` within 15 minutes on a 2-core CPU.

    .venv/bin/python benchmarks/pipeline.py                       # the demo preset as shipped
    .venv/bin/python benchmarks/pipeline.py --set synth.scenes=3  # a smaller world

Prints a table and the run's summary (with its evaluation table) and writes ``bench_out/pipeline.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGET_S = 15 * 60
_STAGE_LINE = re.compile(r"^  (\w+)\s+(RAN|SKIPPED|INCOMPLETE|FAILED|NOT RUN)\s+(?:in ([\d.]+)s)?", re.MULTILINE)


def _marepo(args: list[str], env: dict) -> tuple[float, str]:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "orchestration.cli", *args], cwd=REPO, env=env,
                          capture_output=True, text=True)
    seconds = time.monotonic() - t0
    if proc.returncode != 0:
        sys.exit(f"marepo {' '.join(args)} failed (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return seconds, proc.stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="demo")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true", "RAY_USAGE_STATS_ENABLED": "0",
           "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    with tempfile.TemporaryDirectory(prefix="marepo-bench-") as tmp:
        sets = [a for o in [*args.overrides, f"run.dataset={tmp}/data", f"run.storage={tmp}/runs"]
                for a in ("--set", o)]
        synth_s, _ = _marepo(["synth", args.config, *sets], env)
        run_s, summary = _marepo(["run", args.config, *sets], env)
        rerun_s, resummary = _marepo(["run", args.config, *sets], env)
    stages = {m.group(1): float(m.group(3) or 0) for m in _STAGE_LINE.finditer(summary)}
    skipped = [m.group(1) for m in _STAGE_LINE.finditer(resummary) if m.group(2) == "SKIPPED"]
    result = {"machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
              "config": args.config, "overrides": args.overrides, "synth_s": synth_s, "run_s": run_s,
              "stages_s": stages, "total_s": synth_s + run_s, "target_s": TARGET_S,
              "rerun_s": rerun_s, "rerun_skipped": skipped, "run_summary": summary}
    print(f"{'step':<22}{'seconds':>10}")
    print(f"{'marepo synth':<22}{synth_s:>10.1f}")
    for stage, seconds in stages.items():
        print(f"{'  stage ' + stage:<22}{seconds:>10.1f}")
    print(f"{'marepo run (process)':<22}{run_s:>10.1f}")
    print(f"{'total (target 900)':<22}{synth_s + run_s:>10.1f}  ({(synth_s + run_s) / TARGET_S:.0%} of the target)")
    print(f"{'rerun, all skipped':<22}{rerun_s:>10.1f}  skipped: {', '.join(skipped) or 'nothing'}")
    print("\nthe run's own summary:\n" + summary)
    out = REPO / "bench_out"
    out.mkdir(exist_ok=True)
    (out / "pipeline.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
