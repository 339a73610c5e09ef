"""Storing a learn sweep, and loading the database the localise path reads.

What the worker's learn thread (offload.learner) runs for a learn's `end`, and what the
serving loop runs without it: the visit prepared from the features extracted as its frames
arrived, told against the places stored before it (vision.lookalikes), written in one
transaction, and the database loaded again at the camera's field of view as it then stands
(`Loads`). Nothing here touches a socket or the state the serving loop reads: a job reads
the configuration and model it was handed and changes only its own sweep; the loop swaps
in the `Loaded` it gives back (offload.worker).
"""

from __future__ import annotations

import copy
import functools
import sqlite3
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from robotd.errors import DatabaseError
from vision.db_file import BUSY_TIMEOUT_S, full_error, is_full

if TYPE_CHECKING:
    from offload.worker_sweeps import HeldSweep
    from vision.database import KeypointDB

log = structlog.get_logger("offload.worker")


@dataclass(frozen=True)
class Loaded:
    """What the localise path reads, as one database load made it: swapped in whole."""

    config: Any  # vision.config.VisionConfig, at the camera's field of view
    localiser: Any  # vision.session.Localiser
    catalogue: Catalogue  # catalogue(), read before the model was


@dataclass(frozen=True)
class LearnJob:
    """A learn sweep to store, with the configuration and model it is checked against."""

    sweep_id: str
    st: HeldSweep
    config: Any
    localiser: Any


@dataclass(frozen=True)
class ReloadJob:
    """The database loaded again after another process committed to it: read on the learn
    thread beside `localiser` (at `config`), so the loop answers meanwhile. `version` is
    the loop connection's data_version read before the job was handed over: every commit
    it counts is in the load (offload.worker `_behind`)."""

    localiser: Any
    config: Any
    version: tuple[int, int]


@dataclass(frozen=True)
class LearnOutcome:
    """A learn job's result: the final's `visit` and the database it left, or the error."""

    visit: dict[str, Any] | None = None
    loaded: Loaded | None = None
    error: Exception | None = None


def open_db(path: Path) -> KeypointDB:
    """The learn thread's own connection (SQLite connections belong to their thread)."""
    from vision.database import KeypointDB

    return KeypointDB(path, create=False)


def is_locked(err: BaseException) -> bool:
    """Whether a DatabaseError is another process's lock held past SQLite's busy timeout
    (vision.db_file.locked_error): a refusal for a while, not for good."""
    from vision.db_file import is_busy

    cause = err.__cause__
    return isinstance(err, DatabaseError) and isinstance(cause, sqlite3.Error) and is_busy(cause)


def passes(err: BaseException) -> bool:
    """Whether a DatabaseError refuses a learn for a while, not for good: another process's
    lock (`is_locked`), or a disk with no room for it (vision.db_file.full_error: nothing
    was written). The worker answers it `busy` and keeps the sweep, so the robot's end sent
    again (its client's backoff, then robotd's job retried later) stores it; a refusal for
    good (`db_error`) would fail the job and drop the robot's frames."""
    return is_locked(err) or (isinstance(err, DatabaseError) and is_full(err))


# the visits, the areas, and each visit's stored id, creation time, sets and keypoints
Catalogue = tuple[list[tuple[str, str]], dict[str, str], list[tuple[Any, ...]]]


def catalogue(db: KeypointDB) -> Catalogue:
    """What the loaded model was read from, as far as counting tells without reading a
    descriptor: the visits, the areas, and each visit's row id, creation time, sets and
    keypoints (all and kept). A visit replaced differs (a new id and time), and so does one
    pruned or re-extracted to other counts; one re-extracted or pruned to the same counts
    does not: `data_version` tells the serving loop that (offload.worker)."""
    detail = db._conn.execute(
        "SELECT v.id, v.created_at, count(s.id), sum(s.n_keypoints), sum(s.n_kept)"
        " FROM visits v LEFT JOIN sets s ON s.visit_id=v.id GROUP BY v.id ORDER BY v.id"
    ).fetchall()
    return db.visits(), db.areas(), [tuple(r) for r in detail]


