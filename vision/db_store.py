"""Storing sweeps in the keypoint database: a learn's visit or an import's, extracted,
pruned and measured beforehand (vision.visits), all of a write in one transaction; what an
import would be refused checked before it extracts anything; and headings measured at
another field of view stored, so that later loads do not measure them again."""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from itertools import groupby
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel

from robotd.errors import DatabaseError
from robotd.words import listed
from vision.config import VisionConfig, preset
from vision.dataset import frame_encoding
from vision.db_edit import EditDB
from vision.db_file import BUSY_TIMEOUT_S
from vision.visits import MeasuredHeadings, PreparedVisit, prepare_visit

if TYPE_CHECKING:  # vision.camera imports vision.database: imported where it is used
    from vision.camera import FovEstimate


class VisitInfo(BaseModel):
    place: str
    visit: str
    sets: int
    keypoints: int
    keypoints_pruned: int
    # the camera's field of view measured from the sweep (vision.camera), and the one the
    # configuration assumes: a lab's camera is told to the worker by `votes.hfov_deg`
    camera_hfov_deg: float | None = None
    camera_hfov_closed: bool | None = None
    assumed_hfov_deg: float | None = None
    camera_differs: bool = False  # by more than a sweep's measurement can be off


def _in(area: str | None) -> str:
    return "in no area" if area is None else f'in "{area}"'


