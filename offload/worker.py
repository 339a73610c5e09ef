"""The offload worker: per-sweep state, one reply per request, and `offload serve --bind`.

`Worker.handle(parts)` is the whole behaviour and knows nothing of sockets: it takes one
request's ZeroMQ parts and returns the reply header. It never raises: bad input becomes an
`error` reply (offload.protocol.ErrorCode) and the worker stays up. `serve_bind` puts it
behind a ROUTER socket; `offload.pool.serve_connect` behind a pool broker.

Sweep rules: seq 0 opens a sweep; frames must arrive in order (a later seq answers
`out_of_order` with the seq expected, an earlier one answers the same reply again); a seq
> 0 of a sweep this worker does not hold answers `unknown_sweep`, so the client replays
the sweep from its spool. A learn sweep's frames are held in memory; `end` localises them
against the places stored before (the reply's `told_before`, vision.lookalikes) and writes
the visit in one transaction; a repeated `end` answers the same final.

The camera: every learn measures the camera's field of view from its sweep
(vision.camera). Unless its configuration was given one (`camera_auto=False`; `offload
serve --config ...+votes.hfov_deg=N`), the worker reads the stored sweeps and new frames at
the one its stored sweeps agree on, from its start and from the learn that measured it on:
a lab's webcam works without being told, and a database taught by two cameras keeps the
configured one (with a warning).
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import structlog
import zmq

from offload import keys
from offload.codec import (
    DEFAULT_MAX_IMAGE_BYTES,
    MAX_HEADER_BYTES,
    WireError,
    decode,
    decode_image,
    encode_image,
    pack,
)
from offload.endpoints import check_endpoint
from offload.protocol import (
    DecisionFields,
    DecisionMsg,
    End,
    Error,
    Final,
    Frame,
    Hello,
    Stored,
    Welcome,
)
from robotd.errors import ConfigError, OffloadError, RobotdError, UrlError

log = structlog.get_logger("offload.worker")


def worker_name() -> str:
    """`host-pid`: names the process in every reply, so logs and tests can tell who answered."""
    return f"{socket.gethostname()}-{os.getpid()}"


@dataclass
class _Sweep:
    mode: str
    place: str | None
    visit: str | None
    next_seq: int = 0
    replies: dict[int, bytes] = field(default_factory=dict)
    frames: list[tuple[float, bytes]] = field(default_factory=list)  # learn
    vsweep: Any = None  # vision.session.Sweep while localising
    final: bytes | None = None
    touched: float = field(default_factory=time.monotonic)
    started: float = field(default_factory=time.monotonic)


class Worker:
    """The vision side of the link; see the module docstring for the sweep rules.

    `db_path` is the keypoint database (created if absent); `config` a VisionConfig
    (default preset "default"). At most `max_sweeps` sweeps are held; the least recently
    used is dropped first, and any sweep idle for `sweep_ttl_s` seconds. A sweep takes at
    most `max_frames_per_sweep` frames, which bounds a learn sweep's memory. With
    `camera_auto`, the field of view is the one the stored sweeps measured (module
    docstring).
    """

    def __init__(
        self,
        db_path: str | os.PathLike[str],
        config: Any = None,
        *,
        name: str | None = None,
        max_image_bytes: int = DEFAULT_MAX_IMAGE_BYTES,
        max_sweeps: int = 64,
        max_frames_per_sweep: int = 720,
        sweep_ttl_s: float = 900.0,
        camera_auto: bool = True,
    ) -> None:
        from vision.config import preset  # heavy imports only in the worker process
        from vision.database import KeypointDB
        from vision.session import Localiser

        self.name = name or worker_name()
        self.configured = config or preset("default")
        self.camera_auto = camera_auto and self.configured.measures_turns
        self.max_image_bytes = max_image_bytes
        self.max_sweeps = max_sweeps
        self.max_frames_per_sweep = max_frames_per_sweep
        self.sweep_ttl_s = sweep_ttl_s
        self.db = KeypointDB(Path(db_path))
        self.config = self._camera_config()
        self.localiser = Localiser(self.db, self.config)
        self._store_adopted_headings()
        self._loaded = self._catalogue()
        self.sweeps: dict[str, _Sweep] = {}

    def close(self) -> None:
        """Close the database (safe to call twice)."""
        self.db.close()

    # --- one request ------------------------------------------------------------------
    def handle(self, parts: Sequence[bytes]) -> bytes:
        """Answer one request (its ZeroMQ parts) with one reply header. Never raises."""
        sweep_id = seq = None
        try:
            msg, image = decode(parts, max_image_bytes=self.max_image_bytes, requests_only=True)
            sweep_id = getattr(msg, "sweep_id", None)
            seq = getattr(msg, "seq", None)
            if isinstance(msg, Hello):
                return pack(
                    Welcome(
                        worker=self.name,
                        max_image_bytes=self.max_image_bytes,
                        places=self.db.places(),
                    )
                )
            self._expire()
            if isinstance(msg, Frame):
                assert image is not None
                return self._frame(msg, image)
            assert isinstance(msg, End)
            return self._end(msg)
        except WireError as err:
            log.warning("rejected", code=err.code, error=str(err), sweep=sweep_id, seq=seq)
            return self._error(err.code, str(err), sweep_id, seq)
        except RobotdError as err:  # the database or vision refused
            log.error("db_error", error=str(err), sweep=sweep_id, seq=seq)
            return self._error("db_error", str(err), sweep_id, seq)
        except Exception as err:  # a bug: answer, log it, and keep serving
            log.exception("internal_error", sweep=sweep_id, seq=seq)
            return self._error("internal", f"{type(err).__name__}: {err}", sweep_id, seq)

    def _error(
        self,
        code: Any,
        message: str,
        sweep_id: str | None,
        seq: int | None,
        expected_seq: int | None = None,
    ) -> bytes:
        return pack(
            Error(
                code=code,
                message=message,
                sweep_id=sweep_id,
                seq=seq,
                expected_seq=expected_seq,
                worker=self.name,
            )
        )

    def _frame(self, f: Frame, image: bytes) -> bytes:
        st = self.sweeps.get(f.sweep_id)
        if st is None:
            if f.seq != 0:
                raise _unknown(f.sweep_id)
            st = self._open(f)
        if (st.mode, st.place, st.visit) != (f.mode, f.place, f.visit):
            raise WireError(
                "sweep_conflict",
                f"sweep {f.sweep_id} is {st.mode} {st.place}/{st.visit}; "
                f"this frame says {f.mode} {f.place}/{f.visit}",
            )
        st.touched = time.monotonic()
        if f.seq < st.next_seq:  # a retry or a replay: the same answer again
            return st.replies[f.seq]
        if f.seq > st.next_seq or st.final is not None:
            return self._error(
                "out_of_order",
                f"sweep {f.sweep_id} expects seq {st.next_seq}",
                f.sweep_id,
                f.seq,
                expected_seq=st.next_seq,
            )
        if f.seq >= self.max_frames_per_sweep:
            raise WireError(
                "too_large", f"a sweep takes at most {self.max_frames_per_sweep} frames"
            )
        t0 = time.perf_counter()
        img = decode_image(image, f.encoding, f.width, f.height)
        decode_ms = (time.perf_counter() - t0) * 1e3
        if st.mode == "learn":
            # The database stores encoded frames; raw ones are kept as lossless PNG.
            data = image if f.encoding in ("jpeg", "png") else encode_image(img, "png")
            st.frames.append((f.heading_deg, data))
            reply = pack(
                Stored(
                    sweep_id=f.sweep_id, seq=f.seq, worker=self.name, frames_stored=len(st.frames)
                )
            )
            log.info(
                "stored",
                sweep=f.sweep_id,
                seq=f.seq,
                place=f.place,
                visit=f.visit,
                heading_deg=f.heading_deg,
            )
        else:
            d = st.vsweep.add_frame(img, f.heading_deg)
            timings = {
                **d.timings_ms,
                "decode": decode_ms,
                "total": (time.perf_counter() - t0) * 1e3,
            }
            reply = pack(
                DecisionMsg(
                    **{**_fields(d), "timings_ms": timings},
                    sweep_id=f.sweep_id,
                    seq=f.seq,
                    worker=self.name,
                )
            )
            log.info(
                "decision",
                sweep=f.sweep_id,
                seq=f.seq,
                best=d.best_place,
                ratio=d.ratio,
                safe=d.safe,
                heading_deg=d.heading_deg,
                ms=round(timings["total"], 1),
            )
        st.replies[f.seq] = reply
        st.next_seq += 1
        return reply

    def _open(self, f: Frame) -> _Sweep:
        st = _Sweep(mode=f.mode, place=f.place, visit=f.visit)
        if f.mode == "localise":
            catalogue = self._catalogue()
            if catalogue != self._loaded:  # another worker or process taught or grouped
                self._reload()
            st.vsweep = self.localiser.start()
        if len(self.sweeps) >= self.max_sweeps:
            oldest = min(self.sweeps, key=lambda k: self.sweeps[k].touched)
            log.warning("sweep_evicted", sweep=oldest, reason="max_sweeps")
            del self.sweeps[oldest]
        self.sweeps[f.sweep_id] = st
        log.info("sweep_open", sweep=f.sweep_id, mode=f.mode, place=f.place, visit=f.visit)
        return st

    def _end(self, e: End) -> bytes:
        st = self.sweeps.get(e.sweep_id)
        if st is None:
            raise _unknown(e.sweep_id)
        st.touched = time.monotonic()
        if st.final is not None:
            return st.final
        if e.frame_count > st.next_seq:
            return self._error(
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
            final = Final(
                sweep_id=e.sweep_id,
                mode="learn",
                worker=self.name,
                frame_count=st.next_seq,
                visit=self._write_visit(st),
            )
            st.frames = []
        else:
            d = st.vsweep.finish()
            final = Final(
                sweep_id=e.sweep_id,
                mode="localise",
                worker=self.name,
                frame_count=st.next_seq,
                decision=DecisionFields(**_fields(d)),
            )
            st.vsweep = None
        log.info(
            "sweep_final",
            sweep=e.sweep_id,
            mode=st.mode,
            frames=st.next_seq,
            best=final.decision.best_place if final.decision else None,
            status=final.decision.status if final.decision else "stored",
            seconds=round(time.monotonic() - st.started, 2),
        )
        st.final = pack(final)
        return st.final

    def _write_visit(self, st: _Sweep) -> dict[str, Any]:
        from robotd.errors import DatabaseError
        from vision.visits import prepare_visit

        assert st.place is not None and st.visit is not None
        visit = prepare_visit(st.place, st.visit, st.frames, self.config)
        before = self._told_before(visit)
        try:
            info = self.db.write_visits([visit], self.config)[0]
        except DatabaseError:
            # A replayed end after a worker died between commit and reply: the visit is
            # there already; it is ours if its first stored frame is byte-identical.
            h0, data0 = st.frames[0]
            try:
                same = self.db.frame(st.place, st.visit, h0) == data0
            except DatabaseError:
                same = False
            if not same:
                raise
            log.info("visit_already_stored", place=st.place, visit=st.visit)
            return {
                "place": st.place,
                "visit": st.visit,
                "sets": len(st.frames),
                "already_stored": True,
            }
        from vision.camera import camera_differs

        was = self.config.votes.hfov_deg
        self._reload()
        now = self.config.votes.hfov_deg
        # what the worker reads the sweeps at from now on
        out = {**info.model_dump(), "assumed_hfov_deg": now, **before}
        out["camera_differs"] = camera_differs(info.camera_hfov_deg, now)
        if now != was and now != self.configured.votes.hfov_deg:
            out["adopted_hfov_deg"] = now
        elif out["camera_differs"]:
            log.warning(
                "camera_field_of_view_differs",
                measured_deg=info.camera_hfov_deg,
                assumed_deg=now,
                hint=f"serve with --config {self.configured.name}+votes.hfov_deg="
                f"{info.camera_hfov_deg:.1f} (the stored sweeps are read at it)",
            )
        return out

    def _told_before(self, visit: Any) -> dict[str, Any]:
        """What the learn sweep was told against the places stored before it (vision.
        lookalikes): told another place with confidence, the robot put down here would
        have been told that one (`lookalike`)."""
        if not self.localiser.model.places:
            return {}
        from functools import partial

        from vision.extract import decode
        from vision.lookalikes import told

        frames = [
            (f, h, partial(decode, data, f"{visit.place}/{visit.visit} heading {h:g}"))
            for f, h, data in zip(visit.features, visit.headings, visit.frames, strict=True)
        ]
        try:
            t = told(self.localiser.model, self.config, frames)
        except Exception:  # advice only: it must never cost the lab the visit it taught
            log.exception("learn_check_failed", place=visit.place, visit=visit.visit)
            return {}
        lookalike = t.confident if t.confident not in (None, visit.place) else None
        if lookalike is not None:
            log.warning(
                "learn_sweep_told_another_place",
                place=visit.place,
                visit=visit.visit,
                told=lookalike,
                frame=t.frame,
                hint="offload db lookalikes",
            )
        return {"told_before": asdict(t), "lookalike": lookalike}

    def _reload(self) -> None:
        """Load the database again after it changed (a learn here, or another process's
        learn or areas), at the camera's field of view as it stands now."""
        from vision.session import Localiser

        config = self._camera_config()
        if config.votes.hfov_deg != self.config.votes.hfov_deg:
            # every stored bearing moves: a new model, not the last one extended
            self.config = config
            self.localiser = Localiser(self.db, config)
            self._store_adopted_headings()
        else:
            self.localiser.reload()
        self._loaded = self._catalogue()

    def _store_adopted_headings(self) -> None:
        """At an adopted field of view, store the visits' headings measured at it (the
        load just measured them), so the next start reads them instead."""
        hfov = self.config.votes.hfov_deg
        if self.config.measures_turns and hfov != self.configured.votes.hfov_deg:
            stored = self.db.store_headings(hfov)
            if stored:
                log.info("measured_headings_stored", hfov_deg=hfov, visits=stored)

    def _camera_config(self) -> Any:
        """The configuration, at the field of view the stored sweeps agree on where the
        worker chooses it (vision.camera.choose_hfov)."""
        if not self.camera_auto:
            return self.configured
        from vision.camera import stored_choice

        conf = self.configured
        choice = stored_choice(self.db, conf.votes.hfov_deg)
        # (at start there is no configuration in use yet: the configured one)
        current = getattr(self, "config", conf).votes.hfov_deg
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
        if choice.hfov_deg != current:
            log.info(
                "camera_field_of_view_adopted",
                hfov_deg=choice.hfov_deg,
                configured_deg=conf.votes.hfov_deg,
                closed_sweeps=choice.closed,
            )
        votes = conf.votes.model_copy(update={"hfov_deg": choice.hfov_deg})
        name = f"{conf.name}+votes.hfov_deg={choice.hfov_deg:g}"
        return conf.model_copy(update={"votes": votes, "name": name})

    def _expire(self) -> None:
        now = time.monotonic()
        for sid in [s for s, st in self.sweeps.items() if now - st.touched > self.sweep_ttl_s]:
            log.info("sweep_expired", sweep=sid)
            del self.sweeps[sid]

    def _catalogue(self) -> tuple[list[tuple[str, str]], dict[str, str]]:
        """What the loaded model depends on besides the rows: the visits and the areas."""
        return self.db.visits(), self.db.areas()


