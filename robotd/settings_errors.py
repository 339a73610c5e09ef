"""How a bad setting of robotd's is said (robotd.settings): the key, the value given and
where it was given (the TOML file, the ROBOTD_ variable, which wins, or load_settings'
arguments), one line for every bad setting; an unknown key with the closest known one."""

from __future__ import annotations

import difflib
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from pydantic_core import ErrorDetails


class Sources:
    """Where a setting's value came from, to name it in an error: the ROBOTD_ variable
    (which wins), the TOML file, or load_settings' arguments."""

    def __init__(
        self, prefix: str, toml_file: Path | None, toml: dict[str, Any], given: dict[str, Any]
    ):
        self.toml_file, self.toml, self.given = toml_file, toml, given
        self.env = {
            name: tuple(name[len(prefix) :].lower().split("__"))
            for name in sorted(os.environ)
            if name.upper().startswith(prefix)
        }

    def of(self, loc: tuple[int | str, ...]) -> str:
        """Who gave the value at `loc`; for a section's own check (loc a section), each
        that gave any of it."""
        path = tuple(str(p) for p in loc if isinstance(p, str))  # list items: the list's
        setting = [n for n, p in self.env.items() if path[: len(p)] == p]
        if setting:  # the environment wins over the file
            return _in_env(setting)
        inside = [n for n, p in self.env.items() if p[: len(path)] == path]
        said = [str(self.toml_file)] if self.toml_file and _holds(self.toml, path) else []
        said += ["arguments"] if _holds(self.given, path) else []
        said += [_in_env(inside)] if inside else []
        return " and ".join(said) or "defaults"


def _in_env(names: list[str]) -> str:
    return f"{', '.join(names)} in the environment"


def _holds(tree: dict[str, Any], path: tuple[str, ...]) -> bool:
    node: Any = tree
    for part in path:
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


# An unknown key is a typo, or a key of a newer robotd's that a rollback refuses (a lab's
# file should set only what it changes: docs/robotd.md "Settings").
UNKNOWN = "unknown key (a typo, or a setting of a newer robotd?)"


def closest(key: str, known: Iterable[str]) -> str | None:
    """The known key closest to `key`, where one is close (difflib's ratio at least 0.6)."""
    close = difflib.get_close_matches(key, list(known), n=1)
    return close[0] if close else None


def unknown_key(key: str, known: Iterable[str], shown: str = "") -> str:
    """`key`'s refusal (UNKNOWN), naming the closest of `known` where one is close, as
    `shown` puts it in front of that name (a section's "sweep.")."""
    close = closest(key, known)
    return f"{UNKNOWN}; closest known key: {shown}{close}" if close else UNKNOWN


def known_keys(model: Any, loc: tuple[int | str, ...]) -> list[str]:
    """The keys the section at `loc` (a path of names from `model`, the settings) takes;
    none below a value that is no section."""
    for part in loc:
        fields = getattr(model, "model_fields", None)
        if fields is None or not isinstance(part, str) or part not in fields:
            return []
        model = fields[part].annotation
    return list(getattr(model, "model_fields", {}))


def describe(err: ValidationError, sources: Sources, model: Any) -> str:
    """Each bad setting with the value given and its source: one source said once in front,
    several each after its setting. `model` is the settings' class (an unknown key's
    closest known one is looked up in it)."""
    said = [(sources.of(e["loc"]), _error_line(e, model)) for e in err.errors()]
    origins = {origin for origin, _ in said}
    if len(origins) == 1:
        return f"invalid settings ({origins.pop()}): {'; '.join(line for _, line in said)}"
    return "invalid settings: " + "; ".join(f"{line} ({origin})" for origin, line in said)


def _error_line(e: ErrorDetails, model: Any) -> str:
    """One error: `sweep.frames = 'abc': Input should be a valid integer ...`. Our own
    validators' messages say the value themselves where it matters (and a section's is
    no value), and an unknown key's value is beside the point: those are not echoed."""
    key = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in e["loc"])
    key = key.removeprefix(".")
    if e["type"] == "extra_forbidden":
        section, name = e["loc"][:-1], str(e["loc"][-1])
        shown = "".join(f"{p}." for p in section if isinstance(p, str))
        return f"{key}: {unknown_key(name, known_keys(model, section), shown)}"
    if e["type"] == "value_error" and "error" in e.get("ctx", {}):
        return f"{key}: {e['ctx']['error']}"
    shown = "" if isinstance(e["input"], dict) else f" = {e['input']!r}"
    return f"{key}{shown}: {e['msg']}"
