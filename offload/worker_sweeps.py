"""The sweeps an offload worker holds: each one's state, and the table that bounds them.

`HeldSweep` is one sweep as the worker (offload.worker) keeps it between its requests:
the replies given, a learn's frames and features held, a refusal or a final kept to
answer again. `HeldSweeps` maps (peer, sweep_id) to them and keeps the table within the
worker's limits: the learn bytes held over all sweeps, room made for a new sweep
(`evict_for`), and the idle ones dropped (`expire`). Its lines name the robot as the lab
does (`robot=`: the NAME of its robots/NAME.key, `HeldSweeps.robot_name`).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import structlog

from offload.codec import WireError, pack
from offload.protocol import ErrorCode, Final

log = structlog.get_logger("offload.worker")


@dataclass
class HeldSweep:
    """One sweep between its requests (module docstring); learn fields stay empty for a
    localise sweep, which has its `vsweep`."""

    mode: str
    place: str | None
    visit: str | None
    robot: str = ""  # as the logs name it (HeldSweeps.robot_name), "" without CURVE
    next_seq: int = 0
    replies: dict[int, bytes] = field(default_factory=dict)
    frames: list[tuple[float, bytes]] = field(default_factory=list)  # learn
    # learn: each frame's vision.extract.Features as it arrived, extracted with `extract`
    features: list[Any] = field(default_factory=list)
    extract: Any = None
    held_bytes: int = 0  # learn: frames and features held, towards max_learn_bytes
    # learn of a visit already stored: its headings (every frame so far is the stored one)
    stored: list[float] | None = None
    refused: tuple[ErrorCode, str] | None = None  # a learn refused for good: answered again
    # learn: (configuration, visit prepared, told_before) kept while the database is busy
    prepared: tuple[Any, Any, dict[str, Any]] | None = None
    vsweep: Any = None  # vision.session.Sweep while localising
    # learn: its end is with the learn thread; who to answer when it is done (routes)
    ending: bool = False
    waiters: list[Any] = field(default_factory=list)
    final: bytes | None = None
    touched: float = field(default_factory=time.monotonic)
    started: float = field(default_factory=time.monotonic)

    def refuse(self, message: str) -> WireError:
        """A learn refused for good: its frames dropped, the refusal kept for every later
        request of the sweep (a refused seq 0 leaves no sweep to keep it in)."""
        self.refused = ("db_error", message)
        self.frames, self.features, self.held_bytes, self.prepared = [], [], 0, None
        return WireError("db_error", message)

    def finish(self, final: Final) -> bytes:
        """The sweep's final, logged and kept: a repeated end answers it again."""
        log.info(
            "sweep_final",
            sweep=final.sweep_id,
            robot=self.robot,
            mode=self.mode,
            frames=self.next_seq,
            best=final.decision.best_place if final.decision else None,
            status=final.decision.status if final.decision else "stored",
            seconds=round(time.monotonic() - self.started, 2),
        )
        self.final = pack(final)
        return self.final


class HeldSweeps(dict[tuple[str, str], HeldSweep]):
    """(peer, sweep_id) -> HeldSweep: the peer is the robot's authenticated CURVE key
    (z85), "" without CURVE, so a robot never reaches another's sweep by its id.
    `robot_name` names a peer in the logs: `short` until the serving loop gives it the
    authorised keys' names (offload.authorised `name_of`)."""

    def __init__(self, robot_name: Callable[[str], str] | None = None) -> None:
        super().__init__()
        self.robot_name: Callable[[str], str] = robot_name or short

    def held_bytes(self) -> int:
        """The learn frames and features held over all sweeps, in bytes."""
        return sum(s.held_bytes for s in self.values())

    def evict_for(self, peer: str) -> None:
        """Make room for a sweep `peer` opens: drop the least recently used sweep of the
        robot holding the most (the opener counting its new one), so a robot that opens
        sweeps without ending them drops its own, not another robot's live one. A finished
        sweep goes first (it is kept only to answer a repeated end, which a replay answers
        as well), and a sweep being stored never: the learn thread answers it. Without
        CURVE every robot is the peer "", and this is the least recently used sweep of all.
        Only a live sweep dropped is a warning (its robot has to replay it); a finished one
        dropped is a debug line."""
        held = Counter(k[0] for k in self)
        held[peer] += 1
        victim = min(
            self,
            key=lambda k: (
                self[k].ending,
                self[k].final is None,
                -held[k[0]],
                self[k].touched,
            ),
        )
        finished = self[victim].final is not None
        # a finished sweep's eviction is routine once max_sweeps are held (a soak: 702 an
        # hour at info), a live one's costs its robot a replay
        (log.debug if finished else log.warning)(
            "sweep_evicted",
            sweep=victim[1],
            robot=self[victim].robot,
            reason="max_sweeps",
            finished=finished,
        )
        del self[victim]

    def teaching(self, peer: str, place: str, visit: str, within_s: float) -> str | None:
        """The sweep id of another robot's learn of `place`/`visit` under way here (not
        refused, not finished, its end being stored or a frame within `within_s`), or None.
        Robots are told apart by their CURVE keys: without CURVE (peer "") none is."""
        now = time.monotonic()
        for (p, sweep_id), st in self.items():
            if (
                peer
                and p
                and p != peer
                and st.mode == "learn"
                and (st.place, st.visit) == (place, visit)
                and st.refused is None
                and st.final is None
                and (st.ending or now - st.touched < within_s)
            ):
                return sweep_id
        return None

    def expire(self, ttl_s: float) -> None:
        """Drop the sweeps idle for `ttl_s` seconds, but not a learn whose end is with the
        learn thread: queued behind other learns or a slow disk, it is still the robot's
        (a repeated end waits for its final), and idle only once that is answered."""
        now = time.monotonic()
        idle = [k for k, st in self.items() if not st.ending and now - st.touched > ttl_s]
        for key in idle:
            log.info("sweep_expired", sweep=key[1], robot=self[key].robot)
            del self[key]


def short(peer: str) -> str:
    """A peer's key as logged where no name is known: its first 8 characters (enough to
    tell robots apart), "" without CURVE."""
    return peer[:8]
