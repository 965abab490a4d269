"""Stages ``finetune`` and ``evaluate`` with their MLflow runs (children of the pipeline's run).

The science is in :mod:`pipelines.stages.finetune` and :mod:`pipelines.stages.evaluate` (plain functions over the
run's storage); this module records each stage as an MLflow run: the resolved config, the metrics
(explicit steps; evaluation numbers at step 0 as ``<method>/<metric>`` and per scene as
``<method>/<scene>/<metric>``) and the report artifacts. Both run in the driver process: one
evaluation scene or one marepo_S fine-tune is minutes of work, far below Ray's scheduling gain.
``evaluate`` then moves the registry's ``champion`` alias to the run's regressor if it beats the
champion on the same scenes (:func:`orchestration.registry.promote_if_better`).
"""

from __future__ import annotations

import logging

from orchestration import registry, tracking
from orchestration.runtime import tracking_uri_for
from pipelines.stages import evaluate, finetune
from pipelines.store.storage import Storage

log = logging.getLogger(__name__)


def _context(cfg, run_storage, tracking_uri):
    run_storage = run_storage or Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    tracking_uri = tracking_uri or tracking_uri_for(cfg, run_storage)
    return run_storage, tracking_uri


def run_finetune(cfg, parent_run_id: str | None = None, run_storage: Storage | None = None,
                 tracking_uri: str | None = None, source=None) -> str:
    """marepo_S for every evaluation scene; returns the location of ``finetune/``. ``source``: the run's
    :class:`pipelines.store.dataset_source.RunDatasets` when listed already."""
    run_storage, tracking_uri = _context(cfg, run_storage, tracking_uri)
    with tracking.stage_run(run_storage, "finetune/mlflow_run.json", tracking_uri, cfg.mlflow.experiment,
                            parent_run_id, "finetune", cfg, run_name="finetune") as (run_id, _):
        summary = finetune.run(cfg, run_storage, evaluate.regressor_key(cfg.train.name), source)
        logger = tracking.MetricLogger(tracking_uri, run_id)
        for entry in summary["scenes"]:
            if not entry.get("skipped"):
                logger.log({f"{entry['scene']}/frames": entry["frames"], f"{entry['scene']}/data_s": entry["data_s"],
                            f"{entry['scene']}/train_s": entry["train_s"]}, step=0)
    return run_storage.uri_of("finetune")


def run_evaluate(cfg, parent_run_id: str | None = None, run_storage: Storage | None = None,
                 tracking_uri: str | None = None, source=None) -> str:
    """ACE + RANSAC, marepo and marepo_S on the evaluation scenes; returns the location of ``eval/``
    (``source`` as in :func:`run_finetune`)."""
    run_storage, tracking_uri = _context(cfg, run_storage, tracking_uri)
    with tracking.stage_run(run_storage, "eval/mlflow_run.json", tracking_uri, cfg.mlflow.experiment,
                            parent_run_id, "evaluate", cfg, run_name="evaluate") as (run_id, _):
        report = evaluate.run(cfg, run_storage, source)
        logger = tracking.MetricLogger(tracking_uri, run_id)
        for method, result in report["methods"].items():
            logger.log(_flat(f"{method}/", result["average"]), step=0)
            for scene in result["scenes"]:
                logger.log(_flat(f"{method}/{scene['scene']}/", scene), step=0)
        for key in ("eval/report.json", "eval/table.md", *run_storage.list("eval/plots/")):
            tracking.log_artifact_bytes(tracking_uri, run_id, run_storage.read_bytes(key), key.removeprefix("eval/"))
        _crown(cfg, run_storage, tracking_uri, run_id, report)
    return run_storage.uri_of("eval")


def _crown(cfg, run_storage, tracking_uri: str, run_id: str, report: dict) -> None:
    """Move the registry's ``champion`` alias to the evaluated regressor if it beats the champion."""
    train_key = "train/_SUCCESS"
    marepo = report["methods"].get("marepo")
    if marepo is None or not run_storage.exists(train_key):
        return
    trained = run_storage.read_json(train_key)
    if not trained.get("model_version"):
        return
    decision = registry.promote_if_better(tracking_uri, trained["registered_model"], trained["model_version"],
                                          report["scenes"], marepo["average"]["median_t_m"])
    tracking.client(tracking_uri).set_tag(run_id, "marepo.champion", decision)
    log.info("evaluate: %s", decision)


def _flat(prefix: str, metrics: dict) -> dict[str, float]:
    out = {f"{prefix}{k}": float(metrics[k]) for k in ("median_t_m", "median_r_deg", "fps")
           if metrics.get(k) is not None}
    out.update({f"{prefix}pct_{name}": float(v) for name, v in metrics["pct"].items()})
    return out
