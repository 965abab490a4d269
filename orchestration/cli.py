"""The ``marepo`` command: one sub-command per module in :data:`COMMAND_MODULES`.

Each module exposes ``register(subparsers)``, which adds its parser and sets ``func`` (called with the
parsed namespace; its return value is the exit code). Building the parser imports every command module,
so they import their heavy dependencies (torch, Ray, MLflow) only when their command runs.
"""

from __future__ import annotations

import argparse
import sys

from marepo.config import ConfigError
from marepo.logs import setup_logging
from orchestration import console
from orchestration.cli_args import HelpFormatter, UserError
from orchestration.commands import (config_cmd, datasets_cmd, jobs_cmd, localize_cmd, mapfree_cmd, preflight_cmd,
                                    pretrain_cmd, run_cmd, serve_cmd, status_cmd, submit_cmd, synth_cmd, ui_cmd,
                                    verify_cmd)

VERBOSE_FLAGS = ("-v", "--verbose")
VERBOSE_HELP = ("also show Ray's and MLflow's own output: Ray worker, task and Ray Train lines, MLflow's "
                "info lines, warnings and progress bars (default: only marepo's lines; also $MAREPO_VERBOSE=1)")

# Order is the order shown by `marepo --help`.
COMMAND_MODULES = (config_cmd, synth_cmd, datasets_cmd, pretrain_cmd, preflight_cmd, run_cmd, submit_cmd, jobs_cmd,
                   status_cmd, verify_cmd, serve_cmd, ui_cmd, localize_cmd, mapfree_cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="marepo", formatter_class=HelpFormatter,
        description="marepo-scale: ACE mapping, correspondence generation and marepo training on Ray.")
    parser.add_argument("--log-level", default="INFO", help="logging level (DEBUG, INFO, WARNING, ...)")
    parser.add_argument(*VERBOSE_FLAGS, action="store_true", help=VERBOSE_HELP)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(subparsers)
    for sub in subparsers.choices.values():  # also after the command: `marepo run demo --verbose`
        sub.add_argument(*VERBOSE_FLAGS, action="store_true", default=argparse.SUPPRESS, help=VERBOSE_HELP)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    console.configure(args.verbose)  # before logging takes its stream, and before Ray and MLflow start
    setup_logging(args.log_level)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (UserError, ConfigError) as exc:  # one place turns a user's mistake into a clear message and exit code 2
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - only S3 credential and endpoint errors are the user's to fix
        if (message := _s3_error(exc)) is None:
            raise
        print(f"error: {message}", file=sys.stderr)
        return 2


def _s3_error(exc: Exception) -> str | None:
    """The message for an S3 client error the user fixes by setting ``AWS_*`` variables (None: another error)."""
    if "botocore" not in type(exc).__module__:
        return None
    from pipelines.store.storage import describe_error, s3_hint  # only on an S3 error: it loads pyarrow
    return describe_error(exc) if s3_hint(exc) else None


if __name__ == "__main__":
    sys.exit(main())
