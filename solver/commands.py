"""Sub-commands of ``chute`` (see ``solver/cli.py``). Filled in by the issue that owns them."""

from __future__ import annotations

__all__ = ["register"]


def register(subparsers) -> None:
    """Add this module's sub-commands to the ``chute`` parser (none yet)."""
