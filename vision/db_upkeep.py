"""The keypoint database's upkeep, each an `offload db` command over the whole file: the
pruning flags or the features of every stored set computed again, the file compacted after
removals, and a backup taken while workers serve it."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from robotd.errors import DatabaseError
from vision.config import VisionConfig
from vision.db_file import BUSY_TIMEOUT_S, backup, full_error, is_busy, is_full, wal_path
from vision.db_read import DbStats
from vision.db_store import StoreDB
from vision.extract import decode, extract
from vision.prune import keep_masks
from vision.visits import held, measure_headings, visit_records


class UpkeepDB(StoreDB):
    """A keypoint database's whole-file commands."""

    def prune(self, threshold: float = 0.35, step_deg: float = 10.0) -> DbStats:
        """Recompute every set's pruning flags (one transaction)."""
        with self._tx():
            for visit_id in [r[0] for r in self._conn.execute("SELECT id FROM visits")]:
                rows = self._conn.execute(
                    "SELECT id, heading_deg, descriptors FROM sets WHERE visit_id=?"
                    " ORDER BY heading_deg",
                    (visit_id,),
                ).fetchall()
                descs = [np.frombuffer(r[2], np.uint8).reshape(-1, 128) for r in rows]
                masks = keep_masks(descs, [r[1] for r in rows], threshold, step_deg)
                for (set_id, _, _), m in zip(rows, masks, strict=True):
                    self._conn.execute(
                        "UPDATE sets SET keep=?, n_kept=? WHERE id=?",
                        (m.astype(np.uint8).tobytes(), int(m.sum()), set_id),
                    )
        return self.stats()

    def reextract(self, config: VisionConfig) -> DbStats:
        """Re-extract every set from its stored frame with `config`, and measure each
        visit's headings again (one transaction)."""
        with self._tx():
            # measured from the old keypoints
            self._conn.execute("DELETE FROM measured_headings")
            visits = self._conn.execute(
                "SELECT v.id, p.name, v.name FROM visits v JOIN places p ON p.id=v.place_id"
            ).fetchall()
            for visit_id, place, visit in visits:
                rows = self._conn.execute(
                    "SELECT s.id, s.heading_deg, f.data FROM sets s JOIN frames f ON f.set_id=s.id"
                    " WHERE s.visit_id=? ORDER BY s.heading_deg",
                    (visit_id,),
                ).fetchall()
                images = [decode(r[2], f"set {r[0]}") for r in rows]
                feats = [extract(img, config.extract) for img in images]
                masks = keep_masks(
                    [f.descriptors for f in feats],
                    [r[1] for r in rows],
                    config.match.threshold,
                    config.score.step_deg,
                )
                if config.measures_turns:
                    from vision.camera import estimate_hfov  # it imports vision.database

                    headings = [r[1] for r in rows]
                    loaders = [held(img) for img in images]
                    records = visit_records(place, visit, headings, loaders, feats, masks)
                    self._store_measured(visit_id, measure_headings(records, config.votes.hfov_deg))
                    self._store_camera(visit_id, estimate_hfov(records, config.votes.hfov_deg))
                for r, f, m in zip(rows, feats, masks, strict=True):
                    self._conn.execute(
                        "UPDATE sets SET n_keypoints=?, n_kept=?, keypoints=?, descriptors=?,"
                        " keep=? WHERE id=?",
                        (
                            len(f),
                            int(m.sum()),
                            f.keypoints.tobytes(),
                            f.descriptors.tobytes(),
                            m.astype(np.uint8).tobytes(),
                            r[0],
                        ),
                    )
            self._conn.execute(
                "INSERT OR REPLACE INTO meta VALUES ('extract_config', ?)",
                (config.extract.model_dump_json(),),
            )
        return self.stats()

    def compact(self) -> tuple[int, int]:
        """Give the pages freed by removals back to the file system (VACUUM, then the
        write-ahead log checkpointed and truncated); a worker serving the file keeps
        reading it meanwhile. Returns the bytes on disk (file and log) before and after.
        Raises DatabaseError saying so where another process holds a read (or the write
        lock) for longer than BUSY_TIMEOUT_S: the file is then not compacted."""
        before = self._bytes_on_disk()
        # A reader's snapshot keeps the log from being checkpointed (the checkpoint says
        # busy, it does not raise): VACUUM would then only add a copy of the whole file to
        # the log, and the file would grow. So the log is checkpointed first.
        kept = "not compacted (later learns reuse its freed pages)"
        self._checkpoint(kept)
        try:
            self._conn.execute("VACUUM")
        except sqlite3.OperationalError as err:
            if is_full(err):  # VACUUM writes a whole copy of the file first
                raise full_error(self.path) from err
            if not is_busy(err):
                raise
            raise self._busy_error(kept) from err
        self._checkpoint(
            "compacted into its write-ahead log only (the file shrinks once the"
            " other process closes it)"
        )
        return before, self._bytes_on_disk()

    def backup(self, out: Path) -> None:
        """A copy of the file at `out` (a new file), taken while workers serve and learn
        into it (vision.db_file.backup); refused where the file is damaged, as an
        export is, so a backup is never a damaged one mistaken for good."""
        self.check_intact()
        try:
            backup(self._conn, out)
        except FileExistsError as err:
            raise DatabaseError(f"{out}: already exists (back up into a new file)") from err

    def _checkpoint(self, outcome: str) -> None:
        busy, _, _ = self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        if busy:
            raise self._busy_error(outcome)

    def _busy_error(self, outcome: str) -> DatabaseError:
        return DatabaseError(
            f"{self.path}: {outcome}: another process has it open (a read or a write held for"
            f" over {BUSY_TIMEOUT_S:g} s); {self._bytes_on_disk() / 1e6:.1f} MB on disk"
        )

    def _bytes_on_disk(self) -> int:
        files = (self.path, wal_path(self.path))
        return sum(f.stat().st_size for f in files if f.exists())
