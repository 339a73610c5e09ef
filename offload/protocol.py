"""The offload wire schema: versioned, frozen pydantic models, one per message kind.

Every message is a msgpack map with ``v`` (protocol version) and ``kind``; the codec
(`offload.codec`) turns them into ZeroMQ multipart messages. A ``frame`` message is the
only one with a second part: the image bytes travel as their own ZeroMQ frame, never
inside the msgpack header (pyzmq serialization howto: small header + zero-copy payload).

Robot -> worker: hello, frame, end.   Worker -> robot: welcome, stored, decision, final, error.
A pool's backend (broker <-> worker) adds two one-byte frames of its own: READY, HEARTBEAT.
See docs/protocol.md for the byte-level layout.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
    model_validator,
)

from vision.names import check_name

# 2: a decision carries the evidence its rule asked for (agreement, view_deg) and the area
# answer (area, area_ratio, area_safe)
PROTOCOL_VERSION: Literal[2] = 2

# Sweep ids name spool folders on the robot, so they are restricted to filename-safe text.
SWEEP_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
# Place and visit names become dataset folders (`offload db export`): one rule for both
PlaceName = Annotated[str, AfterValidator(lambda n: check_name(n, "place"))]
VisitName = Annotated[str, AfterValidator(lambda n: check_name(n, "visit"))]
SweepId = Annotated[str, Field(pattern=SWEEP_ID_RE.pattern)]
Mode = Literal["learn", "localise"]
Encoding = Literal["jpeg", "png", "gray8", "bgr8"]
ErrorCode = Literal[
    "bad_message",  # not msgpack, not a map, unknown/missing/mistyped fields, wrong part count
    "bad_version",  # v is not PROTOCOL_VERSION
    "too_large",  # header, image or pixels over the worker's limit, a sweep too long, or
    # the learn frames held in memory over the worker's budget
    "bad_image",  # image bytes do not decode, or decode to another size
    "unknown_sweep",  # the worker holds no state for this sweep: replay it from seq 0
    "out_of_order",  # a seq beyond the next expected one: resend from expected_seq
    "sweep_conflict",  # same sweep id, different mode/place/visit
    "no_worker",  # (broker) no live worker to take the message
    "db_error",  # the database refused the visit
    "busy",  # the database is locked by another process; the worker still holds the sweep:
    # send the same end again after a pause
    "internal",  # a bug in the worker; it stays up
]
# A pool broker's `no_worker` message begins so; an older broker's is this alone, a newer
# one adds why and what to do (offload.pool, said by offload.linkcheck)
NO_WORKER_MESSAGE = "no offload worker has joined the pool"


def _to_tuple(value: Any) -> Any:
    # msgpack has one array type; strict pydantic wants a tuple for fixed-length fields.
    return tuple(value) if isinstance(value, list) else value


Odometry = Annotated[tuple[float, float, float], BeforeValidator(_to_tuple)]


class _Msg(BaseModel):
    """Common base: frozen, strict types, unknown fields rejected, version checked."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)
    v: Literal[2] = PROTOCOL_VERSION


# --- robot -> worker ------------------------------------------------------------------
class Hello(_Msg):
    """A liveness probe; any worker answers `Welcome`."""

    kind: Literal["hello"] = "hello"
    client: str = Field(default="", max_length=128)


class Frame(_Msg):
    """Header of one captured frame; the encoded image is the message's second part."""

    kind: Literal["frame"] = "frame"
    sweep_id: SweepId
    seq: int = Field(ge=0, le=100_000)
    mode: Mode
    place: PlaceName | None = None  # learn only
    visit: VisitName | None = None  # learn only
    heading_deg: float = Field(allow_inf_nan=False)
    odometry: Odometry | None = None  # (x_mm, y_mm, theta_deg) from ARCOS
    capture_time: float = Field(default=0.0, allow_inf_nan=False)  # unix seconds on the robot
    encoding: Encoding = "jpeg"
    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    nbytes: int = Field(ge=0)  # length of the image part, checked by the codec

    @model_validator(mode="after")
    def _learn_needs_names(self) -> Frame:
        if self.mode == "learn" and (self.place is None or self.visit is None):
            raise ValueError("a learn frame needs place and visit")
        if self.mode == "localise" and (self.place is not None or self.visit is not None):
            raise ValueError("a localise frame takes no place or visit")
        return self


