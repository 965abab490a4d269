"""`marepo --help` lists every registered command, and every option with a default shows it."""

from __future__ import annotations

import argparse
import re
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


def _entry(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    """The help entry of one option, as `--help` prints it, on one line."""
    formatter = parser._get_formatter()
    formatter.add_argument(action)
    return " ".join(formatter.format_help().split())


def test_every_option_with_a_default_shows_it():
    checked = 0
    for path, sub in _subcommand_parsers(build_parser()):
        for action in sub._actions:
            if action.help in (None, argparse.SUPPRESS) or action.default in (None, argparse.SUPPRESS, False, []):
                continue
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            entry = _entry(sub, action)
            assert f"(default: {action.default})" in entry, \
                f"`marepo {' '.join(path)} --help`: {action.option_strings or action.dest} shows no default: {entry}"
            checked += 1
    assert checked >= 10  # the walk reached the sub-commands' options


def test_an_option_without_a_default_shows_none():
    """Required arguments and options whose absence means "not given" show no "(default: None)"."""
    checked = 0
    for path, sub in _subcommand_parsers(build_parser()):
        for action in sub._actions:
            if action.help not in (None, argparse.SUPPRESS) and (action.default is None or action.required):
                entry = _entry(sub, action)
                assert "(default: None)" not in entry, f"`marepo {' '.join(path)} --help`: {entry}"
                checked += 1
    assert checked >= 10


def test_help_texts_show_no_rest_markup():
    """Descriptions taken from module docstrings read as plain text: no ``x`` or :mod:`x`."""
    for path, sub in _subcommand_parsers(build_parser()):
        text = sub.format_help()
        assert "``" not in text and not re.search(r":[a-z]+:`", text), f"`marepo {' '.join(path)} --help`:\n{text}"
