"""A full disk and folders robotd may not write, for real: the state dir on a 2 MB tmpfs
filled by a file (root, where mounting is allowed), and files and folders chmod-ed with
ordinary permission checks (root runs robotd under `setpriv` without CAP_DAC_OVERRIDE).
robotd runs in-process (robotd.inprocess) or as a process."""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import tomli_w

from robotd.errors import DiskFullJobError
from robotd.inprocess import InProcess
from robotd.jobs import JobStore
from robotd.settings import Settings, load_settings
from robotd.stack import Stack, free_port
from tests.tmpfs import mounted_tmpfs

pytestmark = pytest.mark.timeout(90)

ROOT = Path(__file__).resolve().parents[2]
KITCHEN = "sim://?world=demo&place=kitchen&speed=8&heading=0&seed=3"


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 2 MB tmpfs mounted for the test (unmounted after it)."""
    with mounted_tmpfs(tmp_path / "tmpfs", "size=2m") as mnt:
        yield mnt


def _fill(folder: Path, leave_bytes: int = 0) -> Path:
    """Fill the file system holding `folder` with one file, leaving about `leave_bytes`."""
    fill = folder / "fill"
    fd = os.open(fill, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        st = os.statvfs(folder)
        left = st.f_bavail * st.f_frsize - leave_bytes
        with contextlib.suppress(OSError):  # ENOSPC: full, as meant
            while left > 0:
                left -= os.write(fd, b"x" * min(left, 1 << 16))
            if not leave_bytes:
                while True:
                    os.write(fd, b"x" * 4096)
    finally:
        os.close(fd)
    return fill


def _config(tmp_path: Path, state_dir: Path, endpoint: str | None = None) -> Path:
    """robotd's TOML on the sim base with its state in `state_dir`."""
    cfg = Stack(tmp_path).robotd_config(
        "r",
        KITCHEN,
        "sim://?robot=sim",
        endpoint or f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        sweep={"settle_s": 0.0},
        jobs={"retry_after_s": 0.0, "max_attempts": 3},
    )
    import tomllib

    data = tomllib.loads(cfg.read_text())
    data["state_dir"] = str(state_dir)
    cfg.write_text(tomli_w.dumps(data))
    return cfg


