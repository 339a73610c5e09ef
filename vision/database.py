"""The keypoint database: one SQLite file (WAL), schema versioned with migrations.

places -> visits (one stored sweep each) -> sets (place, visit, heading) holding the
keypoints (float32 N x 6: x, y, size, angle, response, octave), their uint8 descriptors,
the pruning flag per keypoint, and the source frame (JPEG/PNG bytes) so that features can
be re-extracted with other settings. Every write is one transaction: a visit is stored
whole or not at all.

`KeypointDB` is built in layers, one module each, every one using only those below it:
vision.db_open (the file opened, migrated, its transactions), vision.db_read (the queries
scoring and the commands read), vision.db_edit (areas, removals), vision.db_store (learns
and imports), vision.db_upkeep (prune, reextract, compact, backup). Import it, and the
models its methods return, from here.
"""

from __future__ import annotations

from vision.db_read import DbStats, extract_mismatch
from vision.db_store import VisitInfo
from vision.db_upkeep import UpkeepDB

__all__ = ["DbStats", "KeypointDB", "VisitInfo", "extract_mismatch"]


class KeypointDB(UpkeepDB):
    """The keypoint database in one SQLite file. A context manager.

    Opened read-only where the file or its folder cannot be written (a read-only mount),
    or where asked (`read_only`: the commands that only read): the reading commands work,
    a file of an older schema is read without being migrated, a write is refused naming
    the file. Every error is a DatabaseError naming the file and what is wrong (another
    process's lock a DatabaseBusyError); damage SQLite finds in the file, at whichever
    statement or row, is `vision.db_file.damaged_error` (what SQLite said, and to restore
    the file or move it aside). Damage in pages a command does not read goes unseen
    unless it calls `check_intact`."""
