"""``marepo datasets validate`` of a dataset on object storage, as Ray tasks: one scene per task, each
fetched into the cache of the node it runs on (:mod:`pipelines.stages.dataset_validation`)."""

from __future__ import annotations

import logging

import ray

from marepo.datasets.validate import ValidationReport
from marepo.logs import Progress
from orchestration.runtime import init_ray
from pipelines.config import RayConfig
from pipelines.stages import dataset_validation

log = logging.getLogger(__name__)


def validate_on_ray(uri: str, layout: str | None = None, split: str = "", ray_cfg: RayConfig | None = None,
                    cache: str = "", cache_gb: float = 50.0) -> ValidationReport:
    """The report of every scene of the dataset at ``uri`` (root problems first, then scene by scene)."""
    payloads, problems = dataset_validation.plan(uri, layout, split, cache, cache_gb)
    report = ValidationReport(problems)
    if not payloads:
        return report
    handle = init_ray(ray_cfg or RayConfig())
    try:
        task = ray.remote(num_cpus=1, max_retries=2)(dataset_validation.check_scene)
        refs = [task.remote(payload) for payload in payloads]
        with Progress("validated scenes", total=len(refs), logger=log) as bar:
            for payload, ref in zip(payloads, refs):  # in scene order, so the report reads like the local one
                check = ray.get(ref)
                report.checked.setdefault(payload["split"], []).append(check)
                report.problems.extend(check.problems)
                bar.update()
    finally:
        handle.shutdown()
    return report