def data_version(db: KeypointDB) -> tuple[int, int]:
    """`db`'s connection and its SQLite `PRAGMA data_version`: the number changes once
    another connection (another process, or this one's learn thread) committed to the
    file since it was last asked, and never for this connection's own commits; it is
    compared only as read from the same connection. About 20 us (docs/offload.md)."""
    conn = db._conn
    return id(conn), int(conn.execute("PRAGMA data_version").fetchone()[0])


def check_schema(db: KeypointDB) -> None:
    """Refuse a database a newer offload upgraded since this worker opened it (a newer
    worker sharing the file: the upgrade walk's): reading or writing it as this schema
    could damage what the newer one added. A DatabaseError naming both versions."""
    from vision.schema import SCHEMA_VERSION, newer

    version = db.schema_version()
    if version > SCHEMA_VERSION:
        raise DatabaseError(newer(db.path, version))


def taken(db: KeypointDB, place: str, visit: str) -> str:
    """The refusal of a learn of a visit the database holds already."""
    return (
        f"visit {place}/{visit} is already in {db.path}: remove it first"
        f" (`offload db remove {place}/{visit} --db {db.path}`)"
    )


def stored_headings(db: KeypointDB, place: str, visit: str) -> list[float] | None:
    """The headings of the stored visit place/visit, or None where it is not stored."""
    if (place, visit) not in db.visits():
        return None
    for p, v, headings in db.visit_headings():
        if (p, v) == (place, visit):
            return headings
    return []


def same_frame(
    db: KeypointDB, stored: list[float], place: str, visit: str, heading: float, data: bytes
) -> bool:
    """Whether the stored visit holds this frame at this heading, byte for byte."""
    if not any(abs(h - heading) < 1e-6 for h in stored):
        return False
    try:
        return bool(db.frame(place, visit, heading) == data)
    except DatabaseError:
        return False


def extract_held(st: HeldSweep, config: Any, last: Any = None) -> int:
    """Extract the learn sweep's frames not extracted yet (all of them again where the
    extraction settings changed); `last` is the newest frame decoded, if it is as
    vision.extract.decode gives it. Returns the bytes the new features hold."""
    from vision.extract import decode as decode_frame
    from vision.extract import extract

    cfg = config.extract
    if st.extract != cfg:
        st.features, st.extract = [], cfg
    added = 0
    for i in range(len(st.features), len(st.frames)):
        h, data = st.frames[i]
        if last is not None and i == len(st.frames) - 1:
            img = last
        else:
            img = decode_frame(data, f"{st.place}/{st.visit} heading {h:g}")
        feats = extract(img, cfg)
        st.features.append(feats)
        added += feats.keypoints.nbytes + feats.descriptors.nbytes
    return added


