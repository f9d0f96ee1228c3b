"""Subcommands (to be filled in)."""
from __future__ import annotations


def register(group) -> None:
    """Add this module's subcommands to the `crplace` group."""
