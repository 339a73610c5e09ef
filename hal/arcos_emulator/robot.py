"""The emulated ARCOS robot: the robot's side of ARCOS.md, on a pty or a TCP port.

    python -m hal.arcos_emulator --pty                 # prints the pty path to connect to
    python -m hal.arcos_emulator --tcp 127.0.0.1:8101  # serves arcos+tcp://127.0.0.1:8101

It answers the SYNC0/1/2 handshake (echoes, then name/class/subclass), starts SIPs every
100 ms on OPEN, answers CONFIG, keeps the motors *disabled* after connect until ENABLE 1,
turns with DHEAD/HEAD/RVEL under acceleration limits (hal.kinematics), integrates
odometry, stops the robot when the client is silent for the watchdog period and - as the
real firmware does - resumes that motion on the next client packet unless it is a motion
command. On a pty it emulates a robot at one baud rate: bytes sent at another rate are
noise (the client's rate is read from the pty's termios), and HOSTBAUD switches it.
Fault injection (`--garbage`, `--corrupt`, `--drop`, `--latency-ms`, `--disconnect-after`)
exercises the driver's recovery. With `--pose-file` it publishes its TRUE pose for the
sim camera (hal.sim_pose), so the whole chain runs over real bytes.
"""

from __future__ import annotations

import math
import os
import random
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import structlog

from hal import sim_pose
from hal.arcos import (
    Cmd,
    Identity,
    Packetizer,
    Sip,
    decode_command,
    encode_config,
    encode_identity,
    encode_sip,
    factors_for,
    frame,
)
from hal.arcos.commands import HOSTBAUD_CODES
from hal.arcos_emulator.link import Link, PtyLink, TcpLink
from hal.kinematics import DiffDriveModel, ErrorModel, MotionLimits
from robotd.errors import HalError

log = structlog.get_logger(__name__)

MOTION_CMDS = frozenset(
    {Cmd.VEL, Cmd.RVEL, Cmd.ROTATE, Cmd.DHEAD, Cmd.HEAD, Cmd.STOP, Cmd.E_STOP, Cmd.MOVE,
     Cmd.VEL2, Cmd.ENABLE}
)  # fmt: skip
TICK_S = 0.005


@dataclass
class EmulatorOptions:
    """Everything the emulated robot can be told (the CLI flags map 1:1)."""

    name: str = "emulator"
    robot_class: str = "Pioneer"
    subclass: str = "p2dx"
    firmware: str = "EMU-1.0"
    baud: int = 9600
    sip_ms: int = 100
    watchdog_ms: int = 2000
    config: bool = True  # False: an old P2OS that never answers CONFIG
    sip_fields: str = "arcos"  # or "p2os": SIPs end after DIGOUT
    battery_dv: int = 130
    limits: MotionLimits = field(default_factory=MotionLimits)
    rot_sd_deg: float = 0.0
    rot_bias_deg: float = 0.0
    seed: int = 0
    garbage: float = 0.0  # probability of noise bytes before an outgoing packet
    corrupt: float = 0.0  # probability of one flipped byte in an outgoing packet
    drop: float = 0.0  # probability of dropping a packet, either direction
    latency_ms: float = 0.0
    disconnect_after_s: float | None = None
    disconnect_for_s: float = 3.0
    world: str = "demo"
    place: str = ""
    x_m: float = 0.0
    y_m: float = 0.0
    heading_deg: float = 0.0
    pose_file: str | None = None
    robot: str | None = None  # also register in-process for sim://?robot=NAME cameras


