"""A database extracted otherwise than the configuration asked: the message names the
settings that differ and a configuration that extracts as the file was."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from robotd.errors import DatabaseError
from vision.config import preset
from vision.database import KeypointDB, extract_mismatch

from .conftest import sweep_frames


def _config_named(message: str) -> str:
    found = re.search(r"use --config (\S+),", message)
    assert found, message
    return found.group(1)


def test_a_file_a_preset_extracted_names_the_key_and_that_preset():
    msg = extract_mismatch(Path("p.sqlite"), preset("thesis").extract, preset("default"))
    assert "extract.upright is False there, True in default" in msg
    assert "preset thesis extracts as the file was: use --config thesis," in msg
    assert "`offload db reextract --db p.sqlite --config default`" in msg


def test_a_file_no_preset_extracted_names_a_configuration_that_reads_it():
    stored = preset("default+extract.sigma=1.2+extract.n_octave_layers=4").extract
    msg = extract_mismatch(Path("p.sqlite"), stored, preset("default"))
    assert "extract.n_octave_layers is 4 there, 3 in default" in msg
    assert "extract.sigma is 1.2 there, 1.6 in default" in msg
    assert "no preset extracts as the file was" in msg
    assert stored == preset(_config_named(msg)).extract


def test_an_import_of_another_extraction_is_refused_with_it(tmp_path, panos):
    frames = sweep_frames(panos["room0"], (160, 120))
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("room0", "A", frames, preset("thesis"))
        with pytest.raises(DatabaseError) as info:
            db.add_visit("room0", "B", frames, preset("cautious"))
    assert "extract.upright is False there, True in cautious" in str(info.value)
    assert "thesis" == _config_named(str(info.value))
