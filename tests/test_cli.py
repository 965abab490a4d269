"""`marepo --help` lists every registered command, and every (sub)command's help shows defaults."""

from __future__ import annotations

import argparse
import subprocess
import sys

from orchestration.cli import COMMAND_MODULES, build_parser


def _subcommand_parsers(parser: argparse.ArgumentParser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield prefix + (name,), sub
                yield from _subcommand_parsers(sub, prefix + (name,))


def test_help_lists_every_registered_command():
    out = subprocess.run([sys.executable, "-m", "orchestration.cli", "--help"], capture_output=True, text=True,
                         check=True).stdout
    parser = build_parser()
    top = [path[0] for path, _ in _subcommand_parsers(parser) if len(path) == 1]
    assert len(top) >= len(COMMAND_MODULES)
    for name in top:
        assert f"    {name}" in out, f"`marepo --help` does not list {name}"


def test_every_option_with_a_default_shows_it():
    for path, sub in _subcommand_parsers(build_parser()):
        help_text = sub.format_help()
        for action in sub._actions:
            if action.help in (None, argparse.SUPPRESS) or action.default in (None, argparse.SUPPRESS, False, []):
                continue
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            assert "(default:" in help_text, f"`marepo {' '.join(path)} --help` shows no defaults"
