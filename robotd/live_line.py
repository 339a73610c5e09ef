"""robotctl's live line of a job on a terminal: one column laid out for the width it is
drawn at, so a narrow terminal cuts the free text, not the frame count or the timer
(robotd.progress draws it; the piped line, a whole line a frame, is `said`'s `best`)."""

from __future__ import annotations

from typing import Any, TypedDict

from rich.console import Console, ConsoleOptions, RenderResult
from rich.measure import Measurement
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
)
from rich.text import Text

from robotd.status_view import fmt_ratio


class Said(TypedDict):
    """said()'s words, the progress task's fields."""

    best: str
    place: str
    lead: str
    detail: str


def said(ev: dict[str, Any]) -> Said:
    """A decision event's words, as the progress task's fields (all "" before the first
    decision): `best`, the piped line's as it always was (best place, ratio, agreement,
    SAFE, area); and the live line's parts (LiveLine) by how much they matter: `place`,
    `lead` (its ratio and SAFE) and `detail` (the area, then the agreement), which a narrow
    terminal cuts first. The area comes first in `detail`: --stop-on area stops on it."""
    if not ev:
        return Said(best="", place="", lead="", detail="")
    agreement = ev.get("agreement")
    agree = (
        "" if agreement is None else f"agree {100 * agreement:.0f}% over {ev['view_deg']:.0f} deg"
    )
    safe = "  SAFE" if ev.get("safe") else ""
    area = f"area {ev['area']}{' SAFE' if ev.get('area_safe') else ''}" if ev.get("area") else ""
    ratio = f"ratio {fmt_ratio(ev.get('ratio'))}"
    place = str(ev.get("best_place") or "-")  # none before a frame matches anything
    return Said(
        best="  ".join(x for x in (f"best {place}", ratio, agree) if x)
        + safe
        + (f"  {area}" if area else ""),
        place=place,
        lead=ratio + safe,
        detail="  ".join(x for x in (area, agree) if x),
    )


# The live bar's cells: rich's 40 where there is room, none at all where fewer than 10 are
# left; a place name is cut to no fewer than PLACE_MIN cells, a detail shown in no fewer
# than DETAIL_MIN (fewer would be little more than its ellipsis).
BAR_MIN, BAR_MAX, PLACE_MIN, DETAIL_MIN = 10, 40, 12, 8


class LiveLine(ProgressColumn):
    """The live line as one column, laid out for the width it is drawn at. rich's table, a
    column a field, shared a narrow terminal out among them and cut the frame count and the
    timer first (at 80 columns `job 29 local… best kitchen  ratio 0.16  agree 100% over 63
    deg  area ground fl…`). Here the job id, frames M/N, the elapsed time and the best
    place's ratio and SAFE are always whole, and what room is left goes, in turn, to the
    best place's name (cut to no fewer than PLACE_MIN cells), the job's kind (a learn's
    place name), BAR_MIN cells of bar, the free text (area, agreement) and the rest of the
    bar. A `note` (a worker that does not answer, robotd.follow_quiet) comes after the best
    place: its words before " (" always whole (`NO ANSWER for 7 s`), the rest where room is
    left after the place's name and the job's kind. The task's fields: `job` ("job 12"),
    `note` and said()'s."""

    def render(self, task: Task) -> _Fitted:
        return _Fitted(task)


_DESC, _FRAMES, _ELAPSED = (
    TextColumn("[bold]{task.description}"),
    MofNCompleteColumn(),
    TimeElapsedColumn(),
)


class _Fitted:
    """LiveLine's line for one task, a space between its fields."""

    def __init__(self, task: Task) -> None:
        self.task = task

    def fields(self, width: int) -> list[Text | int]:
        """The line's fields at `width` (0: the least it can be), the bar as its width."""
        t, f = self.task, self.task.fields
        desc, frames, elapsed = _DESC.render(t), _FRAMES.render(t), _ELAPSED.render(t)
        head, place, lead = len(f["job"]), Text(f["place"]), f["lead"]
        detail = Text(f"  {f['detail']}") if f["detail"] else Text()
        best = len(f"best   {lead}") + 1 if lead else 0  # and the place's name
        place_w = min(place.cell_len, PLACE_MIN) if lead else 0
        note = (
            Text(f"  {f['note']}" if lead else f["note"], style="yellow") if f.get("note") else None
        )
        note_w = len(note.plain.split(" (")[0]) if note else 0  # never cut
        left = width - (head + 1 + frames.cell_len + 1 + elapsed.cell_len + best + place_w)
        left -= note_w + (0 if lead or not note else 1)

        def take(most: int, least: int = 0) -> int:
            """Up to `most` cells of what is left; none where fewer than `least` are."""
            nonlocal left
            got = max(0, min(most, left)) if left >= least else 0
            left -= got
            return got

        place_w += take(place.cell_len - place_w) if lead else 0
        desc_w = head + take(desc.cell_len - head)
        note_w += take(note.cell_len - note_w) if note else 0
        bar_w = take(BAR_MIN + 1, BAR_MIN + 1)  # its space before it included
        detail_w = take(detail.cell_len, DETAIL_MIN + 2) if detail else 0
        bar_w += take(BAR_MAX - BAR_MIN) if bar_w else 0
        if desc_w < desc.cell_len:
            # the job id stays whole: the kind cut after it with an ellipsis, or left out
            cut = desc_w >= head + 2
            desc.truncate(desc_w if cut else head, overflow="ellipsis" if cut else "crop")
        line: list[Text | int] = [desc, bar_w - 1] if bar_w else [desc]
        line.append(frames)
        if lead:
            place.truncate(place_w, overflow="ellipsis")
            best_text = Text.assemble("best ", place, f"  {lead}")
            if note:
                note.truncate(note_w, overflow="ellipsis")
                best_text.append_text(note)
            if detail_w:
                detail.truncate(detail_w, overflow="ellipsis")
                best_text.append_text(detail)
            line.append(best_text)
        elif note:
            note.truncate(note_w, overflow="ellipsis")
            line.append(note)
        return [*line, elapsed]

    def __rich_measure__(self, console: Console, options: ConsoleOptions) -> Measurement:
        def cells(fields: list[Text | int]) -> int:
            return sum(x if isinstance(x, int) else x.cell_len for x in fields) + len(fields) - 1

        return Measurement(cells(self.fields(0)), cells(self.fields(options.max_width)))

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        parts: list[Text] = []
        for field in self.fields(options.max_width):
            if isinstance(field, Text):
                parts.append(field)
                continue
            bar, drawn = BarColumn(bar_width=field).render(self.task), Text()
            for seg in console.render(bar, options.update_width(field)):
                drawn.append(seg.text, seg.style)
            drawn.set_length(field)  # without colours rich leaves the bar's rest undrawn
            parts.append(drawn)
        # narrower than the fields that are never cut (under 50 columns or so): cropped
        yield Text(" ", no_wrap=True, overflow="crop", end="").join(parts)