def _robotd(cfg: Path, *args: str, plain: bool = False) -> subprocess.CompletedProcess[str]:
    """robotd as a process (it exits at start here); with `plain`, under ordinary
    permission checks (root without CAP_DAC_OVERRIDE, as the walk ran it)."""
    pre: list[str] = []
    if plain and os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root and no setpriv to drop CAP_DAC_OVERRIDE")
        pre = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROBOTD_")}
    env.pop("NOTIFY_SOCKET", None)
    return subprocess.run(
        [*pre, sys.executable, "-m", "robotd.main", "--config", str(cfg), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=ROOT,
    )


# --- a full disk -----------------------------------------------------------------------------
def test_a_full_disk_holds_the_job_refuses_new_ones_and_resumes_it_once_space_is_freed(
    tmp_path: Path, tmpfs: Path
) -> None:
    """A learn that meets a full disk mid-sweep is held, robotd goes on refusing new jobs
    with 'disk full', and once space is freed it resumes the learn from its spool to its end."""
    stack = Stack(tmp_path / "w")
    try:
        endpoint = stack.worker(tmp_path / "places.sqlite", free_port(), insecure=True)
        s: Settings = load_settings(_config(tmp_path, tmpfs / "state", endpoint))
        rp = InProcess(s, KITCHEN)
        try:
            fill = _fill(tmpfs, leave_bytes=60_000)  # a frame or two, then the disk is full
            job = rp.store.enqueue("learn", {"place": "kitchen", "visit": "A"})
            rp.daemon.run_once()  # held, not raised: robotd stays up
            held = rp.daemon.disk.status
            with pytest.raises(DiskFullJobError, match="disk full") as refused:
                rp.daemon.enqueue("rotate", {"angle_deg": 10.0})
            fill.unlink()
            for _ in range(3):
                rp.daemon.run_once()
                if rp.store.get(job.id).state == "succeeded":
                    break
            got = rp.store.get(job.id)
        finally:
            rp.close()
    finally:
        stack.close()
    assert (True, True, "succeeded", True, 36) == (
        held is not None and held["job_id"] == job.id,
        "resumes" in str(refused.value),
        got.state,
        (got.result or {}).get("resumed"),
        (got.result or {}).get("frames"),
    ), (held, got)


def test_robotd_started_on_a_full_disk_exits_1_saying_to_free_space(
    tmp_path: Path, tmpfs: Path
) -> None:
    """robotd started with its job store's disk full exits 1 (systemd starts it again),
    saying the disk is full and to free space, not to move the job store aside."""
    store = JobStore(tmpfs / "state" / "jobs.sqlite")
    store.enqueue("rotate", {"angle_deg": 10.0})
    store.claim_next()  # left running, as the walk's robotd left it
    store.close()
    _fill(tmpfs)
    done = _robotd(_config(tmp_path, tmpfs / "state"))
    out = done.stdout + done.stderr
    assert (1, True, True, False) == (
        done.returncode,
        f"the disk holding {tmpfs / 'state'} is full" in out,
        "free space" in out and "resumes by itself" in out,
        "move it aside" in out,
    ), out


def test_a_job_held_for_a_full_disk_outlasts_a_restart_and_resumes(
    tmp_path: Path, tmpfs: Path
) -> None:
    """A job queued before the disk filled, whose claim the disk refuses, is held; its robotd
    stopped meanwhile, the next robotd runs it, not lost, once there is room. (A reader left
    in a transaction, a `sqlite3` shell, makes the claim need new space: else the job
    store writes it over its WAL's own blocks, tests/robotd/test_full_disk_cancel.py.)"""
    s = load_settings(_config(tmp_path, tmpfs / "state"))
    rp = InProcess(s, KITCHEN)
    reader = sqlite3.connect(s.jobs_db, isolation_level=None)
    try:
        job = rp.store.enqueue("rotate", {"angle_deg": 30.0})
        reader.execute("PRAGMA wal_autocheckpoint=0")  # its write is left in the WAL
        reader.execute("UPDATE jobs SET progress = progress")
        reader.execute("BEGIN")
        reader.execute("SELECT count(*) FROM jobs").fetchone()
        fill = _fill(tmpfs)  # full before its claim's write
        rp.daemon.run_once()  # held, not raised
        held = rp.daemon.disk.status
    finally:
        reader.close()
        rp.close()
    fill.unlink()
    rp = InProcess(s, KITCHEN)
    try:
        rp.daemon.run_once()
        got = rp.store.get(job.id)
    finally:
        rp.close()
    assert (True, "succeeded") == (held is not None, got.state), (held, got)


# --- folders and files robotd may not write ------------------------------------------------
def test_a_read_only_job_store_exits_2_naming_it_its_companions_and_the_user(
    tmp_path: Path,
) -> None:
    """A jobs.sqlite made read-only stops robotd with exit 2 and a permission message that
    names the file, its -wal and -shm and the user, not "move it aside"; and it leaves no
    read-only -wal or -shm behind, so chmod of the file alone fixes it."""
    state = tmp_path / "state"
    JobStore(state / "jobs.sqlite").close()
    (state / "jobs.sqlite").chmod(0o444)
    done = _robotd(_config(tmp_path, state), plain=True)
    err = done.stdout + done.stderr
    left = sorted(p.name for p in state.iterdir() if p.name.startswith("jobs.sqlite-"))
    assert (2, True, True, True, False, []) == (
        done.returncode,
        "a permission problem" in err,
        "jobs.sqlite-wal" in err and "jobs.sqlite-shm" in err,
        "runs as root (uid 0)" in err if os.geteuid() == 0 else "uid" in err,
        "move it aside" in err,
        left,
    ), err


def test_a_read_only_state_dir_exits_2_naming_the_folder_and_the_user(tmp_path: Path) -> None:
    """A state dir robotd may not write stops it with exit 2 (a human must fix it; systemd
    does not retry it every 3 s), naming the folder and the user."""
    state = tmp_path / "state"
    state.mkdir()
    state.chmod(0o555)
    done = _robotd(_config(tmp_path, state), plain=True)
    err = done.stdout + done.stderr
    assert (2, True) == (
        done.returncode,
        "state_dir: robotd, running as" in err and f"cannot write in {state}" in err,
    ), err


def test_a_read_only_spool_dir_exits_2_at_start_and_in_print_config(tmp_path: Path) -> None:
    """A spool folder robotd may not write stops its start with exit 2 naming it (not the
    first sweep failing), and --print-config says the same with a non-zero exit."""
    state = tmp_path / "state"
    (state / "spool").mkdir(parents=True)
    (state / "spool").chmod(0o555)
    cfg = _config(tmp_path, state)
    started, printed = _robotd(cfg, plain=True), _robotd(cfg, "--print-config", plain=True)
    said = "worker.spool_dir: robotd, running as"
    assert (2, True, 2, True) == (
        started.returncode,
        said in started.stdout + started.stderr,
        printed.returncode,
        said in printed.stderr,
    ), (started.stdout + started.stderr, printed.stderr)
