"""The dataset layout: DATASET/<place>/<visit>/<heading>.jpg|png, heading in whole degrees.

`scan` checks the whole folder's layout before anything is extracted or written: a bad
name, a missing heading, an unreadable file or one frame file in two visits (a symlinked or
hard-linked copy: a visit benched against itself) is refused with an error naming the file
and how to put it right. What file managers leave behind (hidden files such as .DS_Store,
Thumbs.db, desktop.ini) is skipped at every level, and so are notes (.txt, .md). A visit
folder may also hold `truth.json` (ground truth written by the renderer, see docs/world.md),
and DATASET/dataset.json the renderer's settings and the places' `areas`. `frame_sizes`
then reads every frame's header (its size, and that the file is whole), a few bytes a
frame: a frame larger than a worker takes, or one cut short, is refused before minutes of
extraction; a frame whose data is damaged within is found only as it is decoded.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import unicodedata
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

from robotd.errors import DatasetError
from vision.image_header import JPEG_END, PNG_END, PNG_SIGNATURE, HeaderError, header_size
from vision.names import NAME_RULE, is_name

FRAME_RE = re.compile(r"^(\d{1,3})\.(jpg|jpeg|png)$", re.IGNORECASE)
EXTRA_FILES = {"truth.json"}
# what Windows' Explorer writes beside images (macOS's .DS_Store is hidden, skipped as such)
OS_FILES = {"thumbs.db", "desktop.ini"}
# a lab's notes, skipped at every level (and dataset.json, manifests, at the top)
NOTE_SUFFIXES = (".md", ".txt")
# The largest frame, width x height, a worker takes unless told otherwise (offload serve
# --max-pixels and offload.worker.DEFAULT_MAX_PIXELS take this number): SIFT's time and memory
# grow with the pixels (a visit of 12-megapixel photos took 436 s and 4.25 GB to import).
MAX_PIXELS = 1920 * 1080


class Truth(TypedDict, total=False):
    """A visit's truth.json, as the renderer writes it (docs/world.md); what the benchmark
    reads of it is checked (`_check_truth`), the rest is kept as it is."""

    place: str
    visit: str
    mode: str
    source_panorama: str
    frame: str
    x_m: float
    y_m: float
    world_x_m: float
    world_y_m: float
    level: str
    start_heading_deg: float
    headings_deg: list[float]
    pitch_deg: float
    roll_deg: float
    parallax: bool
    env_change: bool


@dataclass(frozen=True)
class VisitDir:
    place: str
    visit: str
    path: Path
    frames: tuple[tuple[int, Path], ...]  # (heading_deg, file), sorted by heading
    truth: Truth = field(default_factory=Truth)

    def load(self) -> list[tuple[float, bytes]]:
        return [(float(h), p.read_bytes()) for h, p in self.frames]


def scan(root: str | Path, step_deg: int = 10) -> list[VisitDir]:
    """Every visit of the dataset at `root`, validated. Raises DatasetError."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root}: a file, not a dataset folder (<place>/<visit>/000.jpg)")
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset folder")
    expected = set(range(0, 360, step_deg))
    visits: list[VisitDir] = []
    for place_dir in _entries(root):
        if not place_dir.is_dir():
            if place_dir.suffix.lower() in (".json", *NOTE_SUFFIXES):
                continue  # dataset-level notes and manifests
            raise DatasetError(f"{place_dir}: expected a place folder, found a file")
        _check_name(place_dir, "place")
        for visit_dir in _entries(place_dir):
            if not visit_dir.is_dir():
                if visit_dir.suffix.lower() in NOTE_SUFFIXES:
                    continue  # a place's notes
                raise DatasetError(f"{visit_dir}: expected a visit folder, found a file")
            _check_name(visit_dir, "visit")
            visits.append(_scan_visit(place_dir.name, visit_dir, expected))
        if not any(v.place == place_dir.name for v in visits):
            raise DatasetError(f"{place_dir}: place has no visit folders")
    if not visits:
        raise DatasetError(f"{root}: no places found (expected DATASET/<place>/<visit>/000.jpg)")
    _check_distinct(visits)
    return visits


def _entries(folder: Path) -> list[Path]:
    """A folder's entries, sorted, without hidden files and the OS's (`OS_FILES`)."""
    return sorted(
        p for p in folder.iterdir() if not p.name.startswith(".") and p.name.lower() not in OS_FILES
    )


