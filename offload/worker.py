"""The offload worker: the sweep rules, one reply per request.

`Worker.handle(parts)` is the whole behaviour and knows nothing of sockets: it takes one
request's ZeroMQ parts and returns the reply header. It never raises: bad input becomes an
`error` reply (offload.protocol.ErrorCode, offload.worker_replies) and the worker stays up;
only a learn's `end`, where the learn thread runs, answers later (`finished`). The sweeps it
holds and their bounds are offload.worker_sweeps; the checks a frame passes and what taking
it does (a learn's held, a localise one decided), offload.worker_frames; where a learn's end
is stored and how it is answered, offload.learn_ends; what storing a learn does, and
loading the database the localise path reads, offload.learn_store.
`offload.transport.serve_bind` puts it behind a ROUTER socket (`offload serve --bind`),
`offload.pool_worker.serve_connect` behind a pool broker.

Sweep rules: seq 0 opens a sweep, once its frame passed every check (a refused seq 0
leaves nothing behind); frames must arrive in order (a later seq answers `out_of_order`
with the seq expected, an earlier one answers the same reply again); a seq > 0 of a sweep
this worker does not hold answers `unknown_sweep`, so the client replays the sweep from its
spool; a new seq of a finished sweep answers `sweep_conflict`. A learn sweep's frames are
held in memory (within `max_learn_bytes` over all sweeps) and extracted as they arrive;
`end` localises them against the places stored before (the reply's `told_before`,
vision.lookalikes) and writes the visit in one transaction; a repeated `end` answers the
same final. A learn of a visit already stored is refused at the first frame that differs
from the stored one (at seq 0 for another sweep), and is answered `already_stored` only
when the whole sweep is the stored one (a replay after the reply was lost); a learn of a
new visit into a database read-only here is refused at seq 0, and so is one of a visit
another robot is teaching here right now (told apart by their CURVE keys; behind a pool
or without CURVE the second to end is refused at its end, the visit taken). A refusal of a
learn is kept: every later request of that sweep gets it again, nothing recomputed. A
database locked by another process, or a disk too full to store the learn, answers `busy`,
the sweep kept for the same `end` again. A database read-only here is said at the start
(`db_read_only`) and checked again at each learn, so one made writable needs no restart.

Where a learn is stored: on a learn thread of its own once the serving loop started it
(`start_learner`), the loop answering frames meanwhile (offload.learn_ends); what the
localise path reads (configuration, model, catalogue) is swapped in whole on the loop
(`_apply`). A localise's seq 0 checks whether another process committed to the database
(`_behind`); if so the learn thread loads it again, and sweeps opened before that load is
in are answered from the model in use (the loop is never held up by a reload).

The camera: every learn measures the camera's field of view from its sweep
(vision.camera). Unless its configuration was given one (`camera_auto=False`; `offload
serve --config ...+votes.hfov_deg=N`), the worker reads the stored sweeps and new frames at
the one its stored sweeps agree on, from its start and from the learn that measured it on:
a lab's webcam works without being told, and a database taught by two cameras keeps the
configured one (with a warning).
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import structlog

from offload.codec import (
    DEFAULT_MAX_IMAGE_BYTES,
    MAX_HEADER_BYTES,
    WireError,
    decode,
    pack,
    peek_ids,
)
from offload.learn_ends import LearnEnds
from offload.learn_store import LearnJob, Loaded, Loads, ReloadJob, catalogue, data_version
from offload.protocol import DecisionFields, End, Final, Frame, Hello, Welcome
from offload.worker_frames import check_frame, open_learn, read_only_here, take_frame
from offload.worker_replies import decision_fields, error, reply_for
from offload.worker_sweeps import HeldSweep, HeldSweeps
from vision.dataset import MAX_PIXELS

log = structlog.get_logger("offload.worker")

DEFAULT_MAX_PIXELS = MAX_PIXELS  # a frame's width x height: the one limit import takes too
DEFAULT_MAX_LEARN_BYTES = 512 * 2**20  # learn frames (and their features) held, all sweeps
# a sweep: one frame a degree all the way round, the most robotd's `sweep.frames` takes
DEFAULT_MAX_FRAMES_PER_SWEEP = 360
MAX_WELCOME_PLACES = 400  # names of up to 128 characters: about 52 KiB at most


def worker_name() -> str:
    """`host-pid`: names the process in every reply, so logs and tests can tell who answered."""
    return f"{socket.gethostname()}-{os.getpid()}"


class Worker:
    """The vision side of the link; see the module docstring for the sweep rules.

    `db_path` is the keypoint database (created if absent); `config` a VisionConfig
    (default preset "default"). At most `max_sweeps` sweeps are held; beyond it the least
    recently used sweep of the robot holding the most is dropped, and any sweep idle for
    `sweep_ttl_s` seconds (a learn being stored is not idle until its final is answered:
    offload.worker_sweeps). A sweep takes at most `max_frames_per_sweep` frames, a frame
    at most `max_image_bytes` and `max_pixels` (width x height), and the learn frames
    held, with their features, at most `max_learn_bytes` over all sweeps (`too_large`
    beyond each). With `camera_auto`, the field of view is the one the stored sweeps
    measured (module docstring). With `graph_file`, the search graph is read from that
    file at a start where it fits the database, and kept there (vision.hnsw_file).
    """

    def __init__(
        self,
        db_path: str | os.PathLike[str],
        config: Any = None,
        *,
        name: str | None = None,
        max_image_bytes: int = DEFAULT_MAX_IMAGE_BYTES,
        max_pixels: int = DEFAULT_MAX_PIXELS,
        max_sweeps: int = 64,
        max_frames_per_sweep: int = DEFAULT_MAX_FRAMES_PER_SWEEP,
        max_learn_bytes: int = DEFAULT_MAX_LEARN_BYTES,
        sweep_ttl_s: float = 900.0,
        camera_auto: bool = True,
        graph_file: Path | None = None,
    ) -> None:
        from vision.config import preset  # heavy imports only in the worker process
        from vision.database import KeypointDB

        self.name = name or worker_name()
        self.loads = Loads(config or preset("default"), camera_auto, graph_file)
        self.max_image_bytes = max_image_bytes
        self.max_pixels = max_pixels
        self.max_sweeps = max_sweeps
        self.max_frames_per_sweep = max_frames_per_sweep
        self.max_learn_bytes = max_learn_bytes
        self.sweep_ttl_s = sweep_ttl_s
        self.db = KeypointDB(Path(db_path))
        if self.db.migrated is not None:
            from vision.schema import upgraded

            # once, by the worker that upgraded it: the older worker a lab may roll back
            # to cannot open the file any more
            old, new = self.db.migrated
            log.warning(
                "db_schema_upgraded",
                db=str(db_path),
                from_version=old,
                to_version=new,
                said=upgraded(Path(db_path), old, new, found=self.db.kept_found),
            )
        if self.db.read_only:  # said once here; each learn refused says it again
            log.warning("db_read_only", db=str(db_path), said=read_only_here(Path(db_path)))
        # what the localise path reads: swapped in whole (_apply), never seen half-updated;
        # the connection's data_version read before it (`_behind`)
        self._version: tuple[int, int] | None = data_version(self.db)
        first = self.loads.first(self.db)
        self.config, self.localiser, self._catalogue = (
            first.config,
            first.localiser,
            first.catalogue,
        )
        self.learns = LearnEnds(self.name, self.db, self.loads, self._apply)
        self.sweeps = HeldSweeps()

    def close(self) -> None:
        """Stop the learn thread (`stop_learner`), wait up to 60 s for the search graph a
        reload is writing to its file (Loads.save_graph), and close the database (safe to
        call twice)."""
        self.stop_learner()
        self.loads.wait_saved(60.0)
        self.db.close()

    # --- the learn thread (offload.learn_ends) ---------------------------------------
    def start_learner(self) -> None:
        """Store learns on a thread of their own (offload.learner): a learn's `end` handed
        a `route` then answers None, and its reply comes from `finished()`. The serving
        loops start it; without it `handle` stores a learn before it returns."""
        self.learns.start()

    @property
    def learning(self) -> bool:
        """Whether the learn thread holds a job (a learn to store, the database to load
        again) whose outcome `finished()` has not taken: the loop polls for it often."""
        return self.learns.busy

    def finished(self) -> list[tuple[Any, bytes]]:
        """(route, reply) for every request waiting on a learn stored since the last call
        (each `end` of it that was handed a route); the loop sends them. Never raises."""
        return self.learns.finished()

    def stop_learner(
        self, timeout_s: float = 120.0, tick: Callable[[], None] | None = None, tick_s: float = 1.0
    ) -> list[tuple[Any, bytes]]:
        """Stop the learn thread, waiting up to `timeout_s` for the learn it is storing
        (one transaction: stored whole or not at all); learns not begun are left as they
        were, their sweeps open, so a client sending the same `end` again (to this
        worker restarted: `unknown_sweep`, a replay) gets them stored. `tick` is called
        every `tick_s` meanwhile (`Learner.stop`). Returns the replies to send, as
        `finished`."""
        return self.learns.stop(timeout_s, tick, tick_s)

    # --- one request ------------------------------------------------------------------
    def handle(self, parts: Sequence[bytes], peer: str = "", route: Any = None) -> bytes | None:
        """Answer one request (its ZeroMQ parts) with one reply header, of at most
        MAX_HEADER_BYTES. Never raises. An error names the sweep and seq of the request
        even where the request was refused unread (peeked from its header).

        `peer` is who sent it: the robot's CURVE public key (z85, ZAP's User-Id), or ""
        where there is no authenticated identity (--insecure). Sweeps are held per peer:
        another peer's sweep of the same id is unknown here (`unknown_sweep`).

        With the learn thread started (`start_learner`), a learn's `end` that has to be
        stored answers None: the reply goes to `route` (anything the caller can send to)
        from `finished()` once it is stored. A repeated `end` meanwhile adds its route,
        and starts nothing again."""
        sweep_id: str | None = None
        seq: int | None = None
        decoded = False
        try:
            msg, image = decode(parts, max_image_bytes=self.max_image_bytes, requests_only=True)
            decoded = True
            sweep_id = getattr(msg, "sweep_id", None)
            seq = getattr(msg, "seq", None)
            if isinstance(msg, Hello):
                return pack(
                    Welcome(
                        worker=self.name,
                        max_image_bytes=self.max_image_bytes,
                        places=self.db.places()[:MAX_WELCOME_PLACES],
                    )
                )
            self.sweeps.expire(self.sweep_ttl_s)
            if isinstance(msg, Frame):
                assert image is not None
                reply: bytes | None = self._frame(peer, msg, image)
            else:
                assert isinstance(msg, End)
                reply = self._end(peer, msg, route)
            if reply is None:  # a learn's end, answered by `finished()` once it is stored
                return None
            if len(reply) > MAX_HEADER_BYTES:  # the client would drop it unread
                raise RuntimeError(f"reply of {len(reply)} bytes > {MAX_HEADER_BYTES}")
            return reply
        except Exception as err:
            if isinstance(err, WireError) and not decoded:
                sweep_id, seq = peek_ids(parts)
            return reply_for(self.name, err, sweep_id, seq)

    def _frame(self, peer: str, f: Frame, image: bytes) -> bytes:
        st = self.sweeps.get((peer, f.sweep_id))
        if st is None:
            if f.seq != 0:
                raise _unknown(f.sweep_id)
            return self._open(peer, f, image)
        if (st.mode, st.place, st.visit) != (f.mode, f.place, f.visit):
            raise WireError(
                "sweep_conflict",
                f"sweep {f.sweep_id} is {_what(st.mode, st.place, st.visit)}; "
                f"this frame says {_what(f.mode, f.place, f.visit)}",
            )
        st.touched = time.monotonic()
        if st.refused is not None:
            raise WireError(*st.refused)
        if f.seq < st.next_seq:  # a retry or a replay: the same answer again
            return st.replies[f.seq]
        if st.final is not None:
            raise WireError("sweep_conflict", f"sweep {f.sweep_id} is finished; use a new sweep_id")
        if st.ending:  # its frames are being stored: none may join them
            raise WireError("sweep_conflict", f"sweep {f.sweep_id} is ending; use a new sweep_id")
        if f.seq > st.next_seq:
            return error(
                self.name,
                "out_of_order",
                f"sweep {f.sweep_id} expects seq {st.next_seq}",
                f.sweep_id,
                f.seq,
                expected_seq=st.next_seq,
            )
        t0 = time.perf_counter()
        img, data = self._check(st, f, image)
        return take_frame(st, f, img, data, t0, self.config, self.name)

    def _open(self, peer: str, f: Frame, image: bytes) -> bytes:
        """Seq 0: the sweep is registered (evicting the least recently used one) only once
        its frame passed every check, so a refused frame leaves nothing behind."""
        st = HeldSweep(
            mode=f.mode, place=f.place, visit=f.visit, robot=self.sweeps.robot_name(peer)
        )
        t0 = time.perf_counter()
        if f.mode == "learn":
            open_learn(st, peer, f, self.db, self.sweeps, self.config)
        img, data = self._check(st, f, image)
        if f.mode == "localise":
            # another worker or process taught or grouped; a learn being stored here, or
            # a reload under way, brings the database as it leaves it (offload.learn_ends)
            now = None if self.learning else self._behind()
            if now is not None and not self.learns.reload(
                ReloadJob(self.localiser, self.config, now)
            ):  # no learn thread: loaded here (an error: again at the next sweep)
                self._apply(self.loads.again(self.db, self.localiser, self.config), now)
            st.vsweep = self.localiser.start()
        if len(self.sweeps) >= self.max_sweeps:
            self.sweeps.evict_for(peer)
        self.sweeps[(peer, f.sweep_id)] = st
        log.info(
            "sweep_open",
            sweep=f.sweep_id,
            robot=st.robot,
            mode=f.mode,
            place=f.place,
            visit=f.visit,
        )
        return take_frame(st, f, img, data, t0, self.config, self.name)

    def _check(self, st: HeldSweep, f: Frame, image: bytes) -> tuple[Any, bytes]:
        """`check_frame` within this worker's limits, against its sweeps and database."""
        return check_frame(
            st,
            f,
            image,
            self.sweeps,
            self.db,
            max_frames_per_sweep=self.max_frames_per_sweep,
            max_pixels=self.max_pixels,
            max_learn_bytes=self.max_learn_bytes,
        )

    def _end(self, peer: str, e: End, route: Any = None) -> bytes | None:
        st = self.sweeps.get((peer, e.sweep_id))
        if st is None:
            raise _unknown(e.sweep_id)
        st.touched = time.monotonic()
        if st.refused is not None:
            raise WireError(*st.refused)
        if st.final is not None:
            if e.frame_count != st.next_seq:
                raise WireError(
                    "sweep_conflict",
                    f"sweep {e.sweep_id} finished with {st.next_seq} frames; this end says "
                    f"{e.frame_count}: use a new sweep_id",
                )
            return st.final
        if e.frame_count > st.next_seq:
            return error(
                self.name,
                "out_of_order",
                f"sweep {e.sweep_id} has {st.next_seq} of {e.frame_count} frames",
                e.sweep_id,
                None,
                expected_seq=st.next_seq,
            )
        if e.frame_count < st.next_seq:
            raise WireError(
                "sweep_conflict",
                f"end says {e.frame_count} frames, sweep {e.sweep_id} has {st.next_seq}",
            )
        if st.mode == "learn":
            return self.learns.end(LearnJob(e.sweep_id, st, self.config, self.localiser), route)
        d = st.vsweep.finish()
        st.vsweep = None
        return st.finish(
            Final(
                sweep_id=e.sweep_id,
                mode="localise",
                worker=self.name,
                frame_count=st.next_seq,
                decision=DecisionFields(**decision_fields(d)),
            ),
        )

    def _behind(self) -> tuple[int, int] | None:
        """The connection's data_version where another connection committed to the
        database since the model was read (SQLite's data_version: every commit, a visit
        replaced, pruned or re-extracted as well as learned; about 20 us a sweep), else
        None. After a learn's load, read on the learn thread's own connection, the
        catalogue tells instead whether the database is the one that load read
        (learn_store.catalogue)."""
        version = data_version(self.db)  # before the catalogue: a later commit is seen next
        if self._version is None:
            behind = catalogue(self.db) != self._catalogue
        else:
            behind = version != self._version
        if not behind:
            self._version = version
            return None
        return version

    def _apply(self, loaded: Loaded, version: tuple[int, int] | None) -> None:
        """Swap in a load. A reload's `version` is the data_version read before it: the
        stamp moves on to it. A learn's load (None: read on the learn thread's connection,
        whose commits this connection's data_version counts) has `_behind` compare
        catalogues next."""
        self._swap(loaded)
        self._version = version

    def _swap(self, loaded: Loaded) -> None:
        """Swap in what the localise path reads, whole (on the serving loop)."""
        loaded.localiser.db = self.db  # the loop's connection: a later reload runs here
        self.config, self.localiser, self._catalogue = (
            loaded.config,
            loaded.localiser,
            loaded.catalogue,
        )


def _what(mode: str, place: str | None, visit: str | None) -> str:
    """A sweep as a conflict names it: a learn with its place and visit, a localise alone."""
    return f"a learn of {place}/{visit}" if mode == "learn" else "a localise"


def _unknown(sweep_id: str) -> WireError:
    return WireError("unknown_sweep", f"sweep {sweep_id} is not held here: replay it from seq 0")
