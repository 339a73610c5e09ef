"""Vision configurations by name, with any setting changed after `+`."""

import subprocess
import sys

import pytest

from robotd.errors import ConfigError
from vision.config import changed_settings, preset


def test_settings_change_after_a_plus_and_the_result_is_named_by_them():
    spec = "default+decide.max_ratio=0.2+votes.search=exact+extract.upright=false"
    cfg = preset(spec)
    assert (spec, 0.2, "exact", False) == (
        cfg.name,
        cfg.decide.max_ratio,
        cfg.votes.search,
        cfg.extract.upright,
    )
    # the rest is default's
    assert preset("default").votes.geometry == cfg.votes.geometry == "planar"
    assert preset("default").decide.min_agreement == cfg.decide.min_agreement
    # what a spec sets (a worker given votes.hfov_deg keeps it: offload.worker)
    assert {"decide.max_ratio", "votes.search", "extract.upright"} == changed_settings(spec)
    assert set() == changed_settings("default")


def test_cautious_is_default_waiting_for_a_wider_view():
    default, cautious = preset("default"), preset("cautious")
    assert default.decide.min_view_deg == cautious.decide.min_view_deg == 60.0
    # default trusts a place far ahead on a narrower view; cautious never does
    assert cautious.decide.view_waived_below == 0 < default.decide.view_waived_below
    assert default.decide.model_dump(exclude={"view_waived_below"}) == cautious.decide.model_dump(
        exclude={"view_waived_below"}
    )
    assert default.model_dump(exclude={"name", "decide"}) == cautious.model_dump(
        exclude={"name", "decide"}
    )


@pytest.mark.parametrize(
    ("spec", "names"),
    [
        ("nope", r"unknown vision configuration 'nope': expected one of \['cautious'"),
        ("default+decide.max_ratio", r"'decide\.max_ratio'.*expected section\.field=value"),
        ("default+decide.max_ratio=", r"expected section\.field=value"),
        ("default+vote.ratio=0.7", r"no section 'vote', expected one of \['extract'"),
        ("default+decide.maxratio=0.2", r"decide has no setting 'maxratio', expected one of"),
        ("default+decide.max_ratio=abc", r"decide\.max_ratio: Input should be a valid number"),
        ("default+decide.max_ratio=2", r"decide\.max_ratio: Input should be less than or equal"),
        ("thesis+decide.min_view_deg=30", r"decide\.min_view_deg needs score\.model 'votes'"),
        (
            "default+decide.max_ratio=0.2+decide.max_ratio=0.3",
            r"'decide\.max_ratio' in vision configuration .*: set twice \(0\.2 and 0\.3\)",
        ),
    ],
)
def test_a_bad_change_is_refused_naming_it(spec, names):
    with pytest.raises(ConfigError, match=names):
        preset(spec)


def test_the_command_line_refuses_a_bad_change_with_exit_2(tmp_path):
    """`offload db import --config` takes the same specs; a misspelt setting stops it
    before any database is created."""
    (tmp_path / "data").mkdir()
    db = tmp_path / "places.sqlite"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "offload.cli",
            "db",
            "import",
            str(tmp_path / "data"),
            "--db",
            str(db),
            "--config",
            "default+decide.maxratio=0.2",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert 2 == proc.returncode
    assert "decide has no setting 'maxratio'" in proc.stderr
    assert not db.exists()
