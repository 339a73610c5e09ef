"""What a benchmark run is asked, checked against its dataset before anything is extracted
(vision.bench.run_benchmark): its configurations, each for the dataset's camera, and its
protocols, those with nothing to ask set apart."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

from robotd.errors import ConfigError, DatasetError
from robotd.order import sweep_order
from vision.bench_corpus import PROTOCOLS, PROTOCOLS_SAID, askable
from vision.config import SPEC_HELP, VisionConfig, changed_settings, preset
from vision.dataset import dataset_areas, dataset_json, scan


def for_camera(config: VisionConfig, root: str | Path) -> VisionConfig:
    """`config` with the field of view of the camera the dataset was rendered with, where
    its dataset.json records one and the configuration does not set its own: the votes
    place keypoints by their bearing, which only the camera's field of view gives (a
    robot's worker is told it by its configuration, e.g. default+votes.hfov_deg=60)."""
    if "votes.hfov_deg" in changed_settings(config.name):  # kept
        return config
    hfov = dataset_meta(root).get("hfov_deg")
    if not isinstance(hfov, int | float) or float(hfov) == config.votes.hfov_deg:
        return config
    votes = config.votes.model_copy(update={"hfov_deg": float(hfov)})
    return config.model_copy(update={"votes": votes})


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
) -> Request:
    """The configurations of a benchmark run, each for the dataset's camera
    (`for_camera`), and the protocols that ask a query, with those that would ask none
    (vision.bench_corpus.askable), once every part of the request is checked against the
    dataset:
    ConfigError naming a missing or unknown configuration or protocol or a coarse step
    out of range; DatasetError naming a malformed dataset.json, a dataset folder
    `offload db import` refuses (vision.dataset.scan), areas naming places the dataset
    lacks, a protocol the dataset's visits cannot hold (one place; k-fold on uneven
    visits or visits named apart), or only protocols that would ask nothing (loo where
    every place is taught once). All of it before anything is extracted."""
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
    dataset_meta(root)
    cfgs = [for_camera(preset(c), root) for c in configs]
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
    return Request(cfgs, asked, skipped)


def _once(what: str, given: Sequence[str]) -> None:
    """ConfigError naming an entry given twice: its runs would be the same twice over,
    two rows alike in the table and the JSON."""
    twice = sorted({g for g in given if list(given).count(g) > 1})
    if twice:
        raise ConfigError(f"{what} {twice[0]!r} is given twice: name each once")
