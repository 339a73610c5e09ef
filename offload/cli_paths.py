"""Where an `offload` command will write: checked before a long run, not after it."""

from __future__ import annotations

import tempfile
from pathlib import Path

from robotd.errors import ConfigError


def check_writable(flag: str, dest: Path, folder: Path) -> None:
    """ConfigError naming `flag` and `dest` unless files can be made in `folder` (or,
    where it is not there yet, in the nearest folder above it, where it will be made).
    The commands write beside their result and rename it into place, so without this a
    refusal would name their hidden staging file instead of what the user gave."""
    above = folder
    while not above.exists() and above != above.parent:
        above = above.parent
    if not above.is_dir():
        raise ConfigError(f"{flag} {dest}: {above} is a file, not a folder")
    try:  # a real write: permissions, a read-only file system, root's as anyone's
        with tempfile.NamedTemporaryFile(dir=above, prefix=".offload-check-"):
            pass
    except OSError as err:
        raise ConfigError(f"{flag} {dest}: cannot write into {above} ({err.strerror})") from err
