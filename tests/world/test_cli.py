"""The `offload dataset` and `offload world` commands, run through offload.cli.main."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.world.manifest import World
from offload.cli import main
from offload.cli_dataset import parse_size
from robotd.errors import ConfigError


def test_world_check_lists_the_demo_places(capsys: pytest.CaptureFixture[str]) -> None:
    """`offload world check demo --json` lists the six demo places."""
    assert 0 == main(["world", "check", "demo", "--json"])
    places = [p["place"] for p in json.loads(capsys.readouterr().out)["places"]]
    assert ["kitchen", "living", "bedroom", "office", "hallway", "lab"] == places


def test_dataset_render_writes_the_layout(small_world: World, tmp_path: Path) -> None:
    """`offload dataset render --size 64x48` writes 36 frames per visit."""
    out = tmp_path / "ds"
    assert 0 == main(
        [
            "dataset",
            "render",
            "--world",
            str(small_world.root),
            "--out",
            str(out),
            "--size",
            "64x48",
            "--json",
        ]
    )
    assert 4 * 36 == len(list(out.glob("*/*/*.jpg")))


def test_bad_size_is_a_config_error() -> None:
    """--size that is not WxH is refused naming the option."""
    with pytest.raises(ConfigError, match="--size"):
        parse_size("640by480")


def test_unknown_world_exits_with_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A world folder without world.json exits 2 with a message naming world.json."""
    assert (2, True) == (
        main(["world", "check", str(tmp_path)]),
        "world.json" in capsys.readouterr().err,
    )


@pytest.mark.parametrize(
    "command", [["dataset", "render", "--mode", "thesis"], ["world", "generate", "--places", "1"]]
)
def test_negative_seed_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: list[str]
) -> None:
    """--seed -1 exits 2 naming --seed (numpy's generators take none below 0), not a
    traceback."""
    args = [*command, "--seed", "-1", "--out", str(tmp_path / "out")]
    if command[0] == "dataset":
        args += ["--world", "demo"]
    assert (2, True) == (main(args), "--seed must be >= 0" in capsys.readouterr().err)


def test_huge_size_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--size 100000x100000 exits 2 naming the limit instead of allocating tens of GB."""
    rc = main(
        [
            "dataset",
            "render",
            "--world",
            "demo",
            "--out",
            str(tmp_path / "o"),
            "--size",
            "100000x100000",
        ]
    )
    assert (2, True) == (rc, "8192x8192" in capsys.readouterr().err)


def test_sigterm_during_a_render_leaves_no_partial_folder(
    small_world: World, tmp_path: Path
) -> None:
    """`kill` (SIGTERM) during `offload dataset render` removes the folder it was
    rendering into, as Ctrl-C does, instead of leaving it beside the dataset."""
    out = tmp_path / "ds"
    proc = subprocess.Popen(
        [sys.executable, "-m", "offload.cli", "dataset", "render", "--world",
         str(small_world.root), "--out", str(out), "--mode", "thesis", "--size", "320x240"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60.0
        while not list(tmp_path.glob(".ds.partial-*/*/*/*.jpg")):  # rendering has begun
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30.0)
    finally:
        proc.kill()
        proc.wait(5.0)
    assert (130, []) == (rc, sorted(p.name for p in tmp_path.iterdir() if p.name != "small"))


def test_render_into_a_symlink_is_refused_before_rendering(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--out a symbolic link (to an empty folder) exits 2 before anything renders,
    rather than failing at the rename after the whole render."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    rc = main(["dataset", "render", "--world", "demo", "--out", str(tmp_path / "link")])
    assert (2, True) == (rc, "symbolic link" in capsys.readouterr().err)


def test_import_zind_over_a_world_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`world import-zind --out` a folder holding a world.json exits 2 and keeps that
    world, instead of replacing it without a word."""
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "world.json").write_text("{}")
    rc = main(["world", "import-zind", str(tmp_path / "zind"), "--out", str(tmp_path / "w")])
    assert (2, True, "{}") == (
        rc,
        "already exists" in capsys.readouterr().err,
        (tmp_path / "w" / "world.json").read_text(),
    )


def test_world_check_refuses_a_panorama_that_is_not_2_to_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`world check` decodes the panoramas: a square one exits 2 naming the file, found
    before a render would fail on it halfway."""
    root = tmp_path / "w"
    root.mkdir()
    cv2.imwrite(str(root / "a.jpg"), np.zeros((100, 100, 3), np.uint8))
    panos = [{"id": "A", "file": "a.jpg", "x_m": 0.0, "y_m": 0.0}]
    (root / "world.json").write_text(
        json.dumps({"name": "sq", "places": [{"id": "r", "panoramas": panos}]})
    )
    rc = main(["world", "check", str(root)])
    assert (2, True) == (rc, "a.jpg is 100x100, not equirectangular" in capsys.readouterr().err)


def test_world_check_refuses_a_panorama_cut_short(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`world check` refuses a JPEG panorama cut short (an interrupted copy), naming it,
    where cv2.imread would fill its missing rows with grey and a render show grey walls."""
    root = tmp_path / "w"
    root.mkdir()
    pano = np.random.default_rng(0).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    ok, jpeg = cv2.imencode(".jpg", pano)
    (root / "a.jpg").write_bytes(jpeg.tobytes()[: jpeg.size * 3 // 4])
    panos = [{"id": "A", "file": "a.jpg", "x_m": 0.0, "y_m": 0.0}]
    (root / "world.json").write_text(
        json.dumps({"name": "cut", "places": [{"id": "r", "panoramas": panos}]})
    )
    rc = main(["world", "check", str(root)])
    assert (True, 2, True) == (ok, rc, "a.jpg (place 'r'): not an image" in capsys.readouterr().err)


@pytest.mark.parametrize(
    "command",
    [
        ["dataset", "render", "--world", "demo", "--size", "64x48"],
        ["world", "generate", "--places", "1"],
        ["world", "import-zind", "ZIND"],
    ],
    ids=["render", "generate", "import-zind"],
)
def test_an_out_under_a_file_is_refused_naming_out_before_anything_runs(
    command: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An --out whose folder is a file exits 2 naming --out and that file, before any
    progress bar, leaving nothing beside it (not an OSError naming a hidden staging folder)."""
    (tmp_path / "f").write_text("")
    out = tmp_path / "f" / "out"
    argv = [str(tmp_path / "zind") if a == "ZIND" else a for a in command]
    rc = main([*argv, "--out", str(out)])
    said = f"offload: error: --out {out}: {tmp_path / 'f'} is a file, not a folder\n"
    left = sorted(p.name for p in tmp_path.iterdir())
    assert (2, said, ["f"]) == (rc, capsys.readouterr().err, left)
