"""What robotctl says of a learn sweep told against the places taught before it (the
worker's reply: offload.learn_store `_told_before`), with what to do about it.

Told another place with confidence, a robot put down there would be told that one. Where
the place was taught before, the likelier cause is that the robot is not in the room it
was told it is in, so that is asked first; then one area, or more spots taught. Against a
single place nothing is told with confidence (no runner-up: vision.decide), which is said.
"""

from __future__ import annotations

import json
from typing import Any

from rich.console import Console
from rich.markup import escape

from robotd.words import counted


def told_before(console: Console, place: str | None, stored: dict[str, Any]) -> None:
    """Print what the learn sweep of `place` (the visit the worker `stored`) was told; a
    sweep too dark, clipped or bare to localise from (the worker's `exposure`) is warned
    of first, and then nothing told from it is said as if it were good news."""
    warned = _exposure(console, place, stored)
    t = stored.get("told_before")
    if not t:
        return  # the first place taught, or an older worker
    other = stored.get("lookalike")
    after = f"after {counted(t.get('frame'), 'frame')}"
    if other and stored.get("place_visits"):
        console.print(_not_here(place, other, after, stored))
    elif other:
        console.print(
            f"[bold yellow]look-alike[/]: against the places taught before, this sweep was"
            f" told {other} with confidence {after}: from here {place} looks like {other}."
            f" If they are one open space, {_area(place, other, stored)} on the worker's"
            f" database DB; otherwise teach {place} from more spots{_CHECK}"
        )
    elif t.get("confident") == place:
        console.print(f"before it was stored, this sweep was told {place} {after}")
    elif warned:
        return  # told nothing: from frames with nothing to tell, not a place unlike others
    elif stored.get("places_before") == 1 and t.get("answer") is not None:
        console.print(_alone(place, t["answer"]))
    else:
        console.print(
            "no place taught before was told with confidence from this sweep"
            + ("" if t.get("answer") is None else f" (best {t['answer']})")
        )


_CHECK = " (`offload db lookalikes --db DB` checks every visit)"


def _exposure(console: Console, place: str | None, stored: dict[str, Any]) -> bool:
    """Warn of a sweep too dark, clipped or bare to localise from (vision.exposure, the
    worker's `exposure`; an older worker sends none); whether it warned."""
    from vision.exposure import SweepExposure

    name = f"{place}/{stored.get('visit')}"
    seen = SweepExposure.from_dict(stored.get("exposure"))
    said = None if seen is None else seen.said(name)
    if said:
        console.print(
            f"[bold yellow]warning[/]: {escape(said)}. `offload db remove {escape(name)} --db DB`"
            " on the worker's database DB takes this visit out: teach it again once the"
            " frames are fit"
        )
    return bool(said)


def _not_here(place: str | None, other: str, after: str, stored: dict[str, Any]) -> str:
    """A place taught before, its new sweep told another: is the robot where it was told?"""
    visits = counted(stored["place_visits"], "visit")
    return (
        f"[bold yellow]is the robot in {place}?[/] the sweep looked like {other}: it was told"
        f" {other} with confidence {after}, though {place} is taught already ({visits})."
        f" If the robot is in {other}, `offload db remove {place}/{stored.get('visit')} --db DB`"
        f" on the worker's database DB takes this visit out: teach {place} again with the robot"
        f" in {place}. If it is in {place} and the two are one open space,"
        f" {_area(place, other, stored)}; otherwise teach {place} from more spots{_CHECK}"
    )


def _alone(place: str | None, only: str) -> str:
    """Against a single place taught before, which nothing is told with confidence."""
    return (
        f"against {only} alone, the only place taught before, no sweep is told anything with"
        f" confidence (one place has no runner-up to compare it with): from the second place"
        f" taught on, each learn says whether {place or 'its place'} looks like another"
    )


def _area(place: str | None, other: str, stored: dict[str, Any]) -> str:
    """The command that makes `place` and `other` one area: where one of the two is in an
    area already, the other joins it (naming both with another area would take that one
    out of its own)."""
    theirs, mine = stored.get("lookalike_area"), stored.get("place_area")
    if theirs:
        return _join(place, theirs, other)
    if mine:
        return _join(other, mine, place)
    return f"`offload db area --db DB {place} {other} --area NAME`"


def _join(place: str | None, area: str, member: str | None) -> str:
    """The command that puts `place` in `area`, where `member` is already."""
    return (
        f"`offload db area --db DB {place} --area {escape(json.dumps(area))}` ({member} is in"
        f" {escape(area)} already)"
    )
