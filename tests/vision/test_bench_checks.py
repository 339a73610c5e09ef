"""`offload bench` checks what it is asked before its minutes-long run: where it writes,
its protocols, configurations and coarse step, and the dataset as `offload db import`
would (frames, dataset.json); and its table never cuts a run's name short."""

from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from offload.cli import main as offload
from tests.vision.conftest import sweep_frames, visit_of
from vision.bench_judge import summarise
from vision.bench_table import print_table

ROOT = Path(__file__).resolve().parents[2]


def refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    """`offload bench ARGV`'s message, asserting it stopped with exit 2 before any run
    (no table printed)."""
    assert 2 == offload(["bench", *argv])
    out, err = capsys.readouterr()
    assert "" == out.strip()  # (a progress bar ends its line)
    return err


def test_where_it_writes_is_checked_before_the_run(tmp_path, dataset, capsys):
    """--json to a folder, under a file or where nothing can be written, --report onto a
    file: refused by name before anything is extracted."""
    (tmp_path / "jsondir").mkdir()
    (tmp_path / "afile").write_text("")
    ds = str(dataset)
    cases = [
        (["--json", str(tmp_path / "jsondir")], f"--json {tmp_path / 'jsondir'}: a folder"),
        (["--json", str(tmp_path / "afile" / "o.json")], f"{tmp_path / 'afile'} is a file"),
        (["--report", str(tmp_path / "afile")], f"--report {tmp_path / 'afile'}: a file"),
    ]
    if Path("/proc/self").is_dir():  # a folder no one can write into, root included
        cases.append((["--json", "/proc/o.json"], "--json /proc/o.json: cannot write into /proc"))
    for args, said in cases:
        assert said in refused(capsys, ds, *args), args


def test_a_file_given_as_the_dataset_is_called_a_file(tmp_path, capsys):
    """A file (a zip of the dataset) given as DATASET is called a file, not "no such
    dataset folder", which it would seem to contradict."""
    (tmp_path / "mine.zip").write_text("")
    said = f"{tmp_path / 'mine.zip'}: a file, not a dataset folder"
    assert said in refused(capsys, str(tmp_path / "mine.zip"))


