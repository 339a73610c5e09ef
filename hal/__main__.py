"""``python -m hal check``: bring-up check for a new robot and camera.

    python -m hal check --base arcos:///dev/ttyS0?baud=auto --camera v4l2:///dev/video0
    python -m hal check --base arcos+tcp://127.0.0.1:8101 --camera sim://?pose_file=/tmp/p.json
    python -m hal check --base sim:// --camera sim://?robot=sim --out frame.jpg --json

Checks both URLs, connects, prints what the robot said about itself (name, class,
subclass, firmware, baud, battery, motors), opens the camera, turns 10 degrees and back,
grabs one frame taken after the robot came to rest and saves it: nothing moves before the
camera is open. Exit status 0 when every step worked, 1 otherwise (the error
says which step failed and why).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from typing import Any

import structlog

from hal.arcos.url import TCP_FORM
from hal.base import check_base_url, open_base
from hal.camera import check_camera_url, open_camera
from robotd.errors import RobotdError

# What a failed step raises (ValueError: a bad argument a device refused; cv2.error: the
# image could not be encoded). Each is reported naming the step, never a traceback.
_FAILURES: tuple[type[Exception], ...] = (RobotdError, OSError, ValueError)
try:
    import cv2 as _cv2

    _FAILURES += (_cv2.error,)
except ImportError:  # the camera steps need OpenCV; a base-only check does not
    pass


def seconds(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def degrees(text: str) -> float:
    value = float(text)
    if not -360.0 <= value <= 360.0:
        raise argparse.ArgumentTypeError(f"must be within [-360, 360], got {text}")
    return value


def _check_writable(out: str) -> None:
    """OSError unless `out` can be written now: tried by opening it, since permission bits
    alone miss a read-only file system and say nothing of a folder that is missing. A file
    made for the try is removed; one already there is left as it was."""
    existed = os.path.lexists(out)
    try:
        with open(out, "ab"):
            pass
    except OSError as err:
        raise OSError(
            f"cannot write {out}: {err.strerror or err} (pick an --out in a folder you may "
            "write; nothing has moved)"
        ) from err
    if not existed:
        os.unlink(out)


def _check(args: argparse.Namespace, report: dict[str, Any], say: Any) -> None:
    step = "base URL"
    try:
        # Both URLs parsed, the output writable and the camera opened before the robot
        # moves: a step that cannot work must not cost a turn to find out.
        check_base_url(args.base)
        if args.camera:
            step = "camera URL"
            check_camera_url(args.camera)
            step = f"save {args.out}"
            import cv2

            if not cv2.haveImageWriter(args.out):
                raise OSError(f"OpenCV has no image writer for {args.out} (try .jpg or .png)")
            _check_writable(args.out)
        step = "open base"
        with open_base(args.base) as base, contextlib.ExitStack() as devices:
            step = "connect base"
            t = time.monotonic()
            info = base.connect(timeout_s=args.timeout)
            st = base.status()
            report["base"] = {
                "url": args.base, "name": info.name, "class": info.robot_class,
                "subclass": info.subclass, "firmware": info.firmware, "baud": info.baud,
                "battery_v": st.battery_v, "motors_enabled": st.motors_enabled,
                "estop": st.estop, "connect_s": round(time.monotonic() - t, 2),
            }  # fmt: skip
            say(
                f"base      {info.name} / {info.robot_class} / {info.subclass}"
                f"  firmware {info.firmware or '?'}  baud {info.baud or '-'}"
            )
            say(
                f"          battery {st.battery_v:.1f} V"
                f"  motors {'on' if st.motors_enabled else 'OFF'}"
                f"  e-stop {'PRESSED' if st.estop else 'off'}"
            )
            cam = None
            if args.camera:
                step = "open camera"
                cam = devices.enter_context(open_camera(args.camera))
                cam.open(timeout_s=args.timeout)
                # a camera can open and still give no frame (a sim camera's pose file or
                # place missing, a device that streams nothing): found before the robot moves
                step = "first frame"
                cam.grab(timeout_s=args.timeout)
            for angle in (args.angle, -args.angle):
                step = f"turn {angle:+.0f} deg"
                before = base.status().pose.heading_deg
                t = time.monotonic()
                st = base.rotate_by(angle, timeout_s=args.timeout)
                turned = (st.pose.heading_deg - before + 180.0) % 360.0 - 180.0
                report.setdefault("turns", []).append(
                    {"commanded_deg": angle, "odometry_deg": round(turned, 2),
                     "seconds": round(time.monotonic() - t, 2)})  # fmt: skip
                say(
                    f"turn      {angle:+.0f} deg -> odometry {turned:+.2f} deg"
                    f" in {time.monotonic() - t:.2f} s"
                )
            rest = base.status().stamp_s
            if cam is not None:
                step = "grab frame"
                frame = cam.grab(timeout_s=args.timeout, not_before_s=rest)
                import cv2

                step = f"save {args.out}"
                if not cv2.imwrite(args.out, frame.image):
                    raise OSError(f"cv2.imwrite could not write {args.out}")
                age_s = round(time.monotonic() - frame.stamp_s, 3)
                report["camera"] = {"url": args.camera, "width": frame.width,
                                    "height": frame.height, "saved": args.out,
                                    "age_s": age_s}  # fmt: skip
                say(f"camera    {frame.width}x{frame.height} frame saved to {args.out}")
                step = "exposure"
                report["camera"]["exposure"] = _exposure(frame.image, say)
                # what became of the camera's settings (a V4L2 control the driver refused,
                # the exposure a lock holds): a lab sees it before a sweep relies on it
                notes = cam.notes()
                report["camera"]["notes"] = notes
                for note in notes:
                    say(f"camera    {note}")
    except _FAILURES as err:
        report["error"] = {"step": step, "message": str(err), "type": type(err).__name__}
        raise


def _exposure(image: Any, say: Any) -> dict[str, Any]:
    """The frame's mean grey, clipped and crushed shares and SIFT keypoints (vision.
    exposure), said, with a WARN where they are too dark, clipped or bare to localise
    from (a lens cap on, the gain far off): the check still passes, the camera works."""
    from vision.exposure import frame_exposure
    from vision.extract import extract

    seen = frame_exposure(image, len(extract(image)))
    problem = seen.problem()
    say(
        f"exposure  mean grey {seen.mean_grey:.0f}, {100 * seen.clipped:.1f} % clipped,"
        f" {100 * seen.crushed:.1f} % black, {seen.keypoints} SIFT keypoints"
    )
    if problem is not None:
        say(f"WARN      the frame is too {problem} to localise from: {seen.advice()}")
    return {
        "mean_grey": round(seen.mean_grey, 1),
        "clipped": round(seen.clipped, 4),
        "crushed": round(seen.crushed, 4),
        "keypoints": seen.keypoints,
        "warn": problem,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hal",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="connect, report, turn 10 deg and back, grab a frame")
    c.add_argument(
        "--base", required=True, help=f"arcos:///dev/ttyS0?baud=auto, {TCP_FORM}, sim://"
    )
    c.add_argument("--camera", default=None, help="v4l2:///dev/video0, file:///x.mp4, sim://")
    c.add_argument("--out", default="hal-check.jpg", help="where to save the frame")
    c.add_argument("--angle", type=degrees, default=10.0, help="degrees to turn (and back)")
    c.add_argument("--timeout", type=seconds, default=15.0, help="seconds per step")
    c.add_argument("--json", action="store_true", help="print one JSON report instead")
    args = parser.parse_args(argv)
    structlog.configure(logger_factory=structlog.PrintLoggerFactory(sys.stderr))
    report: dict[str, Any] = {}
    say = (lambda _m: None) if args.json else print
    try:
        _check(args, report, say)
        ok = True
    except _FAILURES:
        ok = False
    report["ok"] = ok
    if args.json:
        print(json.dumps(report, indent=2))
    elif not ok:
        e = report["error"]
        print(f"FAILED at '{e['step']}': {e['message']}", file=sys.stderr)
    else:
        # a base alone is a whole check only if it says so: no line said the camera was left
        warn = (report.get("camera") or {}).get("exposure", {}).get("warn")
        said = f", but WARN: the frame is too {warn} (above)" if warn else ""
        print(
            "all checks passed"
            + ("" if args.camera else " (the base only: no --camera given)")
            + said
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