class ArcosEmulator:
    """The emulated robot. `start_pty()` or `start_tcp()`, then `stop()`. Thread-safe hooks
    (`inject_disconnect`, `press_estop`, `set_stall`) let tests cause faults."""

    def __init__(self, opts: EmulatorOptions | None = None) -> None:
        self.opts = o = opts or EmulatorOptions()
        self.factors = factors_for(o.subclass)
        self.model = DiffDriveModel(
            o.limits,
            ErrorModel(o.rot_sd_deg, o.rot_bias_deg, o.seed),
            true_heading_deg=o.heading_deg,
        )
        self.baud = o.baud
        self._rng = random.Random(o.seed)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._link: Link | None = None
        self._pk = Packetizer()
        self.session = "wait"  # wait -> ready (after SYNC2) -> open (after OPEN)
        self._sync_expect = 0
        self.motors_enabled = False
        self.sonar_on = True
        self.estop_pressed = False
        self.stall = False
        self.commands: deque[tuple[float, int, int | str | None]] = deque(maxlen=5000)
        self.sessions_opened = 0
        self.watchdog_trips = 0
        self._last_rx = time.monotonic()
        self._resume: tuple[float | None, float, float] | None = None
        self._dead_until = 0.0
        self._drop_pending = False
        self._opened_at: float | None = None
        self._out: deque[tuple[float, bytes]] = deque()
        self._in: deque[tuple[float, bytes]] = deque()

    # --- life cycle -------------------------------------------------------------------
    def start_pty(self) -> str:
        """Serve on a new pty; returns the path a client opens (e.g. /dev/pts/5). Raises
        HalError where the pose file cannot be written."""
        self._publish_pose()
        link = PtyLink()
        self._start(link)
        return link.path

    def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Serve on TCP; port 0 picks a free one. Returns (host, port). Raises HalError
        where the port is taken (or not ours to bind) or the pose file cannot be written."""
        self._publish_pose()
        try:
            link = TcpLink(host, port)
        except OSError as err:
            raise HalError(
                # os.strerror: create_server's own text repeats the address
                f"emulator: cannot serve on {host}:{port}: {os.strerror(err.errno or 0)} "
                "(is another emulator or MobileSim/AMRISim on it?)"
            ) from err
        self._start(link)
        return link.address

    def _publish_pose(self) -> None:
        """Write the true pose before serving, not first at a client's OPEN: a sim camera
        reading the file finds the robot before any driver connects, and a path that
        cannot take it is refused here, not by the serving thread dying with a traceback
        while its client is told the link went quiet."""
        if not self.opts.pose_file:
            return
        try:
            sim_pose.write_pose_file(self.opts.pose_file, self.true_pose())
        except OSError as err:
            raise HalError(
                f"emulator: cannot write the pose file {self.opts.pose_file}: {err.strerror}"
            ) from err

    def _start(self, link: Link) -> None:
        self._link = link
        if self.opts.robot:
            sim_pose.register(self.opts.robot, self)
        self._thread = threading.Thread(target=self._run, name="arcos-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and release the pty or port. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._link is not None:
            self._link.close()
        if self.opts.robot:
            sim_pose.unregister(self.opts.robot)

    def __enter__(self) -> ArcosEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- fault hooks ----------------------------------------------------------------------
    def inject_disconnect(self, seconds: float) -> None:
        """The link goes dead for `seconds` (pty: bytes lost both ways; TCP: the client is
        dropped). A pty session stays open, as a robot's does when a cable is pulled."""
        with self._lock:
            self._dead_until = time.monotonic() + seconds
            # The emulator thread hangs up itself: it may be waiting on that socket now.
            self._drop_pending = True

    def press_estop(self, pressed: bool = True) -> None:
        with self._lock:
            self.estop_pressed = pressed
            if pressed:
                self.model.emergency_stop()

    def set_stall(self, stalled: bool = True) -> None:
        with self._lock:
            self.stall = stalled
            if stalled:
                self.model.hold()

    def command_log(self) -> list[tuple[float, int, int | str | None]]:
        """(time.monotonic(), command, argument) of every command received, oldest first."""
        with self._lock:
            return list(self.commands)

    def received(self, cmd: int) -> list[int | str | None]:
        """Arguments of every `cmd` received so far (for tests)."""
        with self._lock:
            return [a for _, c, a in self.commands if c == cmd]

    def true_pose(self) -> sim_pose.TruePose:
        with self._lock:
            m, o = self.model, self.opts
            return sim_pose.TruePose(
                o.world, o.place, o.x_m + m.true_x_mm / 1000.0, o.y_m + m.true_y_mm / 1000.0,
                (m.true_heading_deg + 180.0) % 360.0 - 180.0, m.moving,
            )  # fmt: skip

    # --- the loop -------------------------------------------------------------------------
    def _run(self) -> None:
        assert self._link is not None
        last = time.monotonic()
        next_sip = last
        while not self._stop.is_set():
            data = self._link.read(TICK_S)
            now = time.monotonic()
            with self._lock:
                if self._drop_pending:
                    self._drop_pending = False
                    if self._link.drops_client_on_disconnect:
                        self._link.drop_client()
                        self._end_session("link dropped")
                if self._link.take_hangup():
                    self._pk.reset()
                    if self.session != "wait":
                        self._end_session("client hung up")
                self.model.step(now - last)
                last = now
                if data and now >= self._dead_until:
                    self._receive(data, now)
                self._deliver_in(now)
                self._watchdog(now)
                self._maybe_disconnect(now)
                if self.session == "open" and now >= next_sip:
                    next_sip = max(next_sip + self.opts.sip_ms / 1000.0, now - 0.05)
                    self._send(encode_sip(self._sip(), self.opts.sip_fields))
                    if self.opts.pose_file:
                        sim_pose.write_pose_file(self.opts.pose_file, self.true_pose())
                self._flush_out(now)

    def _receive(self, data: bytes, now: float) -> None:
        assert self._link is not None
        client_baud = self._link.client_baud()
        if client_baud is not None and client_baud != self.baud:
            return  # a UART at the wrong rate reads only framing errors
        for payload in self._pk.feed(data):
            if self.opts.drop and self._rng.random() < self.opts.drop:
                continue
            self._in.append((now + self.opts.latency_ms / 1000.0, payload))

    def _deliver_in(self, now: float) -> None:
        while self._in and self._in[0][0] <= now:
            self._handle(self._in.popleft()[1], now)

    def _handle(self, payload: bytes, now: float) -> None:
        cmd, arg = decode_command(payload)
        self.commands.append((now, cmd, arg))
        self._last_rx = now
        if self.session != "open":
            self._handle_sync(cmd)
            return
        if self._resume is not None:
            resume, self._resume = self._resume, None
            if cmd not in MOTION_CMDS:
                # What the manuals warn of: drives resume on the next client packet.
                target, rot_vel, trans_vel = resume
                if target is not None:
                    self.model.turn_to(target)
                else:
                    self.model.set_rot_vel(rot_vel)
                self.model.set_trans_vel(trans_vel)
                log.warning("emulator.watchdog_resume", cmd=cmd)
        self._command(cmd, arg)

    def _handle_sync(self, cmd: int) -> None:
        if self.session == "ready":
            if cmd == Cmd.OPEN:
                self.session = "open"
                self.sessions_opened += 1
                self._opened_at = time.monotonic()
                self.motors_enabled = False  # real P2/P3: motors off after connect
                self.model.hold()
            elif cmd == Cmd.SYNC0:
                self._sync_expect = 0
                self.session = "wait"
                self._handle_sync(cmd)
            return
        if cmd != self._sync_expect or cmd > 2:
            self._sync_expect = 0  # real ARCOS restarts the handshake on a sync error
            return
        if cmd == 2:
            o = self.opts
            self._send(encode_identity(Identity(o.name, o.robot_class, o.subclass)))
            self.session = "ready"
            self._sync_expect = 0
        else:
            self._send(bytes([cmd]))
            self._sync_expect = cmd + 1

    def _command(self, cmd: int, arg: int | str | None) -> None:
        m, lim = self.model, self.model.limits
        val = arg if isinstance(arg, int) else 0
        may_move = self.motors_enabled and not self.estop_pressed and not self.stall
        if cmd == Cmd.CLOSE:
            self._end_session("CLOSE")
        elif cmd == Cmd.ENABLE:
            self.motors_enabled = bool(val) and not self.estop_pressed
            if not self.motors_enabled:
                m.hold()
        elif cmd in (Cmd.RVEL, Cmd.ROTATE):
            if may_move:
                m.set_rot_vel(val)
        elif cmd == Cmd.VEL:
            if may_move:
                m.set_trans_vel(val)
        elif cmd == Cmd.DHEAD:
            if may_move:
                m.turn_by(val)
        elif cmd == Cmd.HEAD:
            if may_move:
                m.head_to(val)
        elif cmd == Cmd.STOP:
            m.stop()
        elif cmd == Cmd.E_STOP:
            m.emergency_stop()
        elif cmd == Cmd.SETRV and val > 0:
            lim.rot_vel_max_deg_s = min(float(val), self.opts.limits.rot_vel_max_deg_s)
        elif cmd == Cmd.SETRA and val:
            if val > 0:
                lim.rot_accel_deg_s2 = float(val)
            else:
                lim.rot_decel_deg_s2 = float(-val)
        elif cmd == Cmd.SETV and val > 0:
            lim.trans_vel_max_mm_s = float(val)
        elif cmd == Cmd.SETO:
            m.reset_odometry()
        elif cmd == Cmd.SONAR:
            self.sonar_on = bool(val)
        elif cmd == Cmd.CONFIG and self.opts.config:
            self._send(self._config())
        elif cmd == Cmd.HOSTBAUD:
            rate = {v: k for k, v in HOSTBAUD_CODES.items()}.get(val)
            if rate is not None:
                self._flush_out(math.inf)
                self.baud = rate

    def _end_session(self, why: str) -> None:
        log.info("emulator.session_end", why=why)
        self.model.hold()
        self.motors_enabled = False
        self.session = "wait"
        self._sync_expect = 0
        self._resume = None
        self._opened_at = None
        self.baud = self.opts.baud
        if why == "CLOSE" and self._link is not None and self._link.drops_client_on_disconnect:
            self._flush_out(math.inf)
            self._link.drop_client()  # AMRISim closes the TCP connection on CLOSE

    def _watchdog(self, now: float) -> None:
        if self.session != "open" or self._resume is not None:
            return
        if now - self._last_rx > self.opts.watchdog_ms / 1000.0 and self.model.busy:
            m = self.model
            self._resume = (m.heading_target_deg, m.rot_target_vel, m.trans_target_vel)
            m.stop()
            self.watchdog_trips += 1
            log.warning("emulator.watchdog_stop", silent_ms=round((now - self._last_rx) * 1000))

    def _maybe_disconnect(self, now: float) -> None:
        after = self.opts.disconnect_after_s
        if after is not None and self._opened_at is not None and now - self._opened_at >= after:
            self.opts.disconnect_after_s = None  # once
            self.inject_disconnect(self.opts.disconnect_for_s)

    # --- packets out ------------------------------------------------------------------------
    def _sip(self) -> Sip:
        m, f = self.model, self.factors
        omega = math.radians(m.rot_vel_deg_s)
        half_diff = omega / f.diff_rad_s  # (R-L)/2 in mm/s
        flags = (0x1 if self.motors_enabled else 0) | (0x1E if self.sonar_on else 0)
        flags |= 0x60 if self.estop_pressed else 0
        th = round(math.radians(m.odo_heading_deg) / f.angle_rad)
        return Sip(
            type=0x33 if m.moving else 0x32,
            x_raw=round(m.odo_x_mm / f.dist_mm) & 0x7FFF,
            y_raw=round(m.odo_y_mm / f.dist_mm) & 0x7FFF,
            th_raw=(th + 2048) % 4096 - 2048,
            left_vel=round(m.trans_vel_mm_s - half_diff),
            right_vel=round(m.trans_vel_mm_s + half_diff),
            battery_dv=self.opts.battery_dv,
            stall_bumpers=0x0101 if self.stall else 0,
            control=0,
            flags=flags,
            compass=0,
            grip_state=0, anport=0, analog=0, digin=0xFF, digout=0xFF,
            battery_x10=self.opts.battery_dv, charge_state=0,
            rot_vel_ddeg_s=round(m.rot_vel_deg_s * 10), fault_flags=0, lat_vel=0,
            temperature_c=-127, state_of_charge=0,
        )  # fmt: skip

    def _config(self) -> bytes:
        o, lim = self.opts, self.opts.limits
        return encode_config(
            {
                "robot_class": o.robot_class, "subclass": o.subclass, "serial": "EMU",
                "rot_vel_top": int(lim.rot_vel_max_deg_s),
                "trans_vel_top": int(lim.trans_vel_max_mm_s),
                "name": o.name, "sip_cycle_ms": o.sip_ms,
                "host_baud": HOSTBAUD_CODES.get(o.baud, 0),
                "watchdog_ms": o.watchdog_ms, "rot_vel_max": int(lim.rot_vel_max_deg_s),
                "rot_accel": int(lim.rot_accel_deg_s2), "rot_decel": int(lim.rot_decel_deg_s2),
                "auto_baud": 2, "firmware_version": o.firmware,
            },
            last_field="firmware_version",
        )  # fmt: skip

    def _send(self, payload: bytes) -> None:
        if self.opts.drop and self._rng.random() < self.opts.drop:
            return
        pkt = bytearray(frame(payload))
        if self.opts.corrupt and self._rng.random() < self.opts.corrupt:
            pkt[self._rng.randrange(len(pkt))] ^= 1 << self._rng.randrange(8)
        if self.opts.garbage and self._rng.random() < self.opts.garbage:
            if self._rng.random() < 0.3:  # a valid packet of a type the driver does not use
                noise = frame(bytes([self._rng.choice((0x90, 0xF0, 0x98, 0x62))]) + bytes(8))
            else:
                noise = bytes(self._rng.randrange(256) for _ in range(self._rng.randint(1, 24)))
            pkt[0:0] = noise
        self._out.append((time.monotonic() + self.opts.latency_ms / 1000.0, bytes(pkt)))

    def _flush_out(self, now: float) -> None:
        assert self._link is not None
        dead = time.monotonic() < self._dead_until
        while self._out and self._out[0][0] <= now:
            data = self._out.popleft()[1]
            if dead:
                continue
            client_baud = self._link.client_baud()
            if client_baud is not None and client_baud != self.baud:
                data = bytes(self._rng.randrange(256) for _ in data)  # what a wrong rate reads
            self._link.write(data)
