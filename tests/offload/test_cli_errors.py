"""`offload`'s top level: what the system refuses is a message naming it, a bug a traceback;
flags out of range are refused by argparse before anything runs."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
import zmq

from offload import cli_bench, cli_db
from offload.cli import main
from offload.logs import configure_logging
from robotd.errors import ConfigError
from tests.offload.conftest import run_offload


def test_an_os_error_is_a_message_naming_the_file(tmp_path: Path) -> None:
    """A folder that cannot be made (under a file): exit 1, the path and the reason, no
    traceback."""
    (tmp_path / "afile").write_text("")
    proc = run_offload("keys", "init", str(tmp_path / "afile" / "keys"))
    assert (1, f"offload: error: {tmp_path / 'afile' / 'keys'}: Not a directory\n") == (
        proc.returncode,
        proc.stderr,
    )


@pytest.mark.parametrize(
    ("error", "said"),
    [
        (zmq.ZMQError(zmq.EADDRINUSE), "offload: error: ZeroMQ: Address already in use\n"),
        (PermissionError(13, "Permission denied", "/x/o.json"), "/x/o.json: Permission denied\n"),
        (sqlite3.OperationalError("disk I/O error"), "offload: error: disk I/O error\n"),
    ],
)
def test_the_systems_refusals_are_messages_with_exit_1(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    error: Exception,
    said: str,
) -> None:
    """ZeroMQ's, SQLite's operational and OS errors out of a command: exit 1, one line."""

    def fails(_: object) -> int:
        raise error

    monkeypatch.setattr(cli_bench, "_bench", fails)  # any command that fails so
    assert 1 == main(["bench", "ds"])
    assert capsys.readouterr().err.endswith(said)


def test_sqlite_errors_name_the_database(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A command with a --db file says which file SQLite refused."""

    def fails(_: object) -> int:
        raise sqlite3.OperationalError("database is locked")

    monkeypatch.setattr(cli_db, "_stats", fails)
    assert 1 == main(["db", "stats", "--db", "x.db"])
    assert "offload: error: x.db: database is locked\n" == capsys.readouterr().err


def test_a_bug_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    """A programming error (KeyError, AttributeError) is not dressed up as a message."""

    def fails(_: object) -> int:
        raise KeyError("oops")

    monkeypatch.setattr(cli_bench, "_bench", fails)
    with pytest.raises(KeyError, match="oops"):
        main(["bench", "ds"])


def test_flags_out_of_range_are_refused_by_name(tmp_path: Path) -> None:
    """--log-level bogus and --max-image-mb -1: argparse's exit 2 naming the flag, no
    traceback, no database made; the library refuses a bad level by name too."""
    db = tmp_path / "places.sqlite"
    serve = ["serve", "--db", str(db), "--bind", "tcp://127.0.0.1:1", "--insecure"]
    bad_level = run_offload(*serve, "--log-level", "bogus")
    bad_size = run_offload(*serve, "--max-image-mb", "-1")
    assert (2, 2) == (bad_level.returncode, bad_size.returncode)
    assert "argument --log-level: invalid choice: 'bogus'" in bad_level.stderr
    assert "argument --max-image-mb: '-1': must be above 0" in bad_size.stderr
    assert "Traceback" not in bad_level.stderr + bad_size.stderr
    assert not db.exists()
    with pytest.raises(ConfigError, match="log level 'bogus': expected one of debug, info"):
        configure_logging("bogus")


def test_output_cut_short_by_its_reader_exits_141_quietly(tmp_path: Path) -> None:
    """`offload db stats --json | head`: the reader went away, so exit 141 (a shell's code
    for SIGPIPE), as robotctl does, with no "Broken pipe" error."""
    import subprocess
    import sys

    from tests.vision.conftest import three_visits

    db = three_visits(tmp_path / "p.sqlite")
    cmd = [sys.executable, "-m", "offload.cli", "db", "stats", "--json", "--db", str(db)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    proc.stdout.close()  # before it has written anything: it imports for a second first
    _, err = proc.communicate(timeout=60)
    assert (141, "") == (proc.returncode, err)