def _check_distinct(visits: Sequence[VisitDir]) -> None:
    """DatasetError naming a frame file that is another's too (the same inode: a symlinked
    visit folder or frame, a hard link): such a visit would be a query against its own
    frames, found with a certainty no robot put down again could have."""
    seen: dict[tuple[int, int], Path] = {}
    for v in visits:
        for _, path in v.frames:
            try:
                st = path.stat()
            except OSError as err:
                raise DatasetError(f"{path}: unreadable ({err.strerror})") from err
            other = seen.setdefault((st.st_dev, st.st_ino), path)
            if other != path:
                raise DatasetError(
                    f"{path}: the same file as {other} (a symlink or hard link): each visit "
                    "must be a sweep of its own"
                )


def _check_name(path: Path, what: str) -> None:
    """DatasetError naming a folder whose name breaks the rule (it travels in a learn's
    frames and becomes a folder again on export), with a spelling that keeps it."""
    if not is_name(path.name):
        said = f"{path}: bad {what} name {path.name!r} ({NAME_RULE}): rename the folder"
        allowed = allowed_spelling(path.name)
        if allowed is not None:
            said += f", e.g. {allowed!r}"
        raise DatasetError(said)


def allowed_spelling(name: str) -> str | None:
    """`name` spelled by the rule, where it can be (accents dropped, spaces and other
    characters as '-'): 'Room 101' -> 'Room-101', 'küche' -> 'kuche'; None where nothing of
    it is left."""
    ascii_name = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode()
    spelled = re.sub(r"[^A-Za-z0-9_.\-]+", "-", ascii_name).strip("-_.")
    return spelled if spelled and is_name(spelled) else None


