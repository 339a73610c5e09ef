"""``python -m hal.arcos_emulator``: run an emulated ARCOS robot until Ctrl-C or SIGTERM.

    python -m hal.arcos_emulator --pty                     # prints the pty path
    python -m hal.arcos_emulator --tcp 127.0.0.1:8101      # prints the arcos+tcp:// URL
    python -m hal.arcos_emulator --pty --watchdog-ms 500 --rot-vel-max 300 \\
        --garbage 0.05 --drop 0.02 --pose-file /tmp/pose.json --heading 37
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

import structlog

from hal.arcos_emulator.robot import ArcosEmulator, EmulatorOptions
from hal.kinematics import MotionLimits
from robotd.errors import DatasetError, HalError


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise argparse.ArgumentTypeError(
            f"expected HOST:PORT, a port 0-65535 (e.g. 127.0.0.1:8101), got {text!r}"
        )
    return host or "127.0.0.1", int(port)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hal.arcos_emulator",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--tcp", type=_host_port, metavar="HOST:PORT", help="serve on TCP")
    r = p.add_argument_group("robot")
    r.add_argument("--name", default="emulator")
    r.add_argument("--subclass", default="p2dx", help="reported subclass (picks the factors)")
    r.add_argument("--firmware", default="EMU-1.0")
    r.add_argument("--baud", type=int, default=9600, help="the robot's rate on a pty")
    r.add_argument("--sip-ms", type=int, default=100)
    r.add_argument("--watchdog-ms", type=int, default=2000)
    r.add_argument("--no-config", action="store_true", help="never answer CONFIG (old P2OS)")
    r.add_argument("--p2os-sip", action="store_true", help="SIPs end after DIGOUT (P2OS)")
    r.add_argument("--rot-vel-max", type=float, default=100.0, help="deg/s")
    r.add_argument("--rot-accel", type=float, default=100.0, help="deg/s^2 (accel and decel)")
    r.add_argument("--battery-dv", type=int, default=130)
    r.add_argument("--rot-sd-deg", type=float, default=0.0, help="true-vs-odometry, per 10 deg")
    r.add_argument("--rot-bias-deg", type=float, default=0.0, help="true-vs-odometry, per 10 deg")
    f = p.add_argument_group("fault injection")
    f.add_argument("--garbage", type=float, default=0.0, help="P(noise before a packet)")
    f.add_argument("--corrupt", type=float, default=0.0, help="P(a flipped bit in a packet)")
    f.add_argument("--drop", type=float, default=0.0, help="P(a packet lost), both ways")
    f.add_argument("--latency-ms", type=float, default=0.0)
    f.add_argument(
        "--disconnect-after",
        type=float,
        default=None,
        metavar="S",
        help="the link dies S seconds after OPEN ...",
    )
    f.add_argument("--disconnect-for", type=float, default=3.0, metavar="S", help="... for S s")
    w = p.add_argument_group("sim world (true pose for the sim camera)")
    w.add_argument("--world", default="demo")
    w.add_argument("--place", default="")
    w.add_argument("--x", type=float, default=0.0, help="metres from the place's reference")
    w.add_argument("--y", type=float, default=0.0)
    w.add_argument("--heading", type=float, default=0.0, help="true world heading, degrees")
    w.add_argument("--seed", type=int, default=0)
    w.add_argument("--pose-file", default=None, help="publish the TRUE pose here (JSON)")
    return p  # fmt: skip


def _check_world(parser: argparse.ArgumentParser, world: str, place: str) -> None:
    """A usage error (exit 2) for a world that does not load or a place it lacks, at the
    start, as the sim base's URL is checked: the camera found `--place kitchn` only at its
    first frame, the emulator long up and the robot turned."""
    from hal.world.manifest import load_world

    try:
        found = load_world(world, check_files=False)
        if place:
            found.place(place)
    except DatasetError as err:
        parser.error(f"--world {world} --place {place or '(none)'}: {err}")


def options_from(args: argparse.Namespace) -> EmulatorOptions:
    return EmulatorOptions(
        name=args.name, subclass=args.subclass, firmware=args.firmware, baud=args.baud,
        sip_ms=args.sip_ms, watchdog_ms=args.watchdog_ms, config=not args.no_config,
        sip_fields="p2os" if args.p2os_sip else "arcos", battery_dv=args.battery_dv,
        limits=MotionLimits(rot_vel_max_deg_s=args.rot_vel_max, rot_accel_deg_s2=args.rot_accel,
                            rot_decel_deg_s2=args.rot_accel),
        rot_sd_deg=args.rot_sd_deg, rot_bias_deg=args.rot_bias_deg, seed=args.seed,
        garbage=args.garbage, corrupt=args.corrupt, drop=args.drop, latency_ms=args.latency_ms,
        disconnect_after_s=args.disconnect_after, disconnect_for_s=args.disconnect_for,
        world=args.world, place=args.place, x_m=args.x, y_m=args.y, heading_deg=args.heading,
        pose_file=args.pose_file,
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_world(parser, args.world, args.place)
    # stdout carries only the address line; logs go to stderr.
    structlog.configure(logger_factory=structlog.PrintLoggerFactory(sys.stderr))
    emu = ArcosEmulator(options_from(args))
    done = threading.Event()
    # Handlers only set a flag; the main thread does the shutdown.
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    try:
        if args.pty:
            print(emu.start_pty(), flush=True)
        else:
            host, port = emu.start_tcp(*args.tcp)
            print(f"arcos+tcp://{host}:{port}", flush=True)
    except HalError as err:  # the port taken, the pose file's folder not one
        print(err, file=sys.stderr)
        return 1
    try:
        while not done.wait(0.2):
            pass
    finally:
        emu.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