def _unknown(sweep_id: str) -> WireError:
    return WireError("unknown_sweep", f"sweep {sweep_id} is not held here: replay it from seq 0")


def _fields(d: Any) -> dict[str, Any]:
    # vision's Decision -> the wire's DecisionFields (plain floats, no numpy scalars).
    raw = d.model_dump()
    return {k: raw[k] for k in DecisionFields.model_fields}


# --- transport: `offload serve --bind` ---------------------------------------------------
def bind_socket(sock: zmq.Socket, url: str) -> str:
    """Bind `sock` at `url` (checked first, `check_endpoint`); returns the endpoint bound
    (the port chosen for ``*``). Raises UrlError, or OffloadError naming the endpoint and
    why it could not be bound (a port in use, an address not this host's)."""
    check_endpoint(url, bind=True)
    try:
        sock.bind(url)
    except zmq.ZMQError as err:
        raise OffloadError(f"cannot bind {url}: {zmq_reason(err)}") from err
    return str(sock.getsockopt_string(zmq.LAST_ENDPOINT))


def connect_socket(sock: zmq.Socket, url: str) -> None:
    """Connect `sock` to `url` (checked first); UrlError naming it where ZeroMQ refuses."""
    check_endpoint(url, bind=False)
    try:
        sock.connect(url)
    except zmq.ZMQError as err:
        raise UrlError(f"cannot connect to {url}: {zmq_reason(err)}") from err


