"""``marepo config show``: print a preset fully resolved (defaults, inheritance and overrides)."""

from __future__ import annotations

import sys

from marepo.config import dump_yaml
from orchestration.cli_args import HelpFormatter, add_config_args


def register(subparsers) -> None:
    parser = subparsers.add_parser("config", help="show a resolved config", formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = sub.add_parser("show", help="print the resolved config as YAML", formatter_class=HelpFormatter)
    add_config_args(show)
    show.set_defaults(func=_show)


def _show(args) -> int:
    # Imported when the command runs, not for --help: pipelines.config loads every stage (torch).
    from pipelines.config import load_config
    cfg = load_config(args.config, args.overrides)
    sys.stdout.write(dump_yaml(cfg))
    return 0
