"""`robotd`: the robot daemon (systemd service). Usage::

    robotd [--config /etc/robotd/robotd.toml] [--print-config] [--version]

Start-up: settings and the base and camera URLs (a typo or bad value exits 2 naming the
key), logging, the state and spool folders (a probe file made and removed in each: one robotd
may not write exits 2 naming it and the user), the state directory's lock (another robotd on
it: exit 1 naming its pid), the job store (damaged, foreign or not writable: exit 2; locked
by another process or on a full disk: exit 1, as both clear by themselves), the devices
(motors stopped; a base absent or silent, as a robot switched off, does not stop robotd: it
is connected once it answers, robotd.base_connect, while any other failure to open it
exits 1), crash recovery, the control socket, then READY=1. SIGTERM and SIGINT only
set flags; the loop stops the robot, marks a running job interrupted (it resumes at the next
start), sends STOPPING=1 and exits 0.
"""

from __future__ import annotations

import argparse
import errno
import signal
import sys
from types import FrameType
from typing import Any

import structlog
import tomli_w

from robotd import logs
from robotd.control import ControlServer, EventBus, bus_log_processor
from robotd.ctl_args import VersionAction
from robotd.diskspace import check_writable, full_message, not_writable
from robotd.errors import (
    ConfigError,
    DatabaseBusyError,
    DatabaseError,
    DiskFullError,
    RobotdError,
    UrlError,
)
from robotd.notify import Heartbeat, Notifier, watchdog_interval_s
from robotd.settings import DEFAULT_RETRY_MAX_S, Settings, effective_toml, load_settings
from robotd.statelock import StateLock
from vision.db_file import is_full

log = structlog.get_logger("robotd")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="robotd", description="Visual place recognition daemon.")
    p.add_argument("--config", help="TOML settings file (default /etc/robotd/robotd.toml)")
    p.add_argument(
        "--print-config", action="store_true", help="print the effective settings and exit"
    )
    p.add_argument("--version", action=VersionAction)
    return p


def config_text(s: Settings) -> str:
    """The effective settings as --print-config prints them: TOML that loads back to the
    same settings, and each setting left unset (None, which TOML cannot hold, so it would
    be left out and a lab not know it is there) as a comment at the end of its section
    with the value it takes."""
    lines = tomli_w.dumps(effective_toml(s)).splitlines()
    unset = []
    if s.jobs.retry_max_s is None:
        said = f"unset: {DEFAULT_RETRY_MAX_S:g} s, or retry_after_s if longer"
        unset.append(("jobs", f"# retry_max_s = {s.jobs.retry_cap_s!r}   # {said}"))
    for section, line in unset:
        at = lines.index(f"[{section}]") + 1
        while at < len(lines) and lines[at] and not lines[at].startswith("["):
            at += 1  # past the section's keys, to the blank line before the next one
        lines.insert(at, line)
    return "\n".join(lines) + "\n"


def make_link(s: Settings) -> Any:
    """The offload client from the settings (CURVE unless worker.insecure)."""
    from offload.client import OffloadClient

    return OffloadClient(
        list(s.worker.endpoints),
        spool_dir=s.spool_dir,
        max_in_flight=s.worker.max_in_flight,
        timeout_s=s.worker.reply_timeout_s,
        retries=s.worker.retries,
        # the spool outlives the final until the job's result is recorded (Daemon.run_once)
        keep_final_spool=True,
        **link_security(s),
    )


def link_security(s: Settings) -> dict[str, Any]:
    """The OffloadClient arguments every link of this robot shares, a sweep's or a check's
    (robotd.workercheck): its keys (read by `check_keys`), or insecure, and the heartbeats."""
    kwargs: dict[str, Any] = {
        "insecure": s.worker.insecure,
        "heartbeat_ivl_s": s.worker.heartbeat_ivl_s,
        "heartbeat_timeout_s": s.worker.heartbeat_timeout_s,
    }
    if not s.worker.insecure:
        kwargs["server_public_key"], kwargs["client_keys"] = check_keys(s)
    return kwargs


def check_keys(s: Settings) -> tuple[bytes, Any]:
    """Read worker.server_public_key and worker.client_key (unless worker.insecure) as
    start-up does: the worker's public key and this robot's key pair. Raises ConfigError
    naming the setting and the file (missing, unreadable, not a certificate, a public key
    where this robot's secret one belongs, or the worker's secret key where its public
    one belongs)."""
    from offload import keys

    for key, file in (("server_public_key", "worker.key"), ("client_key", "robot.key_secret")):
        path = getattr(s.worker, key)
        if path.is_dir():  # the keys folder given for its file: a folder is not "missing"
            raise ConfigError(
                f"worker.{key}: {path} is a folder, not a key file: name the file in it "
                f"(e.g. {path / file})"
            )
        if not path.is_file():
            raise ConfigError(
                f"worker.{key}: {path} does not exist (make keys with "
                "`offload keys init DIR`, or set worker.insecure = true)"
            )
    try:
        server = keys.load_keypair(s.worker.server_public_key)
    except ConfigError as err:
        raise ConfigError(f"worker.server_public_key: {err}") from err
    if server.secret is not None:
        # whoever reads the robot's disk could then pose as the worker to every robot
        raise ConfigError(
            f"worker.server_public_key: {s.worker.server_public_key} holds the worker's "
            "secret key: copy only worker.key (its public half) to the robot and keep "
            "worker.key_secret on the laptop"
        )
    try:
        pair = keys.load_keypair(s.worker.client_key)
    except ConfigError as err:
        raise ConfigError(f"worker.client_key: {err}") from err
    if pair.secret is None:
        raise ConfigError(
            f"worker.client_key: {s.worker.client_key} holds no secret key: give this "
            "robot's NAME.key_secret (NAME.key is the public half, for the worker)"
        )
    return server.public, pair


