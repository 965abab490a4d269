"""``marepo run CONFIG``: the whole pipeline (or the chosen stages) on Ray, resumable."""

from __future__ import annotations

import argparse
import sys

from marepo.config import ConfigError
from orchestration.commands.config_cmd import add_config_args


def add_service_args(parser: argparse.ArgumentParser) -> None:
    """Flags that switch the embedded defaults to real services (shared with ``marepo submit``)."""
    parser.add_argument("--storage", metavar="URI", default=None,
                        help="root of all runs (overrides run.storage): a folder, file://... or s3://bucket/prefix")
    parser.add_argument("--mlflow-uri", metavar="URI", default=None,
                        help="MLflow tracking URI, e.g. http://127.0.0.1:5000; beats $MLFLOW_TRACKING_URI, "
                             "which beats mlflow.tracking_uri; default: <storage>/mlflow.db (SQLite)")
    parser.add_argument("--mlflow-experiment", metavar="NAME", default=None,
                        help="MLflow experiment; beats $MLFLOW_EXPERIMENT_NAME, which beats mlflow.experiment")


def apply_service_args(cfg, args) -> None:
    from orchestration.runtime import apply_mlflow_env, resolve_ray_address
    if args.storage:
        cfg.run.storage = args.storage
    apply_mlflow_env(cfg.mlflow, args.mlflow_uri, args.mlflow_experiment)
    if hasattr(args, "ray_address"):  # `marepo run`: the driver joins a cluster whenever there is one
        cfg.ray.address = resolve_ray_address(args.ray_address, cfg.ray.address)


def register(subparsers) -> None:
    from orchestration.cli import HelpFormatter
    from orchestration.pipeline import STAGES
    parser = subparsers.add_parser(
        "run", help="run the pipeline stages in order (idempotent: a rerun continues where it stopped)",
        formatter_class=HelpFormatter,
        description="Runs map -> generate -> train -> finetune -> evaluate on Ray. Each stage skips work "
                    "already on storage. Without flags: local Ray, a local run folder, local SQLite MLflow.")
    add_config_args(parser)
    parser.add_argument("--stages", default=",".join(STAGES),
                        help="comma-separated stages to run, in pipeline order")
    add_service_args(parser)
    parser.add_argument("--ray-address", metavar="ADDR", default=None,
                        help="join an existing Ray cluster, e.g. 10.0.0.5:6379 or auto (default: $RAY_ADDRESS, "
                             "else ray.address, else a local Ray)")
    parser.add_argument("--force", action="store_true",
                        help="continue a run whose saved config differs in output-determining settings, or "
                             "whose units were made from other inputs (fingerprint mismatch: changed dataset, "
                             "encoder or code); the stale units are redone and a new MLflow pipeline run is "
                             "started. Not needed after damage: a plain rerun checks each finished stage's "
                             "objects against its manifest and redoes exactly the damaged units")
    parser.set_defaults(func=_run)


def parse_stages(text: str) -> list[str]:
    from orchestration.pipeline import STAGES
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in names if s not in STAGES]
    if unknown or not names:
        raise ConfigError(f"--stages {text!r}: unknown stage(s) {unknown}; expected a subset of {','.join(STAGES)}")
    return [s for s in STAGES if s in names]


def _run(args) -> int:
    from pipelines.store.driver_lease import RunLocked
    from orchestration.pipeline import PipelineError, run_pipeline
    from pipelines.config import load_config
    try:
        cfg = load_config(args.config, args.overrides)
        apply_service_args(cfg, args)
        stages = parse_stages(args.stages)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        result = run_pipeline(cfg, stages, force=args.force)
    except (PipelineError, ConfigError, RunLocked) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(result.summary())
    return result.exit_code
