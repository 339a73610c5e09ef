"""Placeholder until its owner fills it in: registers no commands yet."""

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add this group's subcommands to `sub`."""
