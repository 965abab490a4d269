"""CLI sub-commands; see :mod:`orchestration.cli`."""
