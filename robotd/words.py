"""Counts and lists in the words robotctl, robotd and offload print."""

from __future__ import annotations

from collections.abc import Sequence


def counted(n: int, word: str, plural: str = "") -> str:
    """`n` and `word` in the plural (`plural`, else word + "s") where n is not 1: "1 place",
    "2 places", "0 places", "3 tries"."""
    return f"{n} {word if n == 1 else plural or word + 's'}"


def listed(names: Sequence[str], most: int) -> str:
    """The first `most` of `names`, comma-separated, and how many more: "a, b and 3 more"."""
    shown = ", ".join(names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")
