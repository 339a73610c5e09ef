"""The keypoint database's schema (vision.database): its migrations, in order. A file's
PRAGMA user_version says how many it has had; a new one is appended, never edited."""

from __future__ import annotations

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
