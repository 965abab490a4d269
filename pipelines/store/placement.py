"""Placement settings: where and how the work runs, not what it produces.

One definition for every consumer: the run-folder config check (a changed placement setting is allowed
between invocations of one run, e.g. first locally, then submitted to a GPU cluster), the MLflow params
of a resumed run, and the stages' unit fingerprints.
"""

from __future__ import annotations

# Whole sections; ``resolved_precision`` is not a config section but the record of what ``precision: auto``
# meant on the machine that ran (MLflow params of the pipeline run), which may change between invocations.
SECTIONS: tuple[str, ...] = ("ray", "mlflow", "resolved_precision")
KEYS: tuple[str, ...] = ("run.storage", "run.dataset_cache", "run.dataset_cache_gb")  # single dotted keys
FIELDS: frozenset[str] = frozenset({            # field names, in any section
    "num_cpus", "num_gpus", "cpus_per_worker", "use_gpu", "device", "max_retries", "max_failures",
    "verify", "prefetch_batches", "resources", "placement_strategy", "health_check_interval_s", "system_metrics_interval_s"})


def is_placement(dotted: str) -> bool:
    """Whether a dotted config key (``section.key[.sub]``) is a placement setting."""
    section, _, rest = dotted.partition(".")
    return section in SECTIONS or dotted in KEYS or bool(FIELDS & set(rest.split(".")))


def without_placement(data: dict) -> dict:
    """A copy of a config dict (``section -> {key: value}``) with every placement setting removed."""
    out = {}
    for section, values in data.items():
        if section in SECTIONS:
            continue
        if isinstance(values, dict):
            values = {k: v for k, v in values.items() if not is_placement(f"{section}.{k}")}
        out[section] = values
    return out
