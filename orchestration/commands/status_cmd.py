"""``marepo status CONFIG``: per stage done / running / failed / pending, bytes, throughput, ETA."""

from __future__ import annotations

import json
import os
import sys

from orchestration.cli_args import HelpFormatter, add_config_args, user_errors


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "status", help="progress of a run's stages (works during a run and after a crash)",
        formatter_class=HelpFormatter,
        description="Reads the run's markers, failure records and heartbeats from storage: nothing is "
                    "started, so it is safe to call while the run is in progress. CONFIG (with --set and "
                    "--storage) names the run folder; the stages are then planned from the run's own saved "
                    "config.yaml, which the report names. A run folder with nothing in it is an error.")
    add_config_args(parser)
    parser.add_argument("--storage", metavar="URI", default=None, help="root of all runs (overrides run.storage)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.set_defaults(func=_status)


def _status(args) -> int:
    # Imported when the command runs, not for --help: they load pyarrow and every stage's config (torch).
    from orchestration.run_status import NoRun, pipeline_status, status_config
    from pipelines.config import load_config
    from pipelines.store.status import format_status
    from pipelines.store.storage import Storage
    cfg = load_config(args.config, args.overrides)
    if args.storage:
        cfg.run.storage = args.storage
    storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    with user_errors(NoRun, ValueError):  # also unknown scenes, a missing dataset folder
        cfg, config_line = status_config(cfg, storage, args.config)
        report = pipeline_status(cfg, storage)
    report["config"] = config_line
    text = json.dumps(report, indent=2, sort_keys=True) + "\n" if args.json else format_status(report)
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        # The reader closed the pipe (`marepo status --json | head`): it has what it wanted. Point stdout
        # at /dev/null so the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
