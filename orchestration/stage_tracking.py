"""MLflow runs of the unit stages ``map`` and ``generate``: one run per stage, the numbers a user asks.

A unit stage has hundreds of units; its run holds their *distribution*, not one metric per unit:

* ``map``: the heads' quality (reprojection inlier ratio, own-scan median relocalisation errors,
  mapping seconds) as min / median / max over every finished head, a histogram artifact
  (``quality/histograms.png``) and the failed or quarantined units with their reasons
  (``problems.json``, tag ``marepo.problem_units``);
* ``generate``: samples, variants, bytes per sample, rows per shard, samples/s per worker (one
  worker runs one unit at a time: a unit's rows over its wall time), and the units redone because an
  earlier attempt was interrupted or left a corrupt result (``StageReport.redone``, computed once in
  the executor).

Per-unit detail stays on storage (markers, head reports, manifest); tags ``marepo.detail.*`` give
their URIs. Each invocation that reaches the stage logs its summary at the next step of the same run
(the run id is recorded in ``<stage folder>/mlflow_run.json``): a resumed pipeline appends to the
stage's run instead of opening another, and never rewrites a step.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable

import numpy as np

from orchestration import tracking
from orchestration.executor import StageReport
from pipelines.stages import plots

log = logging.getLogger(__name__)

STEP_KEY = "units_total"  # logged by every summary: its last step numbers the invocations


def record_key(stage: str) -> str:
    return f"{stage}/mlflow_run.json"


def run_tracked(cfg, ctx, stage: str, run: Callable[[Callable[[StageReport], None]], str]) -> str:
    """Call ``run(on_report)`` (the executor's stage function) inside the stage's MLflow run, which is
    reopened if recorded (``--force`` starts a new one, as it does for the pipeline's parent run).
    The run ends FINISHED if ``run`` returns, FAILED if it raises."""
    if ctx.force:
        ctx.run_storage.delete(record_key(stage))
    with tracking.stage_run(ctx.run_storage, record_key(stage), ctx.tracking_uri, cfg.mlflow.experiment,
                            ctx.parent_run_id, stage, cfg, run_name=stage) as (run_id, resumed):
        log.info("%s: %s MLflow run %s", stage, "resumed" if resumed else "new", run_id)

        def on_report(report: StageReport) -> None:
            SUMMARIES[stage](cfg, ctx.run_storage, ctx.tracking_uri, run_id, report)

        return run(on_report)


def spread(prefix: str, values: list[float]) -> dict[str, float]:
    """``<prefix>_min``, ``_median``, ``_max`` of the finite values (nothing if there are none)."""
    finite = np.asarray([v for v in values if v is not None and np.isfinite(v)], np.float64)
    if not finite.size:
        return {}
    return {f"{prefix}_min": float(finite.min()), f"{prefix}_median": float(np.median(finite)),
            f"{prefix}_max": float(finite.max())}


def _finished_markers(report: StageReport) -> list[dict]:
    """Markers of the units that are done now (this invocation or an earlier one), in key order: the
    ones the executor read or got back (:attr:`StageReport.markers`), not read again."""
    return [report.markers[key] for key in sorted(report.done_now + report.skipped) if key in report.markers]


def _counts(report: StageReport) -> dict[str, float]:
    total = len(report.done_now) + len(report.skipped) + len(report.failed) + len(report.quarantined)
    return {STEP_KEY: total, "units_done_now": len(report.done_now), "units_skipped": len(report.skipped),
            "units_failed": len(report.failed), "units_quarantined": len(report.quarantined),
            "units_redone": len(report.redone), "units_retried": len(report.retried),
            "stage_seconds": report.seconds}


def _log_common(cfg, run_storage, tracking_uri: str, run_id: str, report: StageReport,
                metrics: dict[str, float], detail: dict[str, str]) -> int:
    """Log ``metrics`` at the next invocation step, the problem units and the detail URIs; returns the step."""
    logger = tracking.MetricLogger(tracking_uri, run_id)
    step = logger.next_step(STEP_KEY)
    logger.log({**_counts(report), **metrics}, step)
    mlc = tracking.client(tracking_uri)
    problems = {**{k: f"failed: {v}" for k, v in report.failed.items()},
                **{k: f"quarantined: {v}" for k, v in report.quarantined.items()}}
    mlc.log_text(run_id, json.dumps({"step": step, "problems": problems, "redone": report.redone}, indent=1),
                 "problems.json")
    tags = {f"marepo.detail.{name}": tracking.redact_value(run_storage.uri_of(key)) for name, key in detail.items()}
    tags["marepo.problem_units"] = (", ".join(sorted(problems)) or "none")[:4000]
    for key, value in tags.items():
        mlc.set_tag(run_id, key, value)
    return step


def log_map_summary(cfg, run_storage, tracking_uri: str, run_id: str, report: StageReport) -> None:
    """The quality distribution of every finished head, the problem units, the detail URIs."""
    finished = _finished_markers(report)
    quality = [m["info"].get("quality", {}) for m in finished]
    values = {"inlier_ratio": [q.get("inlier_ratio") for q in quality],
              "own_scan_median_t_m": [q.get("median_t_m") for q in quality],
              "own_scan_median_r_deg": [q.get("median_r_deg") for q in quality],
              "mapping_s": [m["info"].get("train_s") for m in finished]}
    metrics = {k: v for name, vals in values.items() for k, v in spread(name, vals).items()}
    _log_common(cfg, run_storage, tracking_uri, run_id, report, metrics,
                {"heads": "heads", "markers": "_markers/map", "failures": "_failures/map"})
    numeric = {k: np.asarray([np.nan if v is None else v for v in vals], np.float64) for k, vals in values.items()}
    if finished and any(np.isfinite(v).any() for v in numeric.values()):
        tracking.log_artifact_bytes(tracking_uri, run_id, plots.histograms_png(
            numeric, f"map: quality of {len(finished)} heads"), "quality/histograms.png")


def log_generate_summary(cfg, run_storage, tracking_uri: str, run_id: str, report: StageReport) -> None:
    """Dataset size and throughput of every finished unit, the problem units, the detail URIs."""
    finished = _finished_markers(report)
    samples = sum(int(m["rows"]) for m in finished)
    total_bytes = sum(int(m["bytes"]) for m in finished)
    shard_rows = [float(o["rows"]) for m in finished for o in m["objects"] if "rows" in o]
    per_worker = [m["rows"] / m["info"]["timings"]["wall_s"] for m in finished
                  if m.get("info", {}).get("timings", {}).get("wall_s")]
    metrics = {"samples": samples, "variants": cfg.generate.variants, "bytes": total_bytes,
               "frames": sum(int(m["info"].get("frames", 0)) for m in finished), "shards": len(shard_rows),
               **({"bytes_per_sample": total_bytes / samples} if samples else {}),
               **spread("rows_per_shard", shard_rows), **spread("samples_per_s_per_worker", per_worker)}
    if report.seconds > 0 and report.done_now:
        metrics["samples_per_s"] = report.rows_per_s  # this invocation's, all workers together
    _log_common(cfg, run_storage, tracking_uri, run_id, report, metrics,
                {"manifest": "generate/manifest.parquet", "markers": "_markers/generate", "shards": "shards",
                 "failures": "_failures/generate"})


SUMMARIES = {"map": log_map_summary, "generate": log_generate_summary}