class End(_Msg):
    """The sweep is complete: `frame_count` frames, seq 0 .. frame_count-1."""

    kind: Literal["end"] = "end"
    sweep_id: SweepId
    frame_count: int = Field(ge=0, le=100_001)


# --- worker -> robot ------------------------------------------------------------------
# a welcome's places take up to ~52 KiB of its 64 KiB: the pool's names fit beside them
MAX_POOL_NAMES = 16


class PoolInfo(BaseModel):
    """What a pool broker knows of its workers, added to the welcome one of them gave."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)
    workers_up: int = Field(ge=0)
    workers: list[str] = Field(default_factory=list, max_length=MAX_POOL_NAMES)  # sorted


class Welcome(_Msg):
    """Answer to `Hello`: who answered and its limits; through a pool broker, `pool` too.
    A welcome without `pool` (a worker's own, or an older broker's) reads as before."""

    kind: Literal["welcome"] = "welcome"
    worker: str
    max_image_bytes: int
    places: list[str] = Field(default_factory=list)
    pool: PoolInfo | None = None

    @model_serializer(mode="wrap")
    def _no_pool_key(self, to_dict: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # A robot of before `pool` refuses an unknown field: a worker's own welcome (no
        # pool) must stay the map it was, with no `pool: nil`.
        out: dict[str, Any] = to_dict(self)
        if out.get("pool") is None:
            out.pop("pool", None)
        return out


class DecisionFields(BaseModel):
    """The fields of `vision.decide.Decision`, as they travel on the wire."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)
    frame_count: int
    scores: dict[str, float]
    ranking: list[str]
    best_place: str | None
    ratio: float | None
    status: Literal["not_yet", "confident", "unknown"]
    safe: bool
    confidence: float
    heading_deg: float | None
    agreement: float | None = None
    view_deg: float | None = None
    area: str | None = None
    area_ratio: float | None = None
    area_safe: bool = False
    timings_ms: dict[str, float]


class Stored(_Msg):
    """Answer to a learn frame: it decoded and is held until `End`."""

    kind: Literal["stored"] = "stored"
    sweep_id: SweepId
    seq: int
    worker: str
    frames_stored: int


class DecisionMsg(DecisionFields):
    """Answer to a localise frame: the incremental decision after this frame."""

    v: Literal[2] = PROTOCOL_VERSION
    kind: Literal["decision"] = "decision"
    sweep_id: SweepId
    seq: int
    worker: str


class Final(_Msg):
    """Answer to `End`: the final decision (localise) or the stored visit (learn)."""

    kind: Literal["final"] = "final"
    sweep_id: SweepId
    mode: Mode
    worker: str
    frame_count: int
    decision: DecisionFields | None = None  # localise
    visit: dict[str, Any] | None = None  # learn: vision.database.VisitInfo as a dict


class Error(_Msg):
    """Answer to a message the worker could not use; the worker stays up."""

    kind: Literal["error"] = "error"
    code: ErrorCode
    message: str
    sweep_id: str | None = None
    seq: int | None = None
    expected_seq: int | None = None  # with out_of_order: resend from here
    worker: str = ""


Request = Hello | Frame | End
Reply = Welcome | Stored | DecisionMsg | Final | Error
Message = Request | Reply

KINDS: dict[str, type[BaseModel]] = {
    m.model_fields["kind"].default: m
    for m in (Hello, Frame, End, Welcome, Stored, DecisionMsg, Final, Error)
}
REQUEST_KINDS = frozenset({"hello", "frame", "end"})


# Pool backend (offload.pool's broker <-> offload.pool_worker's worker): worker -> broker
# ``[READY]`` (on connecting), ``[HEARTBEAT]`` or ``[client_id, peer, reply]``; broker ->
# worker ``[HEARTBEAT]`` or ``[client_id, peer, header, (image)]``, where `peer` is the
# robot's z85 public key, empty without CURVE (before December 2026 there was no `peer`
# part: a worker and broker of different layouts say so in their answers).
READY = b"\x01"
HEARTBEAT = b"\x02"
