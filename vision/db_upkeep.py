"""The keypoint database's upkeep, each an `offload db` command over the whole file: the
pruning flags or the features of every stored set computed again, the file compacted after
removals, and a backup taken while workers serve it. A prune or re-extraction stopped
midway (Ctrl-C, killed, a full disk) is resumed by running it again with the same settings:
the visits it wrote are skipped."""

from __future__ import annotations

import hashlib
import json
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from itertools import groupby
from pathlib import Path

import numpy as np

from robotd.errors import DatabaseError
from robotd.words import counted
from vision.config import VisionConfig
from vision.db_file import BUSY_TIMEOUT_S, backup, full_error, is_busy, is_full, wal_path
from vision.db_read import DbStats
from vision.db_store import StoreDB
from vision.extract import decode, extract
from vision.prune import keep_masks
from vision.visits import held, measure_headings, visit_records

# rounds of the visits learned (or replaced) while a pass ran: each is shorter than the
# last, so a worker would have to learn as fast as a visit is extracted to outrun them
_ROUNDS = 10

# What a prune or reextract run has done, kept in the meta table (key/value rows an older
# offload ignores, so the schema and its version stay as they are): COMMAND:settings, the
# settings of a run not finished, and COMMAND:visit:ID, each visit it wrote with them
# (`_stamps`: its stored time and keypoint counts), written in that visit's own transaction
# (so a visit is marked exactly when it is written whole). A run with the same settings
# skips the visits still stored as marked; the last transaction of a finished run deletes
# them, so a run after it does every visit again (as it must after an OpenCV upgrade,
# which extracts otherwise).
_COMMANDS = ("prune", "reextract")


@dataclass(frozen=True)
class _Visit:
    """A stored visit as read: a learn that replaces it stores another `created_at` (its id
    may be the same, SQLite reusing the largest rowid)."""

    visit_id: int
    created_at: float
    place: str
    visit: str

    @property
    def name(self) -> str:
        return f"{self.place}/{self.visit}"


