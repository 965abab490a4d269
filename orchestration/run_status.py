"""``marepo status`` across every stage: the unit stages' report (:mod:`pipelines.store.status`) completed
with the stages that are one unit of work (``train``: progress and ETA from its checkpoints)."""

from __future__ import annotations

import time

from pipelines.config import PipelineConfig
from pipelines.store.run_config import STAGE_FOLDER, STAGES, train_prefix
from pipelines.store.status import STATES, driver_gone, run_status


def pipeline_status(cfg: PipelineConfig, run_storage) -> dict:
    """:func:`pipelines.store.status.run_status` (the unit-based stages) completed with an entry for every
    stage of the pipeline that has no unit records, e.g. ``train``: done from its ``_SUCCESS``, progress
    and ETA from its checkpoints. Read-only: safe while a run or job is in progress."""
    report = run_status(cfg, run_storage)
    present = {st["stage"] for st in report["stages"]}
    report["stages"] += [_whole_stage_status(cfg, run_storage, s, report["driver"]) for s in STAGES
                         if s not in present]
    order = {stage: i for i, stage in enumerate(STAGES)}
    report["stages"].sort(key=lambda st: order.get(st["stage"], len(STAGES)))
    return report


def _whole_stage_status(cfg: PipelineConfig, run_storage, stage: str, driver: dict | None) -> dict:
    """The schema of :func:`pipelines.store.status.stage_status` for a stage that is one unit of work: done
    (``_SUCCESS``), pending (nothing written yet), else running while the run's driver lives and
    interrupted once it is gone (no ETA then)."""
    success_key = f"{STAGE_FOLDER[stage]}/_SUCCESS"
    done = run_storage.exists(success_key)
    detail, eta_s, rate = "", (0.0 if done else None), 0.0
    if stage == "train" and not done:
        detail, eta_s, rate = _train_progress(cfg, run_storage)
    if done:
        state = "done"
    elif not run_storage.list(f"{STAGE_FOLDER[stage]}/"):
        state = "pending"
    else:
        state = "running" if driver is not None and not driver_gone(driver) else "interrupted"
    if state != "running":
        eta_s = 0.0 if done else None
    counts = {s: int(s == state) for s in STATES}
    # Rows, bytes and units/s measure the unit stages' output; a one-unit stage has none of them (train's
    # rate is in epochs, its detail and ETA say it).
    return {"stage": stage, "total": 1, "counts": counts, "rows": None, "bytes": None, "units_per_s": None,
            "epochs_per_s": rate if stage == "train" else None, "eta_s": eta_s, "success": done,
            "units": {stage: {"state": state}}, "problems": {}, "detail": detail}


def _train_progress(cfg: PipelineConfig, run_storage) -> tuple[str, float | None, float]:
    """``(detail, eta_s, epochs_per_s)`` from the training checkpoints on storage."""
    prefix = f"{train_prefix(cfg.train)}/checkpoint_"
    metas = sorted(k for k in run_storage.list(prefix) if k.endswith("/meta.json"))
    if not metas:
        return "no checkpoint yet", None, 0.0
    points = [run_storage.read_json(k) for k in metas[-2:]]
    last, total = points[-1], cfg.regressor.optim.epochs
    age_s = time.time() - float(last["time"])
    detail = (f"last checkpoint: epoch {last['epoch']}/{total}, step {last['global_step']}, "
              f"{age_s:.0f}s ago")
    if len(points) < 2 or points[1]["time"] <= points[0]["time"] or points[1]["epoch"] <= points[0]["epoch"]:
        return detail, None, 0.0
    rate = (points[1]["epoch"] - points[0]["epoch"]) / (points[1]["time"] - points[0]["time"])
    return detail, max(total - last["epoch"], 0) / rate, rate