class StoreDB(EditDB):
    """A keypoint database that stores visits."""

    def add_visit(
        self,
        place: str,
        visit: str,
        frames: Sequence[tuple[float, bytes]],
        config: VisionConfig | None = None,
        replace: bool = False,
    ) -> VisitInfo:
        """Extract, prune and store one sweep in one transaction (default configuration
        unless `config` is given)."""
        cfg = config or preset("default")
        return self.write_visits([prepare_visit(place, visit, frames, cfg)], cfg, replace)[0]

    def write_visits(
        self,
        visits: Iterable[PreparedVisit],
        config: VisionConfig,
        replace: bool = False,
        areas: dict[str, str] | None = None,
        wait_s: float = BUSY_TIMEOUT_S,
        move_areas: bool = False,
    ) -> list[VisitInfo]:
        """Store prepared visits and the `areas` (place -> area) of their places, all in
        one transaction (all or nothing), waiting up to `wait_s` for another process's
        write lock (DatabaseError after); `areas` that would move a place already stored
        to another area (`area_moves`) are refused, nothing written, unless `move_areas`."""
        infos = []
        with self._tx(wait_s):
            self._check_extract_config(config)
            self.check_area_moves(areas or {}, move_areas)
            for pv in visits:
                infos.append(self._insert_visit(pv, replace))
            for area in sorted(set((areas or {}).values())):
                self._set_area(area, [p for p, a in (areas or {}).items() if a == area])
        return infos

    def _check_extract_config(self, config: VisionConfig) -> None:
        if self.check_extracted(config) is None:
            self._conn.execute(
                "INSERT INTO meta VALUES ('extract_config', ?)",
                (config.extract.model_dump_json(),),
            )

    def area_moves(self, areas: dict[str, str]) -> list[tuple[str, str | None, str]]:
        """(place, its area here or None, the area `areas` gives it) for each place already
        stored that `areas` (place -> area) would put in another area, by place."""
        here, stored = self.areas(), set(self.places())
        return [
            (p, here.get(p), a)
            for p, a in sorted(areas.items())
            if p in stored and here.get(p) != a
        ]

    def check_area_moves(self, areas: dict[str, str], move_areas: bool = False) -> None:
        """Refuse, unless `move_areas`, `areas` (place -> area, an import's) that would move
        a place already stored to another area (`area_moves`), naming each. Raises
        DatabaseError."""
        moves = [] if move_areas else self.area_moves(areas)
        if not moves:
            return
        said = listed([f'{p} ({_in(old)} here, "{new}" in the import)' for p, old, new in moves], 5)
        what, them = ("a place", "it") if len(moves) == 1 else (f"{len(moves)} places", "them")
        raise DatabaseError(
            f"the import would move {what} already stored in {self.path} to another area:"
            f" {said}; nothing was written: import with --move-areas to move {them}, or take"
            f" {them} out of the import's dataset.json `areas` (a place of another lab's that is"
            " another room: rename its folder in the dataset)"
        )

    def shared_places(
        self, visits: Sequence[tuple[str, str]]
    ) -> dict[str, tuple[list[str], list[str]]]:
        """place -> (its visits among `visits`, its stored visits they leave beside them) for
        each place already stored that `visits` (place, visit) would add visits to, keeping
        some of its own: another lab's place of the same name may be another room. A place
        whose every stored visit `visits` replace is not one."""
        stored: dict[str, list[str]] = {}
        for p, v in self.visits():
            stored.setdefault(p, []).append(v)
        coming: dict[str, list[str]] = {}
        for p, v in sorted(set(visits)):
            coming.setdefault(p, []).append(v)
        out = {}
        for p, new in coming.items():
            beside = [v for v in stored.get(p, []) if v not in new]
            if beside:
                out[p] = (new, beside)
        return out

    def check_import(
        self, config: VisionConfig, visits: Sequence[tuple[str, str]], replace: bool
    ) -> None:
        """Refuse before anything is extracted what `write_visits` of these (place, visit)
        would refuse after, or should not write into: a damaged file (`check_intact`),
        another extraction, visits already stored (unless `replace`), a file read-only or
        locked by another process (the import's areas: `check_area_moves`). Raises
        DatabaseError."""
        self.check_intact()
        self.check_extracted(config)
        taken = [f"{p}/{v}" for p, v in sorted(set(visits) & set(self.visits()))]
        if taken and not replace:
            if len(taken) == 1:
                what, them = f"visit {taken[0]} is", "it"
            else:
                what, them = f"{len(taken)} visits ({listed(taken, 5)}) are", "them"
            names = " ".join(taken) if len(taken) <= 5 else "PLACE/VISIT ..."
            raise DatabaseError(
                f"{what} already in {self.path}: import with --replace to replace {them}, or "
                f"`offload db remove {names} --db {self.path}` first"
            )
        with self._tx():
            pass  # the write lock can be had (read-only, locked: refused by name)

    def _insert_visit(self, pv: PreparedVisit, replace: bool) -> VisitInfo:
        from vision.camera import camera_differs

        c = self._conn
        c.execute("INSERT OR IGNORE INTO places(name) VALUES (?)", (pv.place,))
        place_id = c.execute("SELECT id FROM places WHERE name=?", (pv.place,)).fetchone()[0]
        old = c.execute(
            "SELECT id FROM visits WHERE place_id=? AND name=?", (place_id, pv.visit)
        ).fetchone()
        if old is not None:
            if not replace:
                raise DatabaseError(
                    f"visit {pv.place}/{pv.visit} is already in {self.path}: remove it first"
                    f" (`offload db remove {pv.place}/{pv.visit} --db {self.path}`)"
                )
            c.execute("DELETE FROM visits WHERE id=?", (old[0],))
        visit_id = c.execute(
            "INSERT INTO visits(place_id, name, created_at) VALUES (?, ?, ?)",
            (place_id, pv.visit, time.time()),
        ).lastrowid
        assert visit_id is not None  # a successful INSERT sets it
        total = kept = 0
        for h, data, f, keep in zip(pv.headings, pv.frames, pv.features, pv.keep, strict=True):
            set_id = c.execute(
                "INSERT INTO sets(visit_id, heading_deg, width, height, n_keypoints, n_kept,"
                " keypoints, descriptors, keep) VALUES (?,?,?,?,?,?,?,?,?)",
                (
                    visit_id,
                    h,
                    f.width,
                    f.height,
                    len(f),
                    int(keep.sum()),
                    f.keypoints.astype(np.float32).tobytes(),
                    f.descriptors.tobytes(),
                    keep.astype(np.uint8).tobytes(),
                ),
            ).lastrowid
            c.execute("INSERT INTO frames VALUES (?, ?, ?)", (set_id, frame_encoding(data), data))
            total += len(f)
            kept += int(keep.sum())
        if pv.measured is not None:
            self._store_measured(visit_id, pv.measured)
        if pv.camera is not None:
            self._store_camera(visit_id, pv.camera)
        return VisitInfo(
            place=pv.place,
            visit=pv.visit,
            sets=len(pv.headings),
            keypoints=total,
            keypoints_pruned=kept,
            camera_hfov_deg=None if pv.camera is None else pv.camera.hfov_deg,
            camera_hfov_closed=None if pv.camera is None else pv.camera.closed,
            assumed_hfov_deg=None if pv.measured is None else pv.measured.hfov_deg,
            camera_differs=pv.camera is not None
            and pv.measured is not None
            and camera_differs(pv.camera.hfov_deg, pv.measured.hfov_deg),
        )

    def store_headings(self, hfov_deg: float, wait_s: float = BUSY_TIMEOUT_S) -> int:
        """Store, at `hfov_deg`, the measured headings of every visit that has none at it (a
        worker that adopted its camera's field of view reads visits stored at the one it
        assumed when they were learnt), measured as a load measures them (vision.turns
        CACHE: after a load, nothing is measured twice). One transaction, waiting up to
        `wait_s` for another process's write lock (DatabaseError after); returns how many
        visits."""
        from vision.turns import CACHE, METHOD

        have = set(self._measured(hfov_deg))
        todo = {
            (r[1], r[2]): r[0]
            for r in self._conn.execute(
                "SELECT v.id, p.name, v.name FROM visits v JOIN places p ON p.id=v.place_id"
            )
            if r[0] not in have
        }
        if todo:
            with self._tx(wait_s):
                for key, group in groupby(self.sets(), key=lambda r: (r.place, r.visit)):
                    if key in todo:
                        headings = CACHE.get(list(group), hfov_deg)
                        self._store_measured(
                            todo[key], MeasuredHeadings(hfov_deg, METHOD, headings)
                        )
        return len(todo)

    def _store_camera(self, visit_id: int, camera: FovEstimate | None) -> None:
        self._conn.execute(
            "UPDATE visits SET camera_hfov_deg=?, camera_closed=? WHERE id=?",
            (
                None if camera is None else camera.hfov_deg,
                None if camera is None else int(camera.closed),
                visit_id,
            ),
        )

    def _store_measured(self, visit_id: int, m: MeasuredHeadings) -> None:
        self._conn.execute(
            "INSERT OR REPLACE INTO measured_headings VALUES (?, ?, ?, ?)",
            (visit_id, m.hfov_deg, m.method, np.asarray(m.headings, np.float64).tobytes()),
        )