def zmq_reason(err: zmq.ZMQError) -> str:
    """Why ZeroMQ refused, without the address pyzmq adds to its message."""
    return str(err) if err.errno is None else str(zmq.strerror(err.errno))


def max_message_bytes(max_image_bytes: int) -> int:
    """The largest message a worker's socket takes: frames a little over the image limit
    get a too_large reply; a peer sending something absurd is cut off by ZeroMQ before
    the whole message is held in memory."""
    return 4 * max_image_bytes + MAX_HEADER_BYTES


def server_socket(
    ctx: zmq.Context, kind: int, keys_dir: Path | None, insecure: bool, domain: str = "robots"
) -> zmq.Socket:
    """A socket that is a CURVE server for `keys_dir`, or plain only when `insecure`.
    The keys are read before the socket is made: a socket left open by a bad key file
    would block the context's term() for ever (a worker that never exits)."""
    if keys_dir is None and not insecure:
        raise ConfigError(
            "no --keys DIR given: pass --keys (see `offload keys init`) or "
            "--insecure to serve unauthenticated robots"
        )
    pair = keys.load_keypair(keys_dir / "worker") if keys_dir is not None else None
    sock = ctx.socket(kind)
    sock.linger = 0
    if pair is not None:
        keys.make_server(sock, pair, domain)
    return sock


