"""The keypoint database's schema (vision.database): its migrations, in order, what each
added (to read an older file as it is, without migrating it), and what is said when a file
is migrated or is newer than this program. A file's PRAGMA user_version says how many
migrations it has had; a new one is appended, never edited."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import NamedTuple

# Each entry migrates from version i to i+1; PRAGMA user_version holds the version.
MIGRATIONS: tuple[str, ...] = (
    """
    CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
    CREATE TABLE places (id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE);
    CREATE TABLE visits (
        id INTEGER PRIMARY KEY,
        place_id INTEGER NOT NULL REFERENCES places(id) ON DELETE CASCADE,
        name TEXT NOT NULL,
        created_at REAL NOT NULL,
        UNIQUE (place_id, name));
    CREATE TABLE sets (
        id INTEGER PRIMARY KEY,
        visit_id INTEGER NOT NULL REFERENCES visits(id) ON DELETE CASCADE,
        heading_deg REAL NOT NULL,
        width INTEGER NOT NULL, height INTEGER NOT NULL,
        n_keypoints INTEGER NOT NULL, n_kept INTEGER NOT NULL,
        keypoints BLOB NOT NULL, descriptors BLOB NOT NULL, keep BLOB NOT NULL,
        UNIQUE (visit_id, heading_deg));
    CREATE TABLE frames (
        set_id INTEGER PRIMARY KEY REFERENCES sets(id) ON DELETE CASCADE,
        encoding TEXT NOT NULL, data BLOB NOT NULL);
    """,
    # each visit's headings measured from its frames (vision.turns) when it is written, so
    # a worker does not measure every visit again when it loads the database
    """
    CREATE TABLE measured_headings (
        visit_id INTEGER NOT NULL REFERENCES visits(id) ON DELETE CASCADE,
        hfov_deg REAL NOT NULL,
        method INTEGER NOT NULL,
        headings BLOB NOT NULL,
        PRIMARY KEY (visit_id, hfov_deg, method));
    """,
    # the area a place belongs to (an open-plan space of several places; NULL: none), so a
    # decision can be sure of the area where the places in it split the votes
    """
    ALTER TABLE places ADD COLUMN area TEXT;
    """,
    # the camera's field of view each visit's sweep measured (vision.camera; NULL: too few
    # steps), and whether its circle closed, so a worker can read the sweeps at the camera's
    """
    ALTER TABLE visits ADD COLUMN camera_hfov_deg REAL;
    ALTER TABLE visits ADD COLUMN camera_closed INTEGER;
    """,
)
SCHEMA_VERSION = len(MIGRATIONS)


class Added(NamedTuple):
    """What one migration added: columns of tables that were there (`columns`, each
    (table, column)) and tables (`tables`, their CREATE statements)."""

    columns: tuple[tuple[str, str], ...] = ()
    tables: tuple[str, ...] = ()


# Each migration's additions, by version as MIGRATIONS, for reading a file of an older
# version as it is (offload db stats, export, backup ... only read): a command that only
# reads must not migrate the file, since an older program, the one a lab rolls back to,
# then cannot open it. A new migration adds its entry here too (tests/vision/test_schema.py
# checks that an old file then reads with the current schema's columns).
ADDED: tuple[Added, ...] = (
    Added(),  # the first made every table a file of any version has
    Added(tables=(MIGRATIONS[1],)),
    Added(columns=(("places", "area"),)),
    Added(columns=(("visits", "camera_hfov_deg"), ("visits", "camera_closed"))),
)


def read_as_current(conn: sqlite3.Connection, version: int) -> None:
    """Show the connection's file, of schema `version`, as the current schema, without
    writing to it: temporary views over its tables with the columns added since as NULL
    (what a migrated file holds for the rows written before), and the tables made since,
    empty. SQLite looks up a name in the temp schema first, so every query reads them
    unchanged. The views live in the connection's memory; the file is not touched."""
    later = ADDED[version:]
    columns: dict[str, list[str]] = {}
    for table, name in (c for added in later for c in added.columns):
        columns.setdefault(table, []).append(name)
    for table, names in columns.items():
        nulls = ", ".join(f"NULL AS {name}" for name in names)
        conn.execute(f"CREATE TEMP VIEW {table} AS SELECT *, {nulls} FROM main.{table}")
    for added in later:
        for sql in added.tables:
            conn.executescript(sql.replace("CREATE TABLE", "CREATE TEMP TABLE"))


def backup_path(path: Path, version: int) -> Path:
    """Where the program that migrates `path` from schema `version` first keeps a copy of
    it as it was (vision.db_open): `places.sqlite.schema3.bak`, named after the old version,
    so the copy an older offload opens is found beside the file without a lab's backup."""
    return path.with_name(f"{path.name}.schema{version}.bak")


def upgraded(path: Path, old: int, new: int, *, found: bool = False) -> str:
    """What a program that migrated `path` from schema `old` to `new` says, once: a lab
    rolling back must know the older program cannot open the file now, where the copy of
    it as it was is kept (`backup_path`; `found`: one was there already, not overwritten),
    and how to go back."""
    kept = backup_path(path, old)
    when = (
        "there before this upgrade, not overwritten: it may be older"
        if found
        else "copied before the first step"
    )
    return (
        f"{path}: keypoint database upgraded from schema version {old} to {new}; an offload"
        f" of schema {old} cannot open it now. The file as it was is kept in {kept} ({when})."
        f" To roll back: stop its workers and put {kept} back as {path} (what was learned"
        f" since is lost), or `offload db export --db {path} --out DIR` with this offload,"
        " `offload db import DIR --db NEW` with the older one"
    )


def newer(path: Path, version: int) -> str:
    """The refusal of a file a newer program wrote, with both ways out: forward (that
    program) and back (what was kept before the upgrade, or an export read by this one)."""
    return (
        f"{path} has schema version {version}, newer than this program's {SCHEMA_VERSION}"
        " (a newer offload upgraded it): upgrade this program, or, to roll back, restore"
        " the backup taken before the upgrade (`offload db backup`), or export the file"
        f" with the newer offload (`offload db export --db {path} --out DIR`) and import"
        " that with this one (`offload db import DIR --db NEW`)"
    )
