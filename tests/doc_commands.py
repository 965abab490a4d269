"""The ``marepo ...`` examples of README.md, docs/*.md and every ``--help`` text, as argument lists.

An example is taken from a code block line (``\\`` continuations joined, ``# comment`` cut) or from an
inline code span that gives at least one argument. Its notation is expanded the way a reader would:
``[--json]`` is included, ``a|b X|c X`` gives one command per alternative, and the placeholders of
:data:`PLACEHOLDERS` become concrete values. ``--help`` texts give their ``e.g. --set KEY=VALUE``
examples as ``marepo config show demo --set KEY=VALUE``.
"""

from __future__ import annotations

import argparse
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))

# Placeholders of the docs and what a test stands in for them: paths relative to the test's folder, which
# holds the demo preset's dataset at data/demo (also as the train split of a Map-free extraction root at
# data/mapfree), a DSAC*-layout dataset at data/dsac and a run at runs/demo.
PLACEHOLDERS = {
    "PATH": "data/mapfree", "DATASET": "data/demo", "LOCAL_DIR": "data/demo", "RUN": "runs/demo",
    # The real datasets are not shipped: the tiny worlds in their layouts stand in for them.
    "/data/mapfree/train": "data/mapfree/train", "/data/mapfree": "data/mapfree", "/data/ace/datasets": "data/dsac",
    "DIR": "out", "HEAD.pt": "head.pt", "REG.pt": "regressor.pt", "F": "100", "ID": "raysubmit_0",
    "...": "http://127.0.0.1:8265",
    # `marepo synth --help`'s two forms.
    "CONFIG": "configs/demo.yaml", "synth.k=v": "synth.seed=0", "L": "mapfree", "N": "2", "S": "0",
    "WxH": "120x160",
}

_SPAN = re.compile(r"`(?:\.venv/bin/)?marepo ([^`]+)`")
_LINE = re.compile(r"(?:^|\s)(?:\S*/)?marepo ((?:--|[a-z]).*)")
# `a|b X|c X`: the alternatives after the first may take an upper-case argument.
_ALTERNATIVES = re.compile(r"\S+(?:\|\S+(?: [A-Z]+)?)+")
_HELP_SET = re.compile(r"e\.g\.\s+--set\s+(\S+=[^\s)]+)")


@dataclass(frozen=True)
class Example:
    source: str       # where it was found: a file name or `marepo ... --help`
    text: str         # as written
    argv: tuple[str, ...]  # after the expansion of its notation


def _code_lines(text: str) -> list[str]:
    """Lines of fenced code blocks, continuations joined, comments cut."""
    lines, inside, pending = [], False, ""
    for line in text.splitlines():
        if line.strip().startswith("```"):
            inside = not inside
            continue
        if not inside:
            continue
        line = pending + line.split(" #")[0].strip()
        pending = line[:-1] + " " if line.endswith("\\") else ""
        if not pending:
            lines.append(line)
    return lines


def _expand(text: str) -> list[list[str]]:
    """``text`` (after ``marepo ``) as argument lists: one per alternative, brackets dropped, placeholders
    substituted."""
    match = _ALTERNATIVES.search(text)
    if match:
        return [argv for alt in match.group(0).split("|")
                for argv in _expand(text[:match.start()] + alt + text[match.end():])]
    return [[PLACEHOLDERS.get(token, token) for token in shlex.split(text.replace("[", " ").replace("]", " "))]]


def _is_command(argv: list[str], parser: argparse.ArgumentParser) -> bool:
    """Does ``argv`` start with a sub-command (``marepo-scale`` and prose are not examples)?"""
    return bool(argv) and (argv[0] in ("--help", "-h") or argv[0] in _commands(parser))


def _commands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def doc_examples(parser: argparse.ArgumentParser) -> list[Example]:
    """Every example of the docs; inline spans only where they give arguments (`marepo run` is a name)."""
    found = []
    for path in DOC_FILES:
        text = path.read_text()
        candidates = [m.group(1) for line in _code_lines(text) for m in [_LINE.search(line)] if m]
        candidates += _spans(text, parser)
        found += [Example(path.name, words, tuple(argv)) for words in candidates for argv in _expand(words)
                  if _is_command(argv, parser)]
    return found


def _spans(text: str, parser: argparse.ArgumentParser) -> list[str]:
    """The inline ``marepo ...`` spans of ``text`` that give arguments (`marepo run` alone is a name)."""
    spans = [" ".join(span.group(1).split()) for span in _SPAN.finditer(text)]
    return [words for words in spans if len(words.split()) > len(_command_path(words.split(), parser))]


def _command_path(words: list[str], parser: argparse.ArgumentParser) -> list[str]:
    """The leading words of ``words`` that name (sub-)commands."""
    path = []
    for word in words:
        commands = _commands(parser)
        if word not in commands:
            break
        path.append(word)
        parser = commands[word]
    return path


def help_parsers(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """``(command path, parser)`` for the top parser and every (nested) sub-command."""
    yield prefix, parser
    for name, sub in _commands(parser).items():
        yield from help_parsers(sub, prefix + (name,))


def help_examples(parser: argparse.ArgumentParser) -> list[Example]:
    """The ``--help`` texts' ``e.g. --set KEY=VALUE`` examples, each applied to the demo preset, and every
    ``marepo ...`` example a help text gives."""
    found = []
    for path, sub in help_parsers(parser):
        source = " ".join(("marepo", *path, "--help"))
        text = sub.format_help()
        for item in _HELP_SET.findall(text):
            found.append(Example(source, item, ("config", "show", "demo", "--set", item)))
        found += [Example(source, words, tuple(argv)) for words in _spans(text, parser)
                  for argv in _expand(words) if _is_command(argv, parser)]
    return found
