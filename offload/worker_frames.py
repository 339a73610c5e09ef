"""One frame of a sweep at the offload worker: the checks it must pass, and what taking it does.

The sweep rules (offload.worker) decide which frame is next; then a learn's seq 0 is
checked against the database and the sweeps under way (`open_learn`), every frame against
the worker's limits, its image decoded against its header and, for a learn, its bytes
against the sweep and the stored visit (`check_frame`); a frame that passed is taken
(`take_frame`): a learn's held and extracted and answered `stored`, a localise one decided
and answered `decision`. The checks raise WireError; a learn refused for good keeps its
refusal (`HeldSweep.refuse`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import structlog

from offload.codec import WireError, decode_image, encode_image, pack
from offload.learn_store import extract_held, same_frame, stored_headings, taken
from offload.protocol import DecisionMsg, Frame, Stored
from offload.worker_replies import decision_fields
from offload.worker_sweeps import HeldSweep, HeldSweeps
from vision.db_read import extract_mismatch

log = structlog.get_logger("offload.worker")

# another robot's learn of the same new visit with a frame this recently is under way: a
# robot turns a frame every few seconds, and one silent this long has likely gone
LEARN_UNDER_WAY_S = 60.0


def read_only_here(path: Path) -> str:
    """What a worker serving `path` where it cannot be written says: at its start (logged,
    and printed by `offload serve`) and in each learn it refuses."""
    return (
        f"{path} is read-only here (its folder or the file cannot be written): learns are"
        " refused until it is writable (checked again at each learn, no restart needed), or"
        " serve a writable copy"
    )


def open_learn(
    st: HeldSweep, peer: str, f: Frame, db: Any, sweeps: HeldSweeps, config: Any
) -> None:
    """A learn's seq 0 from `peer`, before its frame is checked: `st.stored` is set to the
    stored visit's headings (None: a new visit), and a new visit is refused now where its
    end would be, after the whole turn: one another robot is teaching here right now, one
    into a database read-only here, or one into a database extracted with other settings
    than the worker's `config` (a `reextract` run while it serves: the robot turned all 36
    frames before the end refused it). Raises WireError (`HeldSweep.refuse`)."""
    assert f.place is not None and f.visit is not None
    st.stored = stored_headings(db, f.place, f.visit)
    if st.stored is None:
        other = sweeps.teaching(peer, f.place, f.visit, LEARN_UNDER_WAY_S)
        if other is not None:  # the first of the two to end stores the visit
            raise st.refuse(
                f"visit {f.place}/{f.visit} is being taught right now by another "
                f"robot (its sweep {other}): teach this place under another visit name"
            )
        was_read_only = db.read_only
        if not db.check_writable():  # at each learn: a folder made writable since is seen
            raise st.refuse(f"cannot learn {f.place}/{f.visit}: {read_only_here(db.path)}")
        if was_read_only:
            log.info("db_writable", db=str(db.path), said="learns are stored from now on")
        stored = db.extract_config()
        if stored is not None and not stored.matches(config.extract):
            raise st.refuse(extract_mismatch(db.path, stored, config))


def check_frame(
    st: HeldSweep,
    f: Frame,
    image: bytes,
    sweeps: HeldSweeps,
    db: Any,
    *,
    max_frames_per_sweep: int,
    max_pixels: int,
    max_learn_bytes: int,
) -> tuple[Any, bytes]:
    """The frame's limits (offload.worker.Worker's), its image decoded (checked against its
    header first), and for a learn the bytes to store, checked against the sweep and the
    stored visit in `db`; `sweeps` are all the worker holds, whose learn bytes count
    towards `max_learn_bytes`. Returns (the image decoded, the bytes to store: the frame's
    own for a localise). Raises WireError; a learn refused for good keeps its refusal
    (`HeldSweep.refuse`)."""
    if f.seq >= max_frames_per_sweep:
        raise WireError("too_large", f"a sweep takes at most {max_frames_per_sweep} frames")
    if f.width * f.height > max_pixels:
        raise WireError(
            "too_large",
            f"frame of {f.width}x{f.height} = {f.width * f.height} pixels > limit "
            f"{max_pixels} (offload serve --max-pixels)",
        )
    if f.mode == "learn":
        held = sweeps.held_bytes()
        if held + len(image) > max_learn_bytes:
            raise WireError(
                "too_large",
                f"learn frames held in memory would pass the worker's "
                f"{max_learn_bytes / 2**20:g} MiB (offload serve --max-learn-mb): "
                f"{held} bytes held; end the learn sweeps under way first",
            )
    img = decode_image(image, f.encoding, f.width, f.height)
    if f.mode != "learn":
        return img, image
    assert f.place is not None and f.visit is not None
    # The database stores encoded frames; raw ones are kept as lossless PNG.
    data = image if f.encoding in ("jpeg", "png") else encode_image(img, "png")
    for seq, (h, _) in enumerate(st.frames):
        if h == f.heading_deg:
            raise st.refuse(
                f"visit {f.place}/{f.visit}: heading {f.heading_deg:g} appears twice "
                f"(seq {seq} and {f.seq})",
            )
    if st.stored is not None and not same_frame(
        db, st.stored, f.place, f.visit, f.heading_deg, data
    ):
        raise st.refuse(taken(db, f.place, f.visit))
    return img, data


def take_frame(
    st: HeldSweep, f: Frame, img: Any, data: bytes, t0: float, config: Any, worker: str
) -> bytes:
    """Keep a checked frame and answer it from `worker` (its name): a learn's held (and
    extracted with `config`), a localise one decided. `t0` (time.perf_counter()) is when
    the frame's checks began, for its timings."""
    decode_ms = (time.perf_counter() - t0) * 1e3
    if st.mode == "learn":
        st.frames.append((f.heading_deg, data))
        st.held_bytes += len(data)
        if st.stored is None:  # a visit to write: extracted now, not all at its end
            st.held_bytes += extract_held(
                st, config, img if f.encoding in ("jpeg", "png") else None
            )
        reply = pack(
            Stored(sweep_id=f.sweep_id, seq=f.seq, worker=worker, frames_stored=len(st.frames))
        )
        log.info(
            "stored",
            sweep=f.sweep_id,
            robot=st.robot,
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
                **{**decision_fields(d), "timings_ms": timings},
                sweep_id=f.sweep_id,
                seq=f.seq,
                worker=worker,
            )
        )
        log.info(
            "decision",
            sweep=f.sweep_id,
            robot=st.robot,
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