class Loads:
    """Loading the database at the camera's field of view: the configured one, or with
    `camera_auto` the one the stored sweeps agree on (offload.worker's module docstring)."""

    def __init__(self, configured: Any, camera_auto: bool, graph_file: Path | None = None) -> None:
        self.configured = configured
        self.camera_auto = camera_auto and configured.measures_turns
        self.graph_file = graph_file  # the search graph kept between starts (vision.hnsw_file)
        # a reload's graph written to graph_file on a thread of its own, newest only
        self._saving = threading.Lock()
        self._saves = 0  # graphs handed to a save thread so far
        self._saver: threading.Thread | None = None

    def first(self, db: KeypointDB) -> Loaded:
        """The database as the worker starts on it."""
        config = self.camera_config(db, self.configured.votes.hfov_deg)
        # read before the rows: a change committed in between is seen at the next check
        cat = catalogue(db)
        localiser = self._localiser(db, config)
        self.store_adopted_headings(db, config)
        return Loaded(config, localiser, cat)

    def _localiser(self, db: KeypointDB, config: Any) -> Any:
        """A new model of `db`, its search graph read from the graph file where one fits."""
        from vision.session import Localiser

        localiser = Localiser(db, config, self.graph_file)
        graph = localiser.graph
        if graph is not None:
            rows = int(localiser.model.desc.shape[0])
            log.info("search_graph", source=graph.source, rows=rows, s=round(graph.seconds, 2))
            if graph.error is not None:
                log.warning(
                    "search_graph_not_saved",
                    error=graph.error,
                    hint="the next start builds the graph again (offload serve --no-graph-file)",
                )
        return localiser

    def again(self, db: KeypointDB, localiser: Any, config: Any) -> Loaded:
        """The database loaded again from `db` after it changed (a learn here, or another
        process's learn or areas), at the camera's field of view as it stands now: a new
        model beside `localiser`'s, which is not touched (sweeps under way keep it)."""
        check_schema(db)  # upgraded behind this worker: the model in use stays
        new_config = self.camera_config(db, config.votes.hfov_deg)
        cat = catalogue(db)  # before the rows, as `first`
        if new_config.votes.hfov_deg != config.votes.hfov_deg:
            # every stored bearing moves: a new model, not the last one extended
            new = self._localiser(db, new_config)
            self.store_adopted_headings(db, new_config)
        else:
            new = copy.copy(localiser)  # its model kept as the one to extend
            new.db = db
            new.reload()
            graph = new.graph
            if graph is not None and not graph.saved and new.graph_file is not None:
                rows = int(new.model.desc.shape[0])
                log.info("search_graph", source=graph.source, rows=rows, s=round(graph.seconds, 2))
                self.save_graph(new.graph_file, new.model, new.config.votes)
        return Loaded(new_config, new, cat)

    def save_graph(self, path: Path, model: Any, cfg: Any) -> None:
        """Write `model`'s graph to the graph file `path` (vision.hnsw_file.save: whole,
        renamed into place) on a thread of its own, so the loop answers meanwhile: a
        reload that extended or rebuilt the graph keeps it for the next start. Saves run
        one at a time, and one overtaken by a newer graph is not written. `wait_saved`
        waits for it."""
        with self._saving:
            self._saves += 1
            number = self._saves
        t = threading.Thread(
            target=self._save, args=(path, model, cfg, number), name="graph-save", daemon=True
        )
        self._saver = t
        t.start()

    def _save(self, path: Path, model: Any, cfg: Any, number: int) -> None:
        from vision.hnsw_file import save

        with self._saving:
            if number != self._saves:  # a newer graph is on its way to the file
                return
            t0 = time.perf_counter()
            try:
                save(path, model, cfg)
            except OSError as err:
                log.warning(
                    "search_graph_not_saved",
                    error=f"{path}: {err.strerror or err}",
                    hint="the next start builds the graph again (offload serve --no-graph-file)",
                )
                return
            except Exception:  # a cache: never the worker's end
                log.exception("search_graph_not_saved", path=str(path))
                return
            log.info(
                "search_graph_saved",
                rows=int(model.desc.shape[0]),
                s=round(time.perf_counter() - t0, 2),
            )

    def wait_saved(self, timeout_s: float = 120.0) -> bool:
        """Wait up to `timeout_s` for the last graph handed to `save_graph` to be written;
        whether it was (or there was none)."""
        t = self._saver
        if t is None:
            return True
        t.join(timeout_s)
        return not t.is_alive()

    def store_adopted_headings(self, db: KeypointDB, config: Any) -> None:
        """At an adopted field of view, store the visits' headings measured at it (the
        load just measured them), so the next start reads them instead. Only a cache: a
        file read-only here or locked by another worker's learn is not waited for (this
        runs on the serving loop, and at a start) and the headings are measured again at
        the next load."""
        hfov = config.votes.hfov_deg
        if config.measures_turns and hfov != self.configured.votes.hfov_deg:
            try:
                stored = db.store_headings(hfov, wait_s=0.0)
            except DatabaseError as err:
                log.warning("measured_headings_not_stored", hfov_deg=hfov, error=str(err))
                return
            if stored:
                log.info("measured_headings_stored", hfov_deg=hfov, visits=stored)

    def camera_config(self, db: KeypointDB, current_hfov_deg: float) -> Any:
        """The configuration, at the field of view the stored sweeps agree on where the
        worker chooses it (vision.camera.choose_hfov); `current_hfov_deg` is the one in use."""
        if not self.camera_auto:
            return self.configured
        from vision.camera import stored_choice

        conf = self.configured
        choice = stored_choice(db, conf.votes.hfov_deg)
        if not choice.agree:
            log.warning(
                "camera_fields_of_view_disagree",
                closed_sweeps=choice.closed,
                median_deg=choice.measured,
                using_deg=conf.votes.hfov_deg,
                hint="the database holds sweeps of different cameras (offload db camera)",
            )
        if choice.hfov_deg == conf.votes.hfov_deg:
            return conf
        if choice.hfov_deg != current_hfov_deg:
            log.info(
                "camera_field_of_view_adopted",
                hfov_deg=choice.hfov_deg,
                configured_deg=conf.votes.hfov_deg,
                closed_sweeps=choice.closed,
            )
        votes = conf.votes.model_copy(update={"hfov_deg": choice.hfov_deg})
        name = f"{conf.name}+votes.hfov_deg={choice.hfov_deg:g}"
        return conf.model_copy(update={"votes": votes, "name": name})


