"""``marepo config show``: print a preset fully resolved (defaults, inheritance and overrides)."""

from __future__ import annotations

import argparse
import sys

from marepo.config import dump_yaml


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """The config arguments shared by every command that runs a preset."""
    parser.add_argument("config", help="preset name (configs/<name>.yaml) or path to a YAML file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set train.epochs=3 (repeatable)")


def register(subparsers) -> None:
    from orchestration.cli import HelpFormatter
    parser = subparsers.add_parser("config", help="show a resolved config", formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = sub.add_parser("show", help="print the resolved config as YAML", formatter_class=HelpFormatter)
    add_config_args(show)
    show.set_defaults(func=_show)


def _show(args) -> int:
    from pipelines.config import load_config
    cfg = load_config(args.config, args.overrides)
    sys.stdout.write(dump_yaml(cfg))
    return 0