class UpkeepDB(StoreDB):
    """A keypoint database's whole-file commands."""

    def prune(
        self,
        threshold: float = 0.35,
        step_deg: float = 10.0,
        say: Callable[[str], None] | None = None,
    ) -> DbStats:
        """Recompute every set's pruning flags: each visit's descriptors read and matched
        outside any write transaction (a worker goes on storing learns meanwhile), its
        flags written in a transaction of its own, where its descriptors are still those
        read. A visit removed meanwhile is skipped and said to `say`; one replaced (or
        learned) meanwhile is pruned as now stored. Raises DatabaseError where another
        process holds the write lock over BUSY_TIMEOUT_S (the visits written by then
        stay pruned: running it again with the same settings prunes only the visits
        left, saying to `say` how many it skipped)."""

        def one(v: _Visit) -> bool:
            rows = self._conn.execute(
                "SELECT id, heading_deg, descriptors FROM sets WHERE visit_id=?"
                " ORDER BY heading_deg",
                (v.visit_id,),
            ).fetchall()
            descs = [np.frombuffer(r[2], np.uint8).reshape(-1, 128) for r in rows]
            masks = keep_masks(descs, [r[1] for r in rows], threshold, step_deg)
            with self._tx():
                now = self._conn.execute(
                    "SELECT s.id, s.heading_deg, s.descriptors FROM sets s JOIN visits v"
                    " ON v.id=s.visit_id WHERE v.id=? AND v.created_at=? ORDER BY s.heading_deg",
                    (v.visit_id, v.created_at),
                ).fetchall()
                if now != rows:
                    return False
                for (set_id, _, _), m in zip(rows, masks, strict=True):
                    self._conn.execute(
                        "UPDATE sets SET keep=?, n_kept=? WHERE id=?",
                        (m.astype(np.uint8).tobytes(), int(m.sum()), set_id),
                    )
                self._mark("prune", v)
            return True

        def finished(done: set[tuple[int, float]]) -> bool:
            with self._tx():
                self._unmark("prune")
            return True

        settings = json.dumps({"threshold": threshold, "step_deg": step_deg}, sort_keys=True)
        done = self._resumed("prune", settings, "pruned", say)
        self._each_visit(one, "pruned", say, finished, done)
        return self.stats()

    def reextract(self, config: VisionConfig, say: Callable[[str], None] | None = None) -> DbStats:
        """Re-extract every set from its stored frame with `config`, and measure each
        visit's headings again. Each visit's frames are read, decoded, extracted, pruned
        and measured outside any write transaction (a worker goes on storing learns
        meanwhile), then written in a transaction of its own, where it is still the visit
        read: one removed meanwhile is skipped and said to `say`, one replaced (or
        learned) meanwhile re-extracted as now stored. The extraction settings are
        written last, once every visit is re-extracted, so a file where it was stopped
        (killed, or the lock held by another process over BUSY_TIMEOUT_S: DatabaseError)
        still names the old ones; running it again with the same `config` re-extracts
        only the visits left, saying to `say` how many it skipped and how many are left."""

        def one(v: _Visit) -> bool:
            rows = self._conn.execute(
                "SELECT s.id, s.heading_deg, f.data FROM sets s JOIN frames f ON f.set_id=s.id"
                " WHERE s.visit_id=? ORDER BY s.heading_deg",
                (v.visit_id,),
            ).fetchall()
            images = [decode(r[2], f"set {r[0]}") for r in rows]
            feats = [extract(img, config.extract) for img in images]
            headings = [r[1] for r in rows]
            masks = keep_masks(
                [f.descriptors for f in feats],
                headings,
                config.match.threshold,
                config.score.step_deg,
            )
            measured = camera = None
            if config.measures_turns:
                from vision.camera import estimate_hfov  # it imports vision.database

                loaders = [held(img) for img in images]
                records = visit_records(v.place, v.visit, headings, loaders, feats, masks)
                measured = measure_headings(records, config.votes.hfov_deg)
                camera = estimate_hfov(records, config.votes.hfov_deg)
            with self._tx():
                if self._set_ids(v) != [r[0] for r in rows]:
                    return False
                # measured from the old keypoints
                self._conn.execute("DELETE FROM measured_headings WHERE visit_id=?", (v.visit_id,))
                if measured is not None:
                    self._store_measured(v.visit_id, measured)
                    self._store_camera(v.visit_id, camera)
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
                self._mark("reextract", v)
            return True

        def finished(done: set[tuple[int, float]]) -> bool:
            with self._tx():
                if {(v.visit_id, v.created_at) for v in self._visits_now()} - done:
                    return False  # learned since the last round: another round
                self._conn.execute(
                    "INSERT OR REPLACE INTO meta VALUES ('extract_config', ?)",
                    (config.extract.model_dump_json(),),
                )
                self._unmark("reextract")
            return True

        # all that decides what a visit's re-extraction writes
        settings = json.dumps(
            {
                "extract": config.extract.model_dump(mode="json"),
                "threshold": config.match.threshold,
                "step_deg": config.score.step_deg,
                "hfov_deg": config.votes.hfov_deg if config.measures_turns else None,
            },
            sort_keys=True,
        )
        done = self._resumed("reextract", settings, "re-extracted", say)
        self._each_visit(one, "re-extracted", say, finished, done)
        return self.stats()

    def _resumed(
        self, command: str, settings: str, done_word: str, say: Callable[[str], None] | None
    ) -> set[tuple[int, float]]:
        """The visits (id, stored time) a run of `command` with these `settings` that did
        not finish wrote, as still stored: those to skip, said to `say` with how many are
        left. The marks of a run with other settings are dropped (said too: every visit is
        done again), and `settings` recorded for a run after this one to resume."""
        key = f"{command}:settings"
        with self._tx():
            row = self._conn.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
            marks, now = self._marks(command), self._stamps()
            visits = self._visits_now()
            if row is None or row[0] != settings:
                self._unmark(command)
                self._conn.execute("INSERT INTO meta VALUES (?, ?)", (key, settings))
        held = {v for v, stamp in marks.items() if now.get(v) == stamp}
        if row is None:
            return set()
        if row[0] != settings:
            if say is not None and held:
                say(
                    f"the run stopped before had other settings ({counted(len(held), 'visit')}"
                    f" {done_word} with them): all {len(visits)} are {done_word} with these"
                )
            return set()
        done = {(v.visit_id, v.created_at) for v in visits if v.visit_id in held}
        if say is not None:
            say(
                f"resuming the run stopped before (same settings): {len(done)} of"
                f" {counted(len(visits), 'visit')} {done_word} by it, skipped;"
                f" {len(visits) - len(done)} left"
            )
        return done

    def _marks(self, command: str) -> dict[int, str]:
        """visit id -> its stamp (`_stamps`) when `command`'s run wrote it."""
        prefix = f"{command}:visit:"
        rows = self._conn.execute(
            "SELECT key, value FROM meta WHERE substr(key, 1, ?)=?", (len(prefix), prefix)
        )
        return {int(k[len(prefix) :]): v for k, v in rows}

    def _stamps(self, visit_id: int | None = None) -> dict[int, str]:
        """visit id -> its stamp as now stored (every visit, or `visit_id`'s): its stored
        time and a digest of its sets' keypoint and kept counts, so that a visit another
        writer changed since it was marked (an older offload, which knows no marks) is not
        taken as done. The counts precede the blobs in a row: no blob is read."""
        where, args = ("WHERE v.id=?", (visit_id,)) if visit_id is not None else ("", ())
        rows = self._conn.execute(
            "SELECT v.id, v.created_at, s.n_keypoints, s.n_kept FROM visits v JOIN sets s"
            f" ON s.visit_id=v.id {where} ORDER BY v.id, s.heading_deg",
            args,
        )
        out = {}
        for vid, group in groupby(rows, key=lambda r: int(r[0])):
            sets = list(group)
            counts = " ".join(f"{r[2]},{r[3]}" for r in sets).encode()
            out[vid] = f"{sets[0][1]!r} {hashlib.blake2b(counts, digest_size=8).hexdigest()}"
        return out

    def _mark(self, command: str, v: _Visit) -> None:
        """Mark `v` written by `command`'s run, in the transaction writing it; the other
        command's mark goes (its keypoints or flags are not the ones that run wrote now)."""
        self._conn.executemany(
            "DELETE FROM meta WHERE key=?", [(f"{c}:visit:{v.visit_id}",) for c in _COMMANDS]
        )
        for vid, stamp in self._stamps(v.visit_id).items():
            self._conn.execute("INSERT INTO meta VALUES (?, ?)", (f"{command}:visit:{vid}", stamp))

    def _unmark(self, command: str) -> None:
        """Drop `command`'s run record and every visit's mark of it."""
        prefix = f"{command}:"
        self._conn.execute("DELETE FROM meta WHERE substr(key, 1, ?)=?", (len(prefix), prefix))

    def _each_visit(
        self,
        one: Callable[[_Visit], bool],
        done_word: str,
        say: Callable[[str], None] | None,
        last: Callable[[set[tuple[int, float]]], bool] | None = None,
        done: set[tuple[int, float]] | None = None,
    ) -> None:
        """`one` on every stored visit (False: it changed since it was read) but those
        `done` already (id, stored time), in rounds until none is left that was not done
        as now stored, then `last` (False: visits were learned since; another round)."""
        done = set() if done is None else set(done)
        for _ in range(_ROUNDS):
            todo = [v for v in self._visits_now() if (v.visit_id, v.created_at) not in done]
            for v in todo:
                if one(v):
                    done.add((v.visit_id, v.created_at))
                elif say is not None:
                    if v.name in {w.name for w in self._visits_now()}:
                        say(f"visit {v.name} was stored again meanwhile: {done_word} as now stored")
                    else:
                        say(f"visit {v.name} was removed meanwhile: skipped")
            if not todo and (last is None or last(done)):
                return
        raise DatabaseError(
            f"{self.path}: visits were learned faster than they were {done_word} ({_ROUNDS}"
            " rounds): the visits done stay so; run it again when fewer learns come"
        )

    def _visits_now(self) -> list[_Visit]:
        return [
            _Visit(*r)
            for r in self._conn.execute(
                "SELECT v.id, v.created_at, p.name, v.name FROM visits v"
                " JOIN places p ON p.id=v.place_id ORDER BY v.id"
            )
        ]

    def _set_ids(self, v: _Visit) -> list[int]:
        return [
            r[0]
            for r in self._conn.execute(
                "SELECT s.id FROM sets s JOIN visits v ON v.id=s.visit_id"
                " WHERE v.id=? AND v.created_at=? ORDER BY s.heading_deg",
                (v.visit_id, v.created_at),
            )
        ]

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
