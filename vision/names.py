"""The one rule for place and visit names, for every way a name comes in.

A name becomes a folder of a dataset (DATASET/<place>/<visit>/, `offload db export` and
`offload db import`) and travels in a learn's frames (offload.protocol), so one rule holds
for all of them: a name taught is a name that can be exported. ASCII letters and digits
with '_', '-' and '.', the first a letter or digit, is a folder name on every file system
(no space, separator, dot-folder or letter a file system folds or normalises). No heavy
imports: robotd checks a learn's place name with `check_name` before the robot turns.
"""

from __future__ import annotations

import re

MAX_NAME_CHARS = 128
NAME_RE = re.compile(rf"[A-Za-z0-9][A-Za-z0-9_.\-]{{0,{MAX_NAME_CHARS - 1}}}")
NAME_RULE = (
    f"1-{MAX_NAME_CHARS} ASCII letters, digits, '_', '-' or '.', the first a letter or digit"
)


def is_name(name: str) -> bool:
    """Whether `name` follows the rule (fullmatch: a trailing newline is not allowed)."""
    return NAME_RE.fullmatch(name) is not None


def check_name(name: str, what: str = "name") -> str:
    """`name`, if it follows the rule; else ValueError naming it and the rule (`what` says
    which name: "place", "visit")."""
    if not is_name(name):
        raise ValueError(f"bad {what} name {name!r}: {NAME_RULE}")
    return name


# An area (an open-plan space, `offload db area`) is a name for people, not a folder: words
# with spaces, shown in robotctl's line a frame and kept in a dataset's JSON, so one line.
AREA_RULE = (
    f"1-{MAX_NAME_CHARS} printable characters (spaces between words: 'ground floor'), no "
    "line break or tab, none at either end"
)


def is_area_name(area: str) -> bool:
    """Whether `area` follows AREA_RULE."""
    return 0 < len(area) <= MAX_NAME_CHARS and area.isprintable() and area == area.strip()
