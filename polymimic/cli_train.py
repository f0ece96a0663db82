"""Training and evaluation subcommands (stage 1-3 and the shared evaluator)."""

from __future__ import annotations


def add_commands(sub) -> None:
    """Register `train ...` and `eval`; filled in as the stages land."""
    return None