def store_learn(
    db: KeypointDB, job: LearnJob, loads: Loads, wait_s: float = BUSY_TIMEOUT_S
) -> LearnOutcome:
    """Store the learn sweep `job.st` in `db`, waiting up to `wait_s` for another
    process's write lock; never raises. It reads the configuration and model the job was
    given, and changes nothing the serving loop reads but the sweep's own extraction
    (`extract_held`) and `prepared`: the sweep takes no frame while it ends. The database
    as the learn leaves it comes back as `loaded`."""
    try:
        check_schema(db)  # a newer offload upgraded the file meanwhile: not written
        db.check_writable()  # read-only at the start, writable since: opened again to write
        visit, loaded = _write_visit(db, job, loads, wait_s)
        return LearnOutcome(visit=visit, loaded=loaded)
    except Exception as err:
        return LearnOutcome(error=err)


def reload_db(db: KeypointDB, job: ReloadJob, loads: Loads) -> LearnOutcome:
    """The database loaded again from `db` (`Loads.again`) for a `ReloadJob`; never raises:
    a load that failed comes back as the outcome's error, the model in use kept."""
    t0 = time.perf_counter()
    try:
        loaded = loads.again(db, job.localiser, job.config)
    except Exception as err:
        return LearnOutcome(error=err)
    visits = len(loaded.localiser.model.visit_names)
    log.info("reloaded", visits=visits, s=round(time.perf_counter() - t0, 2))
    return LearnOutcome(loaded=loaded)


def _write_visit(
    db: KeypointDB, job: LearnJob, loads: Loads, wait_s: float
) -> tuple[dict[str, Any], Loaded | None]:
    st, config = job.st, job.config
    assert st.place is not None and st.visit is not None
    if st.stored is not None and (st.place, st.visit) in db.visits():
        # every frame so far was the stored visit's: ours, if it is all of them
        if len(st.frames) != len(st.stored):
            raise DatabaseError(taken(db, st.place, st.visit))
        return _already_stored(st), None
    if st.prepared is None or st.prepared[0] is not config:
        visit = _prepare(st, config)
        st.prepared = (config, visit, _told_before(visit, config, job.localiser))
    _, visit, before = st.prepared
    try:
        info = db.write_visits([visit], config, wait_s=wait_s)[0]
    except DatabaseError as err:
        if is_full(err):  # said as the learn's (robotctl's job error); is_full still
            then = "the robot's next try stores it: this worker keeps the learn's frames"
            what = f"cannot store the learn of {st.place}/{st.visit}"
            raise DatabaseError(f"{what}: {full_error(db.path, then)}") from err.__cause__
        # Stored meanwhile: by this sweep, where a worker died between its commit and
        # its reply (or another worker still storing it), if every frame is the same.
        if is_locked(err) or not _is_stored(db, st):
            raise
        return _already_stored(st), None
    from vision.camera import camera_differs

    was = config.votes.hfov_deg
    loaded = loads.again(db, job.localiser, config)
    now = loaded.config.votes.hfov_deg
    # what the worker reads the sweeps at from now on
    out = {**info.model_dump(), "assumed_hfov_deg": now, **before}
    out["exposure"] = _exposure(visit)
    out["camera_differs"] = camera_differs(info.camera_hfov_deg, now)
    if now != was and now != loads.configured.votes.hfov_deg:
        out["adopted_hfov_deg"] = now
    elif out["camera_differs"]:
        log.warning(
            "camera_field_of_view_differs",
            measured_deg=info.camera_hfov_deg,
            assumed_deg=now,
            hint=f"serve with --config {loads.configured.name}+votes.hfov_deg="
            f"{info.camera_hfov_deg:.1f} (the stored sweeps are read at it)",
        )
    return out, loaded


