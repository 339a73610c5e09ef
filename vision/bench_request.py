"""What a benchmark run is asked, checked against its dataset before the run's extraction
(vision.bench.run_benchmark): its configurations, each for the dataset's camera (measured
from a few sweeps where dataset.json does not say it), and its protocols, those with
nothing to ask set apart."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

from robotd.errors import ConfigError, DatasetError
from robotd.order import sweep_order
from vision.bench_corpus import PROTOCOLS, PROTOCOLS_SAID, askable, measure_visit
from vision.camera import CameraChoice, FovEstimate, choose_hfov
from vision.config import SPEC_HELP, VisionConfig, changed_settings, preset
from vision.dataset import (
    MAX_PIXELS,
    VisitDir,
    dataset_areas,
    dataset_json,
    frame_sizes,
    mixed_sizes,
    scan,
)

# Sweeps measured for the camera where dataset.json does not say its field of view: one
# visit of each place in turn, until CLOSED_ENOUGH closed their circle (closed sweeps
# measure within 0.3 deg) or MEASURED_VISITS were tried; each is extracted once more for
# it (about 5 s a 640x480 sweep on 2 cores).
MEASURED_VISITS = 4
CLOSED_ENOUGH = 2


def for_camera(
    config: VisionConfig,
    root: str | Path,
    measured: Sequence[tuple[str, FovEstimate | None]] = (),
) -> VisionConfig:
    """`config` with the field of view of the camera the dataset was taken with, where
    the configuration does not set its own: the one its dataset.json records, else the
    one a worker served with `config` would read these sweeps at once imported (the
    closed sweeps of `measured` where they agree on one, vision.camera.choose_hfov). The
    votes place keypoints by their bearing, which only the camera's field of view gives (a
    robot's worker is told it by its configuration, e.g. default+votes.hfov_deg=60, or
    takes the one its stored sweeps measured)."""
    if "votes.hfov_deg" in changed_settings(config.name):  # kept
        return config
    hfov = dataset_meta(root).get("hfov_deg")
    if not isinstance(hfov, int | float):
        hfov = camera_choice(measured, config.votes.hfov_deg).hfov_deg
    if float(hfov) == config.votes.hfov_deg:
        return config
    votes = config.votes.model_copy(update={"hfov_deg": float(hfov)})
    return config.model_copy(update={"votes": votes})


def camera_choice(
    measured: Sequence[tuple[str, FovEstimate | None]], configured_deg: float
) -> CameraChoice:
    """What a worker configured at `configured_deg` reads sweeps that measured so at."""
    return choose_hfov(
        [(e.hfov_deg, e.closed) for _, e in measured if e is not None], configured_deg
    )


def measure_camera(
    visits: Sequence[VisitDir], config: VisionConfig
) -> list[tuple[str, FovEstimate | None]]:
    """The field of view measured from a few of `visits` (place/visit, estimate or None
    where too few steps were measured) as `offload db import` measures and stores it
    (vision.camera.estimate_hfov, from `config`'s extraction and field of view): one
    visit of each place in turn until CLOSED_ENOUGH closed their circle, at most
    MEASURED_VISITS. DatasetError naming a frame that does not decode."""
    firsts: dict[str, VisitDir] = {}
    for v in visits:
        firsts.setdefault(v.place, v)
    out: list[tuple[str, FovEstimate | None]] = []
    for v in list(firsts.values())[:MEASURED_VISITS]:
        est = _measured(v.place, v.visit, v.path, v.frames, _stats(v), config)
        out.append((f"{v.place}/{v.visit}", est))
        if sum(1 for _, e in out if e is not None and e.closed) >= CLOSED_ENOUGH:
            break
    return out


def _stats(visit: VisitDir) -> tuple[tuple[int, int], ...]:
    """What a visit's measurement depends on of its files beside their paths: each
    frame's size and modification time (a frame replaced is measured again)."""
    return tuple(((st := p.stat()).st_size, st.st_mtime_ns) for _, p in visit.frames)


@lru_cache(maxsize=16)
def _measured(
    place: str,
    visit: str,
    path: Path,
    frames: tuple[tuple[int, Path], ...],
    stats: tuple[tuple[int, int], ...],
    config: VisionConfig,
) -> FovEstimate | None:
    """measure_visit, once for each visit's files and configuration: a run asked at
    several coarse steps checks its request once a step (vision.bench.run_benchmark)."""
    return measure_visit(VisitDir(place, visit, path, frames), config)


def camera_said(
    root: str | Path,
    measured: Sequence[tuple[str, FovEstimate | None]],
    configs: Sequence[VisionConfig],
) -> str:
    """What the benchmark measured of the camera and what it scores `configs` (those of a
    run at one configured field of view) at, in a line, with how a lab records its camera
    instead (dataset.json's hfov_deg)."""
    meta = Path(root) / "dataset.json"
    names = ", ".join(c.name for c in configs)
    assumed = configs[0].votes.hfov_deg
    choice = camera_choice(measured, assumed)
    got = [(name, e) for name, e in measured if e is not None]
    if not got:
        tried = ", ".join(name for name, _ in measured)
        return (
            "dataset.json gives no hfov_deg, and the camera's field of view could not be "
            f"measured (too few matches between neighbouring frames of {tried}): scoring "
            f'{names} at {assumed:g} deg; give the camera\'s as "hfov_deg": N in {meta}'
        )
    shown = ", ".join(
        f"{name} {e.hfov_deg:.1f}{'' if e.closed else ' (not closed)'}" for name, e in got
    )
    said = f"dataset.json gives no hfov_deg; the camera measured {shown} deg"
    if choice.adopted:
        said += (
            f": scoring {names} at {choice.hfov_deg:.1f} deg, as a worker reads these sweeps "
            f"once imported (offload db camera)"
        )
    elif choice.measured is None:
        said += f"; no sweep closed its circle, so a worker keeps {assumed:g} deg: scoring at it"
    elif not choice.agree:
        said += (
            f"; the closed sweeps disagree (different cameras?), so a worker keeps "
            f"{assumed:g} deg: scoring at it"
        )
    else:
        said += f", near the {assumed:g} deg {names} assume: scoring at that"
    value = f"{choice.measured:.1f}" if choice.measured is not None else "N"
    return f'{said}; to say it instead: "hfov_deg": {value} in {meta}'


def dataset_meta(root: str | Path) -> dict[str, object]:
    """The dataset's dataset.json (empty where it has none). Raises DatasetError naming it
    unless it is a JSON object whose `hfov_deg`, where given, is a field of view in
    degrees (its `areas` are vision.dataset.dataset_areas's)."""
    meta = Path(root) / "dataset.json"
    info = dataset_json(root)
    hfov = info.get("hfov_deg")
    if hfov is not None and (
        isinstance(hfov, bool) or not isinstance(hfov, int | float) or not 0 < hfov < 180
    ):
        raise DatasetError(
            f"{meta}: hfov_deg {json.dumps(hfov)[:40]} is not a field of view "
            "(a number of degrees between 0 and 180)"
        )
    return info


class Request(NamedTuple):
    """What a benchmark run runs, checked (`check_request`)."""

    configs: list[VisionConfig]  # each for the dataset's camera
    protocols: list[str]  # those that ask a query, in the order given
    skipped: dict[str, str]  # protocol: why it would ask none


def check_request(
    root: str | Path,
    configs: Sequence[str],
    protocols: Sequence[str],
    coarse_deg: float,
    say: Callable[[str], None] | None = None,
    max_pixels: int = MAX_PIXELS,
    raise_pixels_with: str | None = None,
) -> Request:
    """The configurations of a benchmark run, each for the dataset's camera
    (`for_camera`), and the protocols that ask a query, with those that would ask none
    (vision.bench_corpus.askable), once every part of the request is checked against the
    dataset:
    ConfigError naming a missing or unknown configuration or protocol or a coarse step
    out of range; DatasetError naming a malformed dataset.json, a dataset folder
    `offload db import` refuses (vision.dataset.scan), areas naming places the dataset
    lacks, a protocol the dataset's visits cannot hold (one place; k-fold on uneven
    visits or visits named apart), only protocols that would ask nothing (loo where
    every place is taught once), or a frame larger than `max_pixels` or cut short
    (vision.dataset.frame_sizes; `raise_pixels_with` the option that raises the limit).
    All of it before the run's extraction. `say` is told, a line each, of frames of
    different sizes in a place, and, where dataset.json gives no hfov_deg, of the camera
    measured from a few sweeps (`measure_camera`, the only frames extracted here) and the
    field of view each configuration is scored at (`camera_said`)."""
    if not configs:
        raise ConfigError(
            "no vision configuration given: expected one or more, comma-separated, each a "
            + SPEC_HELP
        )
    if not protocols:
        raise ConfigError(f"no protocol given: expected {PROTOCOLS_SAID} (comma-separated)")
    for protocol in protocols:
        if protocol not in PROTOCOLS:
            raise ConfigError(f"unknown protocol {protocol!r}: expected {PROTOCOLS_SAID}")
    _once("protocol", protocols)
    _once("configuration", configs)
    meta = dataset_meta(root)
    cfgs = [preset(c) for c in configs]
    step = cfgs[0].score.step_deg  # a dataset holds a visit's frames at every step round
    if not (coarse_deg == 0 or step <= coarse_deg < 360):
        raise ConfigError(
            f"coarse_deg {coarse_deg:g} is out of range: 0 (one step at a time), or a "
            f"multiple of the sweep's step {step:g} deg below 360"
        )
    sweep_order(round(360.0 / step), step, coarse_deg)  # a multiple of the step
    visits = scan(root, int(step))
    dataset_areas(root, visits)
    asked, skipped = askable(visits, protocols)
    tell = say or (lambda _: None)
    mixed = mixed_sizes(frame_sizes(visits, max_pixels, raise_pixels_with))
    if mixed is not None:
        tell(mixed)
    measured: list[tuple[str, FovEstimate | None]] = []
    # the configurations a worker would read at a measured camera's field of view
    unsaid = [
        c for c in cfgs if c.measures_turns and "votes.hfov_deg" not in changed_settings(c.name)
    ]
    if unsaid and meta.get("hfov_deg") is None:
        measured = measure_camera(visits, unsaid[0])
        for hfov in dict.fromkeys(c.votes.hfov_deg for c in unsaid):
            tell(camera_said(root, measured, [c for c in unsaid if c.votes.hfov_deg == hfov]))
    return Request([for_camera(c, root, measured) for c in cfgs], asked, skipped)


def _once(what: str, given: Sequence[str]) -> None:
    """ConfigError naming an entry given twice: its runs would be the same twice over,
    two rows alike in the table and the JSON."""
    twice = sorted({g for g in given if list(given).count(g) > 1})
    if twice:
        raise ConfigError(f"{what} {twice[0]!r} is given twice: name each once")
