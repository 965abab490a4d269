"""``marepo run CONFIG``: the whole pipeline (or the chosen stages) on Ray, resumable."""

from __future__ import annotations

import logging
import sys

from marepo.config import ConfigError
from orchestration.cli_args import UserError, HelpFormatter, add_config_args, add_service_args, apply_service_args, user_errors
from pipelines.store.run_config import STAGES

log = logging.getLogger(__name__)


def register(subparsers) -> None:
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
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in names if s not in STAGES]
    if unknown or not names:
        raise ConfigError(f"--stages {text!r}: unknown stage(s) {unknown}; expected a subset of {','.join(STAGES)}")
    return [s for s in STAGES if s in names]


def check_first(cfg, stages, more_problems: list[str] = (), **kwargs) -> None:
    """:func:`orchestration.preflight.preflight`; its problems (and ``more_problems``, found by the caller)
    are a UserError (exit 2, nothing written)."""
    from orchestration.preflight import preflight
    report = preflight(cfg, stages, **kwargs)
    problems = [*more_problems, *report.problems]
    if problems:
        raise UserError(f"preflight found {len(problems)} problem(s), nothing was started:\n  "
                        + "\n  ".join(problems))
    log.info("%s", report.text().rstrip())


def _run(args) -> int:
    # Imported when the command runs, not for --help: the pipeline loads Ray, MLflow and torch.
    from orchestration.pipeline import run_pipeline
    from orchestration.runtime import freeze_startup_objects
    from pipelines.config import load_config
    from pipelines.store.dataset_source import RunDatasets
    from pipelines.store.driver_lease import RunLocked
    freeze_startup_objects()  # the imports' objects out of every collection the driver makes
    cfg = load_config(args.config, args.overrides)
    apply_service_args(cfg, args)
    stages = parse_stages(args.stages)
    datasets = RunDatasets(cfg.run)  # listed once, by the preflight, for every stage of this invocation
    check_first(cfg, stages, datasets=datasets)
    # A changed config in the run folder is a ConfigError (pipelines.store.run_config.RunConfigMismatch).
    with user_errors(RunLocked):
        result = run_pipeline(cfg, stages, force=args.force, datasets=datasets)
    sys.stdout.write(result.summary())
    return result.exit_code