def check_urls(s: Settings) -> None:
    """Parse base.url and camera.url as their backends do, opening no device. Raises
    ConfigError naming the key."""
    from hal.base import check_base_url
    from hal.camera import check_camera_url

    for key, url, check in (
        ("base.url", s.base.url, check_base_url),
        ("camera.url", s.camera.url, check_camera_url),
    ):
        try:
            check(url)
        except UrlError as err:
            raise ConfigError(f"{key}: {err}") from err


def check_folders(s: Settings, make: bool) -> None:
    """Check that robotd can write in state_dir and the spool folder by making and removing
    a probe file in each (with `make`, making them first, as start-up does; without, as
    --print-config does, only those that exist: systemd's StateDirectory= makes
    /var/lib/robotd at the service's first start). Raises ConfigError (exit 2: a human must
    fix it) naming the folder and the user, DiskFullError (exit 1) for a full disk."""
    for key, folder in (("state_dir", s.state_dir), ("worker.spool_dir", s.spool_dir)):
        try:
            if make:
                folder.mkdir(parents=True, exist_ok=True)
            elif not folder.is_dir():
                continue
            check_writable(key, folder)
        except ConfigError:
            raise
        except OSError as err:
            if is_full(err):
                raise DiskFullError(full_message(folder, f"cannot write in it: {err}")) from err
            if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise ConfigError(not_writable(key, folder, err)) from err
            raise ConfigError(f"{key}: cannot make {folder}: {err}") from err


def run(s: Settings) -> int:
    from hal.base import open_base
    from hal.camera import open_camera
    from robotd.daemon import Daemon
    from robotd.jobs import JobStore

    # Signals first: a SIGTERM while robotd is still connecting must end it cleanly too.
    # The handler only sets flags (and e-stops through the daemon, one non-blocking write).
    pending: list[str] = []
    daemon: Daemon | None = None

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        reason = f"signal {signal.Signals(signum).name}"
        if daemon is None:
            pending.append(reason)
        else:
            daemon.shutdown(reason)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    check_folders(s, make=True)
    # Held for the process's life, taken before the job store is recovered or the control
    # socket touched: a second robotd here would run this one's job and take its socket.
    lock = StateLock(s.state_dir)
    lock.acquire()
    notifier = Notifier()
    heartbeat = Heartbeat(notifier, watchdog_interval_s(s.watchdog_s))
    try:
        store = JobStore(s.jobs_db, history_keep=s.jobs.history_keep)
    except (DatabaseBusyError, DiskFullError):
        # locked by another process, or a full disk: both clear, so exit 1 (systemd starts
        # robotd again) and the queue is kept
        lock.release()
        raise
    except DatabaseError as err:
        # damaged, foreign, a newer robotd's, or one robotd may not write: the same at every
        # restart, so exit 2 (no restart loop under systemd) until a human sees to it
        lock.release()
        raise ConfigError(str(err)) from err
    bus = _BUS
    try:
        camera = open_camera(s.camera.url)
        daemon = Daemon(
            s,
            store,
            bus,
            lambda: open_base(s.base.url),
            camera,
            lambda: make_link(s),
            heartbeat=heartbeat,
        )
    except BaseException:
        store.close()
        lock.release()
        raise
    if pending:
        daemon.shutdown(pending[0])
    server = ControlServer(s.control_socket, daemon.handle, bus, s.control_group)

    try:
        server.check_free()  # another robotd on the socket: before this one moves anything
        notifier.status("connecting to the base and camera")
        daemon.start()
        server.start()
        # said as of start-up: systemctl status shows it, `robotctl status` what is now
        absent = "; base not connected at start" if daemon.base_not_connected else ""
        notifier.ready(f"listening on {s.control_socket}{absent}")
        log.info("robotd_ready", control_socket=str(s.control_socket))
        daemon.run(heartbeat)
        notifier.stopping()
        log.info("robotd_stopping")
    finally:
        server.close()
        daemon.close()
        store.close()
        heartbeat.close()
        notifier.close()
        lock.release()
    return 0


_BUS = EventBus()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        s = load_settings(args.config)
        check_urls(s)
        if args.print_config and not s.worker.insecure:
            check_keys(s)  # the install's check step catches what start-up would refuse
        if args.print_config:
            check_folders(s, make=False)
    except DiskFullError as err:
        print(f"robotd: {err}", file=sys.stderr)
        return 1
    except ConfigError as err:
        print(f"robotd: {err}", file=sys.stderr)
        return 2
    if args.print_config:
        sys.stdout.write(config_text(s))
        return 0
    logs.configure(s.log.format, s.log.level, extra=[bus_log_processor(_BUS)])
    try:
        return run(s)
    except ConfigError as err:
        log.error("robotd_config_error", error=str(err))
        return 2
    except DiskFullError as err:
        # exit 1, not 2: systemd's Restart=on-failure starts robotd again until there is room
        log.error("robotd_disk_full", error=f"{err} (exit 1: systemd starts robotd again)")
        return 1
    except RobotdError as err:
        log.error("robotd_failed", error=str(err), error_type=type(err).__name__)
        return 1


if __name__ == "__main__":
    sys.exit(main())