def start_auth(ctx: zmq.Context, keys_dir: Path | None) -> Any:
    """The ZAP handler for a CURVE server, or None when insecure."""
    if keys_dir is None:
        return None
    return keys.start_authenticator(
        ctx, {"robots": keys_dir / keys.ROBOTS_DIR, "workers": keys_dir / keys.WORKERS_DIR}
    )


@contextlib.contextmanager
def router(
    bind: str, keys_dir: Path | None, insecure: bool, max_message_bytes: int
) -> Iterator[zmq.Socket]:
    """A ROUTER bound at `bind`, a CURVE server for `keys_dir` (plain only when
    `insecure`), closed with its context on exit. Raises, before anything is served,
    UrlError or OffloadError naming the endpoint, ConfigError naming a key file."""
    check_endpoint(bind, bind=True)
    ctx = zmq.Context()
    auth, sock = None, None
    try:
        auth = start_auth(ctx, keys_dir)
        sock = server_socket(ctx, zmq.ROUTER, keys_dir, insecure)
        sock.maxmsgsize = max_message_bytes
        bind_socket(sock, bind)
        yield sock
    finally:
        if sock is not None:
            sock.close(linger=0)
        if auth is not None:
            auth.stop()
        ctx.term()


def serve_bind(
    worker: Worker,
    bind: str,
    keys_dir: Path | None = None,
    insecure: bool = False,
    stop: threading.Event | None = None,
    ready: Any = None,
) -> None:
    """Serve `worker` on a ROUTER bound at `bind` until `stop` is set.

    `ready`, if given, is called with the bound endpoint (useful with port ``*``).
    """
    with router(bind, keys_dir, insecure, max_message_bytes(worker.max_image_bytes)) as sock:
        serve_on(worker, sock, keys_dir is not None, stop, ready)


def serve_on(
    worker: Worker,
    sock: zmq.Socket,
    secure: bool,
    stop: threading.Event | None = None,
    ready: Any = None,
) -> None:
    """Serve `worker` on the bound ROUTER `sock` (`router`) until `stop` is set; `ready`,
    if given, is called with the bound endpoint."""
    endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    try:
        log.info(
            "serving",
            endpoint=endpoint,
            worker=worker.name,
            secure=secure,
            places=len(worker.db.places()),
        )
        if ready is not None:
            ready(endpoint)
        while stop is None or not stop.is_set():
            if not sock.poll(200):  # wake up to notice `stop`
                continue
            ident, *parts = sock.recv_multipart(copy=True)
            sock.send_multipart([ident, worker.handle(parts)])
    finally:
        log.info("stopped", worker=worker.name)
