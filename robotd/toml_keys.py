"""Which key a TOML file sets twice, for tomllib's "Cannot overwrite a value" error.

tomllib (Python 3.11) gives a duplicate key's position only, "(at line 5, column 10)", and
the position is where the second statement ends (the last line of a multi-line array). So
the key is read back from the file's lines: the nearest `key =` line or table header at or
above that line, under the table header above it. A line reader, not a TOML parser (a
multi-line string holding `x = y` lines can mislead it); where it finds no key it returns
None and the caller keeps tomllib's message.
"""

from __future__ import annotations

import re

_OVERWRITE = "Cannot overwrite a value"
_AT_LINE = re.compile(r"\(at line (\d+), column \d+\)$")
_PART = r"""(?:[A-Za-z0-9_-]+|"(?:[^"\\]|\\.)*"|'[^']*')"""
_KEY = rf"{_PART}(?:\s*\.\s*{_PART})*"
_ASSIGN = re.compile(rf"\s*({_KEY})\s*=")
_HEADER = re.compile(rf"\s*\[(\[?)\s*({_KEY})\s*\]")


def _parts(key: str) -> tuple[str, ...]:
    return tuple(p.strip("\"'") for p in re.findall(_PART, key))


def _where(table: tuple[str, ...]) -> str:
    return f"in [{'.'.join(table)}]" if table else "at the top level"


def duplicate_key(text: str, message: str) -> str | None:
    """What tomllib's "Cannot overwrite a value" `message` about the TOML `text` means:
    "line 4: key 'url' in [base] is set twice (first at line 2)", or a key or table below
    a value set before. None for any other message, or where no key is found at or above
    the line it names."""
    if not message.startswith(_OVERWRITE):
        return None
    lines = text.splitlines()
    at = _AT_LINE.search(message)
    end = int(at.group(1)) if at else len(lines)  # "(at end of document)"
    table: tuple[str, ...] = ()
    first: dict[tuple[str, ...], int] = {}  # full key -> the line it is first set on
    found: tuple[int, tuple[str, ...], tuple[str, ...] | None] | None = None
    for n, line in enumerate(lines[:end], start=1):
        if header := _HEADER.match(line):
            table = _parts(header.group(2))
            if header.group(1):  # [[x]]: a new element, none of its keys set yet
                first = {k: v for k, v in first.items() if k[: len(table)] != table}
            found = (n, table, None)
        elif assign := _ASSIGN.match(line):
            written = _parts(assign.group(1))
            found = (n, table, written)
            first.setdefault(table + written, n)
    if found is None:
        return None
    n, table, key = found
    full = table + (key or ())
    if key and first[full] < n:
        twice = f"is set twice (first at line {first[full]})"
        return f"line {n}: key {'.'.join(key)!r} {_where(table)} {twice}"
    # a value at a parent of the key (`a = 1`, then `a.b = 2`), or at the table itself
    # (`a = 1`, then `[a]`)
    upto = len(full) + (key is None)
    parent = next((full[:i] for i in range(1, upto) if full[:i] in first), None)
    if parent is None:
        return None
    set_at = f"{'.'.join(parent)!r}, a value set at line {first[parent]}"
    if key is None:
        return f"line {n}: table [{'.'.join(table)}] redefines {set_at}"
    return f"line {n}: key {'.'.join(key)!r} {_where(table)} goes below {set_at}"