def _exposure(visit: Any) -> dict[str, Any] | None:
    """The sweep's exposure (vision.exposure) for the final's `visit.exposure`, warned of
    in the log where it is too dark, clipped or bare to localise from."""
    from vision.exposure import visit_exposure

    seen = visit_exposure(visit.frames, [len(f) for f in visit.features])
    if seen is None:
        return None
    said = seen.said(f"{visit.place}/{visit.visit}")
    if said:
        log.warning("learn_sweep_exposure", place=visit.place, visit=visit.visit, said=said)
    return seen.as_dict()


def _already_stored(st: HeldSweep) -> dict[str, Any]:
    log.info("visit_already_stored", place=st.place, visit=st.visit, robot=st.robot)
    return {
        "place": st.place,
        "visit": st.visit,
        "sets": len(st.frames),
        "already_stored": True,
    }


def _is_stored(db: KeypointDB, st: HeldSweep) -> bool:
    """Whether the database holds this learn sweep as its visit: every heading and
    frame, byte for byte, and no other."""
    assert st.place is not None and st.visit is not None
    stored = stored_headings(db, st.place, st.visit)
    return (
        stored is not None
        and len(stored) == len(st.frames)
        and all(same_frame(db, stored, st.place, st.visit, h, d) for h, d in st.frames)
    )


def _prepare(st: HeldSweep, config: Any) -> Any:
    """The learn sweep as vision.visits.prepare_visit makes it, from the features
    extracted as its frames arrived: pruned, its headings and the camera measured."""
    from vision.extract import decode as decode_frame
    from vision.visits import prepare_extracted

    assert st.place is not None and st.visit is not None
    extract_held(st, config)  # frames a replay did not extract, or the settings changed
    # a frame decoded again only where a turn needs the whole image (a bare wall)
    images = [
        functools.cache(
            functools.partial(decode_frame, data, f"{st.place}/{st.visit} heading {h:g}")
        )
        for h, data in st.frames
    ]
    return prepare_extracted(st.place, st.visit, st.frames, st.features, images, config)


def _told_before(visit: Any, config: Any, localiser: Any) -> dict[str, Any]:
    """What the learn sweep was told against the places stored before it (vision.
    lookalikes): told another place with confidence, the robot put down here would
    have been told that one (`lookalike`); and against how many places (`places_before`:
    against one, nothing is told with confidence: no runner-up) and this place's
    visits among them (`place_visits`: told another place though taught here, the robot
    is likelier not where it was told it is)."""
    model = localiser.model
    if not model.places:
        return {}
    from vision.extract import decode
    from vision.lookalikes import told

    frames = [
        (f, h, functools.partial(decode, data, f"{visit.place}/{visit.visit} heading {h:g}"))
        for f, h, data in zip(visit.features, visit.headings, visit.frames, strict=True)
    ]
    try:
        t = told(localiser.model, config, frames)
    except Exception:  # advice only: it must never cost the lab the visit it taught
        log.exception("learn_check_failed", place=visit.place, visit=visit.visit)
        return {}
    lookalike = t.confident if t.confident not in (None, visit.place) else None
    place_visits = sum(p == visit.place for p, _ in model.visit_names)
    if lookalike is not None:
        log.warning(
            "learn_sweep_told_another_place",
            place=visit.place,
            visit=visit.visit,
            told=lookalike,
            frame=t.frame,
            hint=f"is the robot in {visit.place}? (if not: offload db remove"
            f" {visit.place}/{visit.visit})"
            if place_visits
            else "offload db lookalikes",
        )
    # the look-alike's area and this place's (a place taught again may be in one), where
    # they have one: the hint then puts the one in no area into the other's
    areas = model.areas
    area = areas.get(lookalike) if lookalike is not None else None
    return {
        "told_before": asdict(t),
        "lookalike": lookalike,
        "lookalike_area": area,
        "place_area": areas.get(visit.place),
        "places_before": len(model.places),
        "place_visits": place_visits,
    }