def _scan_visit(place: str, visit_dir: Path, expected: set[int]) -> VisitDir:
    frames: dict[int, Path] = {}
    truth: Truth = {}
    truth_file = None
    for f in _entries(visit_dir):
        if f.name in EXTRA_FILES:
            try:
                truth = json.loads(f.read_text())
            except (OSError, ValueError) as err:
                raise DatasetError(f"{f}: not valid JSON: {err}") from err
            truth_file = f
            continue
        if f.suffix.lower() in NOTE_SUFFIXES and not f.is_dir():
            continue  # a visit's notes
        m = FRAME_RE.match(f.name)
        if not m:
            last = max(expected)
            raise DatasetError(
                f"{f}: bad frame name: a frame is named by its heading in whole degrees, "
                f"000.jpg, {min(expected - {0}, default=0):03d}.jpg ... {last:03d}.jpg "
                "(.jpeg or .png too; notes .txt or .md): rename a camera's IMG_0000.JPG ... "
                "by the heading each was taken at"
            )
        heading = int(m.group(1))
        if heading not in expected:
            raise DatasetError(_off_grid(f, heading, expected))
        if heading in frames:
            raise DatasetError(f"{f}: heading {heading} appears twice ({frames[heading].name})")
        frames[heading] = f
    missing = sorted(expected - frames.keys())
    if not frames:
        raise DatasetError(
            f"{visit_dir}: empty visit folder (expected 000.jpg ... {max(expected):03d}.jpg)"
        )
    if missing:
        shown = ", ".join(f"{h:03d}" for h in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise DatasetError(f"{visit_dir}: missing heading(s) {shown}")
    if truth_file is not None:
        _check_truth(truth_file, truth, len(frames))
    return VisitDir(place, visit_dir.name, visit_dir, tuple(sorted(frames.items())), truth)


def _off_grid(f: Path, heading: int, expected: set[int]) -> str:
    """Why a frame's heading is refused, and the way forward: a sweep at a finer step
    (72 frames at 5 deg) keeps every n-th frame, or is taken with the finer step
    throughout (score.step_deg, which the worker and robotd's sweep.step_deg must share)."""
    step = min(expected - {0}, default=360)
    said = f"{f}: heading {heading} is not one of 0, {step}, ... {max(expected)}"
    headings = [
        int(m.group(1)) for p in _entries(f.parent) if (m := FRAME_RE.match(p.name)) is not None
    ]
    finer = math.gcd(step, *headings)
    if finer < step and sorted(set(headings)) == list(range(0, 360, finer)):
        every = step // finer
        said += (
            f": the visit holds a frame every {finer} deg ({len(headings)} frames), a sweep "
            f"one every {step}: keep every {every}{'nd' if every == 2 else 'th'} frame (000, "
            f"{step:03d}, ... {max(expected):03d}) and move the others out, or take every visit "
            f"at {finer} deg and use --config default+score.step_deg={finer} (a worker served "
            f"with it; robotd's sweep.step_deg {finer}, sweep.frames {360 // finer})"
        )
    else:
        said += f" (a frame every {step} deg)"
    return said


def _number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_truth(path: Path, doc: object, frames: int) -> None:
    """DatasetError naming `path` and the field unless what the benchmark reads of a
    truth.json is of its kind: an object whose `start_heading_deg`, `world_x_m` and
    `world_y_m` (the two together) are numbers, `level` a name, `headings_deg` a number
    for each of the visit's `frames` in heading order (a hand-written one cut short
    was an IndexError after the whole extraction)."""
    if not isinstance(doc, dict):
        raise DatasetError(f"{path}: expected a JSON object, found {json.dumps(doc)[:40]}")
    for key in ("start_heading_deg", "world_x_m", "world_y_m"):
        if key in doc and not _number(doc[key]):
            raise DatasetError(f"{path}: {key} {json.dumps(doc[key])[:40]} is not a number")
    if ("world_x_m" in doc) != ("world_y_m" in doc):
        raise DatasetError(f"{path}: world_x_m and world_y_m go together (a position)")
    if "level" in doc and not isinstance(doc["level"], str):
        raise DatasetError(f"{path}: level {json.dumps(doc['level'])[:40]} is not a name")
    headings = doc.get("headings_deg")
    if headings is not None and (
        not isinstance(headings, list)
        or len(headings) != frames
        or not all(_number(h) for h in headings)
    ):
        raise DatasetError(
            f"{path}: headings_deg must be {frames} numbers, one for each frame in heading "
            f"order; found {json.dumps(headings)[:40]}"
        )


def dataset_json(root: str | Path) -> dict[str, Any]:
    """The dataset's dataset.json (empty where it has none); DatasetError naming it unless
    it is a JSON object."""
    meta = Path(root) / "dataset.json"
    if not meta.exists():
        return {}
    try:
        doc = json.loads(meta.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{meta}: unreadable ({err})") from err
    if not isinstance(doc, dict):
        raise DatasetError(
            f'{meta}: expected a JSON object ({{"hfov_deg": ..., "areas": ...}}), '
            f"found {json.dumps(doc)[:40]}"
        )
    return doc


def dataset_areas(root: str | Path, visits: Sequence[VisitDir]) -> dict[str, str]:
    """place -> area, as the dataset's dataset.json says (`areas`), else none. Raises
    DatasetError naming it unless it maps names to names, all of places among `visits`
    (the dataset's, `scan`): import and bench refuse the same."""
    meta = Path(root) / "dataset.json"
    areas = dataset_json(root).get("areas") or {}
    if not isinstance(areas, dict) or not all(
        isinstance(k, str) and isinstance(v, str) and v for k, v in areas.items()
    ):
        raise DatasetError(f"{meta}: areas must map place names to area names")
    strays = sorted(set(areas) - {v.place for v in visits})
    if strays:
        raise DatasetError(f"{meta}: areas name places it lacks: {strays}")
    return areas


def frame_encoding(data: bytes) -> str:
    return "png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "jpeg"


def nominal_headings(headings: Sequence[float], step_deg: int = 10) -> list[int] | None:
    """The file names of a sweep's frames: each heading (odometry, within half a step of
    its nominal one) to the nearest multiple of `step_deg`; None unless that gives every one
    of 0, step, ... 360 - step exactly once."""
    names = [round(h / step_deg) * step_deg % 360 for h in headings]
    return names if sorted(names) == list(range(0, 360, step_deg)) else None


def write_dataset(
    out: str | Path,
    visits: Sequence[tuple[str, str, Sequence[float]]],
    frames: Callable[[str, str], Sequence[bytes]],
    info: dict[str, object],
    step_deg: int = 10,
) -> Path:
    """Write the (place, visit, frame headings) of `visits`, their images from `frames`
    (place, visit -> image bytes in heading order; read one visit at a time), as a dataset
    at `out` with `info` as its dataset.json: all or nothing (checked first, written beside
    `out`, then renamed). A visit whose sweep is not one frame at each of 0, step, ... (a
    shorter sweep), or a name the layout cannot hold, is refused by name."""
    out = Path(out)
    if out.exists():
        raise DatasetError(f"{out}: already exists (export into a new folder)")
    if not out.parent.is_dir():
        raise DatasetError(f"{out}: no folder {out.parent} to export into")
    if not visits:
        raise DatasetError(f"{out}: no visits to export")
    problems, named, misnamed = [], [], False
    for place, visit, headings in visits:
        bad = [n for n in (place, visit) if not is_name(n)]
        names = nominal_headings(headings, step_deg)
        if bad:
            problems.append(f"{place}/{visit}: name {bad[0]!r} cannot be a folder name")
            misnamed = True
        elif names is None:
            problems.append(
                f"{place}/{visit}: its {len(headings)} frames are not one at each of 0, "
                f"{step_deg}, ... {360 - step_deg} deg"
            )
        else:
            named.append((place, visit, names))
    if problems:
        rule = f" (a name is {NAME_RULE})" if misnamed else ""
        if len(problems) < len(visits):  # the ways to export the others
            rule += "; `offload db remove PLACE/VISIT --db DB` takes a visit out"
            if not misnamed:
                rule += ", or `offload db export --skip-part-turns` leaves the part turns out"
        raise DatasetError("cannot export: " + "; ".join(problems) + rule)
    partial = out.with_name(f".{out.name}.partial-{os.getpid()}")
    try:
        partial.mkdir()
        for place, visit, names in named:
            folder = partial / place / visit
            folder.mkdir(parents=True)
            for name, data in zip(names, frames(place, visit), strict=True):
                ext = "png" if frame_encoding(data) == "png" else "jpg"
                (folder / f"{name:03d}.{ext}").write_bytes(data)
        (partial / "dataset.json").write_text(json.dumps(info, indent=1) + "\n")
        partial.rename(out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return out


def frame_size(path: Path) -> tuple[int, int]:
    """(width, height) of a frame file as it decodes (a JPEG's EXIF orientation turning
    it upright), read from its header (vision.image_header): nothing decoded. A file whose
    header cannot be read, or that does not end as a whole JPEG or PNG does (cut short, or
    with bytes after its end), is decoded to tell (vision.extract.decode): DatasetError
    naming it where it does not decode, as extraction would."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise DatasetError(f"{path}: unreadable ({err.strerror})") from err
    png = data.startswith(PNG_SIGNATURE)
    try:
        got: tuple[int, int] | None = header_size(data, "png" if png else "jpeg", upright=True)
    except HeaderError:
        got = None
    whole = data.endswith(PNG_END if png else JPEG_END)
    if got is not None and whole and got[0] > 0 and got[1] > 0:
        return got
    from vision.extract import decode  # OpenCV, only for a file the header cannot tell

    image = decode(data, str(path))
    return image.shape[1], image.shape[0]


FrameSizes = dict[tuple[str, str], list[tuple[int, int]]]


def frame_sizes(
    visits: Sequence[VisitDir], max_pixels: int = MAX_PIXELS, raise_with: str | None = None
) -> FrameSizes:
    """Every frame's (width, height), (place, visit) -> heading order, read from the
    headers (`frame_size`). DatasetError naming the first frame above `max_pixels` (width
    x height), its size and the way forward: downscale, or `raise_with` (the command's
    option that raises the limit, e.g. "--max-pixels N"), where given."""
    sizes: FrameSizes = {}
    for v in visits:
        got = sizes[(v.place, v.visit)] = []
        for _, path in v.frames:
            w, h = frame_size(path)
            if w * h > max_pixels:
                more = (
                    f", or raise the limit with {raise_with} here and on the worker that "
                    "serves them"
                    if raise_with
                    else ""
                )
                raise DatasetError(
                    f"{path}: {w}x{h} is {w * h:,} pixels, more than the {max_pixels:,} a "
                    "worker takes (offload serve --max-pixels): downscale the photos (a "
                    f"robot's camera gives 640x480){more}"
                )
            got.append((w, h))
    return sizes


def mixed_sizes(sizes: FrameSizes) -> str | None:
    """A line naming the places whose frames are not all one size, each visit with its
    sizes, or None: a sweep matched against one of another size finds fewer of its
    features at their scale, which costs answers (not refused: some labs mix cameras)."""
    by_place: dict[str, dict[str, list[tuple[int, int]]]] = {}
    for (place, visit), got in sizes.items():
        by_place.setdefault(place, {})[visit] = got
    said = []
    for place, visits in by_place.items():
        if len({s for got in visits.values() for s in got}) < 2:
            continue
        shown = ", ".join(
            f"{visit} " + "+".join(f"{w}x{h}" for w, h in dict.fromkeys(got))
            for visit, got in visits.items()
        )
        said.append(f"{place} ({shown})")
    if not said:
        return None
    return (
        f"frames of different sizes within a place: {'; '.join(said)}; a sweep matched "
        "against another size finds fewer features alike, which costs answers: take every "
        "visit with the robot's camera at one size"
    )
