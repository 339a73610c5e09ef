"""The keypoint database's read side: the sets the localiser scores against
(vision.session), with the headings measured for them and their stored frames; the places,
visits, areas and cameras it holds; its extraction settings, and the refusal of a
configuration that extracts otherwise (`extract_mismatch`); the statistics of
`offload db stats`."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from itertools import groupby
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from robotd.errors import DatabaseError
from vision.config import NORMALISE_KEYS, PRESETS, ExtractConfig, VisionConfig, preset
from vision.db_open import OpenDB
from vision.extract import decode
from vision.hnsw_file import graph_path
from vision.visits import SetRecord


def extract_mismatch(path: Path, stored: ExtractConfig, config: VisionConfig) -> str:
    """Why `path`, extracted with `stored`, cannot take or serve `config`: the settings
    that differ, and a configuration that extracts as the file was (a preset, if one does),
    for every command that refuses such a file to say alike."""
    keys = [
        k
        for k in ExtractConfig.model_fields
        if k not in NORMALISE_KEYS and getattr(stored, k) != getattr(config.extract, k)
    ]
    diff = ", ".join(
        f"extract.{k} is {getattr(stored, k)!r} there, {getattr(config.extract, k)!r} in "
        f"{config.name}"
        for k in keys
    )
    same = [name for name in PRESETS if preset(name).extract.matches(stored)]
    spec = (
        same[0]
        if same
        else config.name + "".join(f"+extract.{k}={getattr(stored, k)}" for k in keys)
    )
    which = (
        "no preset extracts"
        if not same
        else f"presets {' and '.join(same)} extract"
        if len(same) > 1
        else f"preset {same[0]} extracts"
    )
    return (
        f"{path} was extracted with other settings than configuration {config.name!r}: {diff};"
        f" {which} as the file was: use --config {spec}, or re-extract the file with "
        f"`offload db reextract --db {path} --config {config.name}`, or use another file"
    )


class DbStats(BaseModel):
    places: int
    visits: int
    sets: int
    keypoints: int
    keypoints_pruned: int
    bytes: int
    # visits whose headings this program measured when they were written (the rest are
    # measured at every load: `offload db reextract` stores them)
    visits_measured: int = 0
    # place -> area, for the places that belong to one
    areas: dict[str, str] = {}
    # place -> its visits' names (what `offload db remove` takes)
    place_visits: dict[str, list[str]] = {}
    extract_config: dict[str, object] | None = None


class ReadDB(OpenDB):
    """The queries of a keypoint database; none of them writes."""

    def places(self) -> list[str]:
        return [r[0] for r in self._conn.execute("SELECT name FROM places ORDER BY name")]

    def visits(self) -> list[tuple[str, str]]:
        return [
            (r[0], r[1])
            for r in self._conn.execute(
                "SELECT p.name, v.name FROM visits v JOIN places p ON p.id=v.place_id"
                " ORDER BY p.name, v.name"
            )
        ]

    def visit_keypoints(self, pruned: bool) -> dict[tuple[str, str], int]:
        """Each visit's keypoints, those pruning keeps where `pruned`: the rows a model of
        the database holds for it (vision.session), counted without reading a descriptor."""
        count = "sum(s.n_kept)" if pruned else "sum(s.n_keypoints)"
        rows = self._conn.execute(
            f"SELECT p.name, v.name, {count} FROM sets s JOIN visits v ON v.id=s.visit_id"
            " JOIN places p ON p.id=v.place_id GROUP BY v.id"
        )
        return {(r[0], r[1]): int(r[2]) for r in rows}

    def cameras(self) -> list[tuple[str, str, float, bool]]:
        """(place, visit, field of view, closed) of every visit whose sweep measured its
        camera's field of view when it was written (vision.camera)."""
        return [
            (r[0], r[1], float(r[2]), bool(r[3]))
            for r in self._conn.execute(
                "SELECT p.name, v.name, v.camera_hfov_deg, v.camera_closed FROM visits v"
                " JOIN places p ON p.id=v.place_id WHERE v.camera_hfov_deg IS NOT NULL"
                " ORDER BY p.name, v.name"
            )
        ]

    def areas(self) -> dict[str, str]:
        """place -> area, for the places that belong to one."""
        rows = self._conn.execute("SELECT name, area FROM places WHERE area IS NOT NULL")
        return {r[0]: r[1] for r in rows}

    def extract_config(self) -> ExtractConfig | None:
        row = self._conn.execute("SELECT value FROM meta WHERE key='extract_config'").fetchone()
        return None if row is None else ExtractConfig.model_validate_json(row[0])

    def check_extracted(self, config: VisionConfig) -> ExtractConfig | None:
        """The file's extraction settings (None for a file without features yet); raises
        DatabaseError (`extract_mismatch`) where they are not how `config` extracts, for
        every command that stores or matches features to refuse alike."""
        stored = self.extract_config()
        if stored is not None and not stored.matches(config.extract):
            raise DatabaseError(extract_mismatch(self.path, stored, config))
        return stored

    def sets(self, hfov_deg: float | None = None) -> list[SetRecord]:
        """Every set in (place, visit, heading) order; with `hfov_deg`, each carries the
        heading measured for that field of view where the database holds it (measured by
        this program's vision.turns METHOD, for every set of the visit)."""
        rows = self._conn.execute(
            "SELECT p.name, v.name, s.heading_deg, s.keypoints, s.descriptors, s.keep,"
            " s.width, s.height, s.id, s.visit_id"
            " FROM sets s JOIN visits v ON v.id=s.visit_id JOIN places p ON p.id=v.place_id"
            " ORDER BY p.name, v.name, s.heading_deg"
        ).fetchall()
        measured = {} if hfov_deg is None else self._measured(hfov_deg)
        out: list[SetRecord] = []
        # the rows of a visit are consecutive, in heading order like its stored headings
        for visit_id, group in groupby(rows, key=lambda r: r[9]):
            visit = list(group)
            m = measured.get(visit_id)
            if m is not None and m.size != len(visit):
                m = None
            out.extend(
                SetRecord(
                    r[0],
                    r[1],
                    float(r[2]),
                    np.frombuffer(r[3], np.float32).reshape(-1, 6),
                    np.frombuffer(r[4], np.uint8).reshape(-1, 128),
                    np.frombuffer(r[5], np.uint8).astype(bool),
                    int(r[6]),
                    int(r[7]),
                    partial(self._set_image, int(r[8])),
                    None if m is None else float(m[k]),
                )
                for k, r in enumerate(visit)
            )
        return out

    def _measured(self, hfov_deg: float) -> dict[int, np.ndarray]:
        from vision.turns import METHOD

        return {
            r[0]: np.frombuffer(r[1], np.float64)
            for r in self._conn.execute(
                "SELECT visit_id, headings FROM measured_headings WHERE hfov_deg=? AND method=?",
                (hfov_deg, METHOD),
            )
        }

    def _set_image(self, set_id: int) -> np.ndarray | None:
        """A set's stored frame, decoded (None if the database no longer holds it)."""
        row = self._conn.execute("SELECT data FROM frames WHERE set_id=?", (set_id,)).fetchone()
        return None if row is None else decode(bytes(row[0]), f"{self.path} set {set_id}")

    def visit_headings(self) -> list[tuple[str, str, list[float]]]:
        """(place, visit, its sets' headings in order) of every visit."""
        rows = self._conn.execute(
            "SELECT p.name, v.name, s.heading_deg FROM sets s JOIN visits v ON v.id=s.visit_id"
            " JOIN places p ON p.id=v.place_id ORDER BY p.name, v.name, s.heading_deg"
        )
        return [
            (place, visit, [r[2] for r in group])
            for (place, visit), group in groupby(rows, key=lambda r: (r[0], r[1]))
        ]

    def visit_frames(self, place: str, visit: str) -> list[bytes]:
        """The stored images of one visit, in heading order, as they were sent."""
        rows = self._conn.execute(
            "SELECT f.data FROM frames f JOIN sets s ON s.id=f.set_id JOIN visits v"
            " ON v.id=s.visit_id JOIN places p ON p.id=v.place_id WHERE p.name=? AND v.name=?"
            " ORDER BY s.heading_deg",
            (place, visit),
        )
        return [bytes(r[0]) for r in rows]

    def frame(self, place: str, visit: str, heading_deg: float) -> bytes:
        row = self._conn.execute(
            "SELECT f.data FROM frames f JOIN sets s ON s.id=f.set_id JOIN visits v"
            " ON v.id=s.visit_id JOIN places p ON p.id=v.place_id WHERE p.name=? AND v.name=?"
            " AND abs(s.heading_deg - ?) < 1e-6",
            (place, visit, heading_deg),
        ).fetchone()
        if row is None:
            raise DatabaseError(f"no frame {place}/{visit} at {heading_deg:g} deg in {self.path}")
        return bytes(row[0])

    def stats(self) -> DbStats:
        from vision.turns import METHOD

        c = self._conn
        one: Callable[[str], int] = lambda sql: c.execute(sql).fetchone()[0] or 0  # noqa: E731
        cfg = self.extract_config()
        # the database's own files (its -wal, -shm), not the search graph file beside it,
        # which stats reports apart (offload.cli_db)
        graph = graph_path(self.path).name
        size = sum(
            p.stat().st_size
            for p in self.path.parent.glob(self.path.name + "*")
            if not p.name.startswith(graph)
        )
        return DbStats(
            places=one("SELECT count(*) FROM places"),
            visits=one("SELECT count(*) FROM visits"),
            sets=one("SELECT count(*) FROM sets"),
            keypoints=one("SELECT sum(n_keypoints) FROM sets"),
            keypoints_pruned=one("SELECT sum(n_kept) FROM sets"),
            bytes=size,
            visits_measured=one(
                f"SELECT count(DISTINCT visit_id) FROM measured_headings WHERE method={METHOD:d}"
            ),
            areas=self.areas(),
            place_visits={
                p: [v for _, v in group] for p, group in groupby(self.visits(), key=lambda k: k[0])
            },
            extract_config=None if cfg is None else cfg.model_dump(),
        )
