"""The dataset layout: DATASET/<place>/<visit>/<heading>.jpg|png, heading in whole degrees.

`scan` checks the whole folder before anything is extracted or written: a bad name, a
missing heading or an unreadable file is refused with an error naming the file. A visit
folder may also hold `truth.json` (ground truth written by the renderer, see docs/world.md),
and DATASET/dataset.json the renderer's settings and the places' `areas`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from robotd.errors import DatasetError

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
FRAME_RE = re.compile(r"^(\d{1,3})\.(jpg|jpeg|png)$", re.IGNORECASE)
EXTRA_FILES = {"truth.json"}


@dataclass(frozen=True)
class VisitDir:
    place: str
    visit: str
    path: Path
    frames: tuple[tuple[int, Path], ...]  # (heading_deg, file), sorted by heading
    truth: dict[str, object] = field(default_factory=dict)

    def load(self) -> list[tuple[float, bytes]]:
        return [(float(h), p.read_bytes()) for h, p in self.frames]


def scan(root: str | Path, step_deg: int = 10) -> list[VisitDir]:
    """Every visit of the dataset at `root`, validated. Raises DatasetError."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset folder")
    expected = set(range(0, 360, step_deg))
    visits: list[VisitDir] = []
    for place_dir in sorted(p for p in root.iterdir() if not p.name.startswith(".")):
        if not place_dir.is_dir():
            if place_dir.suffix.lower() in (".json", ".md", ".txt"):
                continue  # dataset-level notes and manifests
            raise DatasetError(f"{place_dir}: expected a place folder, found a file")
        _check_name(place_dir, "place")
        for visit_dir in sorted(p for p in place_dir.iterdir() if not p.name.startswith(".")):
            if not visit_dir.is_dir():
                raise DatasetError(f"{visit_dir}: expected a visit folder, found a file")
            _check_name(visit_dir, "visit")
            visits.append(_scan_visit(place_dir.name, visit_dir, expected))
        if not any(v.place == place_dir.name for v in visits):
            raise DatasetError(f"{place_dir}: place has no visit folders")
    if not visits:
        raise DatasetError(f"{root}: no places found (expected DATASET/<place>/<visit>/000.jpg)")
    return visits


def _check_name(path: Path, what: str) -> None:
    if not NAME_RE.match(path.name):
        raise DatasetError(
            f"{path}: bad {what} name {path.name!r} (letters, digits, '_', '-', '.' only)"
        )


def _scan_visit(place: str, visit_dir: Path, expected: set[int]) -> VisitDir:
    frames: dict[int, Path] = {}
    truth: dict[str, object] = {}
    for f in sorted(visit_dir.iterdir()):
        if f.name in EXTRA_FILES:
            try:
                truth = json.loads(f.read_text())
            except (OSError, ValueError) as err:
                raise DatasetError(f"{f}: not valid JSON: {err}") from err
            continue
        m = FRAME_RE.match(f.name)
        if not m:
            raise DatasetError(
                f"{f}: bad frame name (expected <heading>.jpg|png, heading in whole degrees)"
            )
        heading = int(m.group(1))
        if heading not in expected:
            raise DatasetError(f"{f}: heading {heading} is not one of 0, 10, ... 350")
        if heading in frames:
            raise DatasetError(f"{f}: heading {heading} appears twice ({frames[heading].name})")
        frames[heading] = f
    missing = sorted(expected - frames.keys())
    if missing:
        shown = ", ".join(f"{h:03d}" for h in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise DatasetError(f"{visit_dir}: missing heading(s) {shown}")
    return VisitDir(place, visit_dir.name, visit_dir, tuple(sorted(frames.items())), truth)


def dataset_areas(root: str | Path) -> dict[str, str]:
    """place -> area, as the dataset's dataset.json says (`areas`), else none."""
    meta = Path(root) / "dataset.json"
    if not meta.exists():
        return {}
    try:
        areas = json.loads(meta.read_text()).get("areas") or {}
    except (OSError, ValueError) as err:
        raise DatasetError(f"{meta}: unreadable ({err})") from err
    if not isinstance(areas, dict) or not all(
        isinstance(k, str) and isinstance(v, str) and v for k, v in areas.items()
    ):
        raise DatasetError(f"{meta}: areas must map place names to area names")
    return areas
