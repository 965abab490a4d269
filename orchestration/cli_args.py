"""What the ``marepo`` sub-commands share: the help formatter, the common arguments, and
:class:`UserError`, which :func:`orchestration.cli.main` reports as ``error: <message>`` with exit code 2.

Every command module imports this while ``marepo --help`` builds the parser, so its imports stay light.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
from collections.abc import Iterator

DEFAULT_JOBS_ADDRESS = "http://127.0.0.1:8265"


class UserError(Exception):
    """A problem the user must fix (bad input, a setting, a refused action); no traceback is shown."""


@contextlib.contextmanager
def user_errors(*types: type[BaseException]) -> Iterator[None]:
    """Raise an exception of one of ``types`` from the block as a :class:`UserError` with its message."""
    try:
        yield
    except types as exc:
        raise UserError(str(exc)) from exc


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows defaults (not for an option without one, such as a required one) and keeps hand-formatted
    descriptions; a description taken from a module docstring loses its reST markup (``x``, :mod:`x`)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.required:
            return action.help or ""
        return super()._get_help_string(action)

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain_text(text))


def plain_text(text: str) -> str:
    """reST inline markup as a terminal shows it: ``x`` and :role:`x` -> `x`."""
    return re.sub(r"(?::[a-z]+:)?`{1,2}([^`]+)`{1,2}", r"`\1`", text)


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """The config arguments shared by every command that runs a preset."""
    parser.add_argument("config", help="preset name (configs/<name>.yaml) or path to a YAML file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set regressor.optim.epochs=3 (repeatable)")


def add_service_args(parser: argparse.ArgumentParser) -> None:
    """Flags that switch the embedded defaults to real services (``marepo run`` and ``marepo submit``)."""
    parser.add_argument("--storage", metavar="URI", default=None,
                        help="root of all runs (overrides run.storage): a folder, file://... or s3://bucket/prefix")
    parser.add_argument("--mlflow-uri", metavar="URI", default=None,
                        help="MLflow tracking URI, e.g. http://127.0.0.1:5000; beats $MLFLOW_TRACKING_URI, "
                             "which beats mlflow.tracking_uri; default: <storage>/mlflow.db (SQLite)")
    parser.add_argument("--mlflow-experiment", metavar="NAME", default=None,
                        help="MLflow experiment; beats $MLFLOW_EXPERIMENT_NAME, which beats mlflow.experiment")


def apply_service_args(cfg, args: argparse.Namespace) -> None:
    """The flags of :func:`add_service_args` (and ``--ray-address`` where the command has it) applied to ``cfg``."""
    # Imported when a command runs, not for --help: orchestration.runtime loads Ray and every stage's config.
    from orchestration.runtime import apply_mlflow_env, resolve_ray_address
    if args.storage:
        cfg.run.storage = args.storage
    apply_mlflow_env(cfg.mlflow, args.mlflow_uri, args.mlflow_experiment)
    if hasattr(args, "ray_address"):  # `marepo run`: the driver joins a cluster whenever there is one
        cfg.ray.address = resolve_ray_address(args.ray_address, cfg.ray.address)


def add_address_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--address", default=None,
                        help="the cluster's Jobs API (dashboard) address, e.g. http://HOST:8265 (default: "
                             f"$RAY_API_SERVER_ADDRESS, else $RAY_ADDRESS, else {DEFAULT_JOBS_ADDRESS})")


def jobs_address(flag: str | None, preset: str = "") -> str:
    """The Jobs API address, as Ray's own job CLI picks it: ``--address`` > ``RAY_API_SERVER_ADDRESS`` >
    ``RAY_ADDRESS`` > the preset's ``ray.address`` (``submit`` only) > the local default."""
    for value in (flag, os.environ.get("RAY_API_SERVER_ADDRESS"), os.environ.get("RAY_ADDRESS"), preset):
        if value and value.strip():
            return value.strip()
    return DEFAULT_JOBS_ADDRESS