def _wait_for_line(proc: subprocess.Popen, start: str, timeout_s: float) -> str:
    """What `proc` wrote on stderr up to and including its first line starting with
    `start`; AssertionError with what it wrote if none came within `timeout_s` or it
    ended first."""
    assert proc.stderr is not None
    fd, seen = proc.stderr.fileno(), b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        chunk = os.read(fd, 4096) if ready else b""
        if ready and not chunk:
            break  # it ended
        seen += chunk
        whole = seen[: seen.rfind(b"\n") + 1].decode()  # lines written to their end
        if any(line.startswith(start) for line in whole.splitlines()):
            return seen.decode()
    raise AssertionError(f"no line {start!r} within {timeout_s} s; stderr: {seen.decode()!r}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_run_stopped_by_ctrl_c_leaves_no_results_behind(tmp_path, tmp_path_factory, panos, sig):
    """SIGINT (Ctrl-C) or SIGTERM (`kill`) mid-run (once the first run has started: its
    line on stderr, however long the machine took to get there): exit 130, and neither the
    JSON file nor the plots folder (nor a partial file) exists; the results are written
    whole or not at all."""
    small = tmp_path_factory.mktemp("small")  # small frames: quick to extract
    for i, (place, pano) in enumerate(list(panos.items())[:2]):
        for visit, img in (("A", pano), ("B", visit_of(pano, 37.0, i))):
            (small / place / visit).mkdir(parents=True)
            for h, data in sweep_frames(img, (160, 120)):
                (small / place / visit / f"{int(h):03d}.jpg").write_bytes(data)
    out, rep = tmp_path / "out" / "r.json", tmp_path / "rep"
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "offload.cli", "bench", str(small)),
            *("--config", "thesis,default", "--json", str(out), "--report", str(rep)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=ROOT,
        # Ctrl-C's default back: a shell's background job (a CI runner's, say) starts
        # with SIGINT ignored, and Python then installs no KeyboardInterrupt for it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        said = _wait_for_line(proc, "offload bench: running thesis loo (1/2)", 120)
        proc.send_signal(sig)
        _, rest = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait(10)
    err = (said.encode() + rest).decode()
    assert (130, "offload: interrupted") == (proc.returncode, err.splitlines()[-1])
    assert [] == list(tmp_path.rglob("*"))  # not even out/


@pytest.mark.parametrize(
    ("args", "said"),
    [
        (["--protocol", "loo,bogus"], "unknown protocol 'bogus': expected loo, lopo, kfold or"),
        (["--protocol", ""], "no protocol given: expected loo, lopo, kfold or robustness"),
        (["--protocol", " , "], "no protocol given"),
        (["--config", ""], "no vision configuration given: expected one or more"),
        (["--config", "default,nope"], "unknown vision configuration 'nope'"),
        (["--protocol", "loo,kfold,loo"], "protocol 'loo' is given twice: name each once"),
        (["--config", "default,thesis,default"], "configuration 'default' is given twice"),
        (["--coarse", "-10"], "coarse_deg -10 is out of range: 0 (one step at a time), or a"),
        (["--coarse", "400"], "coarse_deg 400 is out of range"),
        (["--coarse", "nan"], "coarse_deg nan is out of range"),
        (["--coarse", "25"], "coarse_deg 25 is not a multiple of the sweep's step 10 deg"),
        (
            ["--config", "default+decide.max_ratio=0.2+decide.max_ratio=0.3"],
            "'decide.max_ratio' in vision configuration 'default+decide.max_ratio=0.2+decide."
            "max_ratio=0.3': set twice (0.2 and 0.3)",
        ),
    ],
)
def test_what_it_is_asked_is_checked_before_the_run(dataset, capsys, args, said):
    """Protocols, configurations and the coarse step: refused by name up front (not after
    the protocols before a bad one have run, not as an empty table)."""
    assert said in refused(capsys, str(dataset), *args)


def test_kfold_on_uneven_visits_is_refused_before_loo_runs(tmp_path, dataset, capsys):
    """`--protocol loo,kfold` where k-fold cannot hold the visits: refused up front."""
    uneven = tmp_path / "uneven"
    shutil.copytree(dataset, uneven)
    shutil.rmtree(uneven / "room1" / "A")
    (uneven / "room1" / "B").rename(uneven / "room1" / "C")  # room1 taught once, as C
    said = refused(capsys, str(uneven), "--protocol", "loo,kfold")
    assert "kfold fold C: room1 (C) would have no visit left" in said


def test_a_truncated_frame_is_refused_as_import_refuses_it(tmp_path, dataset, capsys):
    """A JPEG cut short (OpenCV's imread fills it out with grey): bench refuses it by name
    before any run, as `offload db import` does."""
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    frame = ds / "room0" / "A" / "120.jpg"
    frame.write_bytes(frame.read_bytes()[: frame.stat().st_size // 2])
    said = f"offload: error: {frame}: not a decodable JPEG/PNG image\n"
    assert said == refused(capsys, str(ds), "--config", "default", "--db", "pruned")
    assert 2 == offload(["db", "import", str(ds), "--db", str(tmp_path / "d.sqlite")])
    assert said == capsys.readouterr().err


@pytest.mark.parametrize(
    ("meta", "said"),
    [
        ("[1, 2]", "dataset.json: expected a JSON object"),
        ('{"hfov_deg": "abc"}', 'dataset.json: hfov_deg "abc" is not a field of view'),
        ('{"hfov_deg": 400}', "dataset.json: hfov_deg 400 is not a field of view"),
        ('{"areas": {"nowhere": "hall"}}', "dataset.json: areas name places it lacks: ['nowhere']"),
        ('{"areas": ["room0"]}', "dataset.json: areas must map place names to area names"),
    ],
)
def test_a_malformed_dataset_json_is_refused_by_name(tmp_path, dataset, capsys, meta, said):
    """What `offload db import` refuses in dataset.json, and a field of view that is none,
    whether the configuration reads the file's field of view or sets its own."""
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    (ds / "dataset.json").write_text(meta)
    for config in ("default", "default+votes.hfov_deg=50"):
        assert f"offload: error: {ds / said}" in refused(capsys, str(ds), "--config", config)


def _result(configs: list[str]) -> dict:
    """Runs of `configs` with a value in every column (a column without one is left out)."""
    s = summarise([], 123_456)
    s |= dict.fromkeys(("nearest_place_top1", "wrong_answer_taught_nearer", "area_top1"), 0)
    s |= dict.fromkeys(("area_confident_right", "area_confident_wrong"), 0)
    s |= dict.fromkeys(("heading_error_median_deg", "heading_error_at_decision_median_deg"), 1.0)
    s |= dict.fromkeys(("frames_to_decision_median", "extract_ms_per_frame"), 1.0)
    s |= {"match_ms_per_frame": 1.0}
    runs = [
        {"protocol": p, "pruned": pr, "summary": s, "queries": [{}], "folds": []}
        for p in ("robustness", "lopo")
        for pr in (False, True)
    ]
    return {"dataset": "ds", "configs": [{"config": c, "runs": runs} for c in configs]}


@pytest.mark.parametrize("columns", [None, "100", "250"])
def test_the_table_never_cuts_a_name_short(monkeypatch, capsys, columns):
    """Long configuration names, `robustness`, `unpruned`: each whole in its row, nothing
    cut with an ellipsis, whatever COLUMNS says (or without it, not on a terminal)."""
    if columns is None:
        monkeypatch.delenv("COLUMNS", raising=False)
    else:
        monkeypatch.setenv("COLUMNS", columns)
    names = ["default+decide.max_ratio=0.2", "default+votes.ef_search=32"]
    print_table(_result(names))
    out = capsys.readouterr().out
    rows = [line.split("│")[1:4] for line in out.splitlines() if line.startswith("│")]
    assert [
        [name, protocol, db]
        for name in names
        for protocol in ("robustness", "lopo")
        for db in ("unpruned", "pruned")
    ] == [[cell.strip() for cell in row] for row in rows]
    assert "…" not in out
    assert "123,456" in out


def test_the_table_takes_the_width_columns_gives(monkeypatch, capsys):
    """COLUMNS is the width where set, not a fixed 170: at 400 the headers fit on one line,
    at 170 (no COLUMNS, not a terminal) they wrap between words."""
    monkeypatch.setenv("COLUMNS", "400")
    print_table(_result(["default"]))
    assert "nearest taught (reference)" in capsys.readouterr().out
    monkeypatch.delenv("COLUMNS")
    print_table(_result(["default"]))
    out = capsys.readouterr().out
    assert "nearest taught (reference)" not in out and "(reference)" in out
    assert max(map(len, out.splitlines())) <= 170
