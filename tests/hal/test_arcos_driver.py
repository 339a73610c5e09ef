"""The ARCOS driver against the emulator: handshake recovery, baud, watchdog, faults."""

from __future__ import annotations

import time

import pytest

from hal.arcos import Cmd
from hal.base import wait_until
from hal.base.arcos import ArcosBase
from robotd.errors import DeviceNotFoundError, HalError, HalTimeoutError


def _cmds(emu) -> list[int]:  # type: ignore[no-untyped-def]
    return [c for _, c, _ in emu.command_log()]


def test_motors_disabled_until_enable(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """The robot starts with motors off; the driver sends zero velocity, then ENABLE 1."""
    emu = make_emulator()
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    cmds = _cmds(emu)
    # STOP, SYNC0, SYNC1, SYNC2, OPEN, then zero velocity before anything else.
    want = [Cmd.STOP, 0, 1, 2, Cmd.OPEN, Cmd.VEL, Cmd.RVEL, Cmd.CONFIG, Cmd.ENABLE]
    assert want == cmds[: len(want)]


def test_emulator_motors_off_after_open(make_emulator) -> None:  # type: ignore[no-untyped-def]
    """The emulated firmware reports motors disabled in the SIPs right after OPEN."""
    import serial

    from hal.arcos import Packetizer, frame, parse_sip

    emu = make_emulator()
    with serial.serial_for_url(emu.start_pty(), baudrate=9600, timeout=0.05) as port:
        for n in (0, 1, 2):
            port.write(frame(bytes([n])))
            time.sleep(0.1)
        port.write(frame(bytes([Cmd.OPEN])))
        pk = Packetizer()
        sips: list = []
        end = time.monotonic() + 2
        while not sips and time.monotonic() < end:
            sips = [parse_sip(p) for p in pk.feed(port.read(256)) if p[0] in (0x32, 0x33)]
    assert False is sips[0].motors_enabled


def test_baud_auto_detects_38400(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """baud=auto finds a robot running at 38400."""
    emu = make_emulator(baud=38400)
    base = make_base(f"arcos://{emu.start_pty()}?baud=auto&sync_timeout_ms=200")
    assert 38400 == base.connect(timeout_s=15).baud


def test_wrong_baud_says_what_happened(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """A robot at 38400 asked at 9600 only: the error names SYNC0, the rate and the port,
    and that the robot may be on at another rate (baud=auto finds it)."""
    emu = make_emulator(baud=38400)
    path = emu.start_pty()
    base = make_base(f"arcos://{path}?baud=9600&sync_timeout_ms=200")
    with pytest.raises(HalTimeoutError) as info:
        base.connect(timeout_s=5)
    said = f"no reply to SYNC0 at 9600 baud on {path}: is the robot on? (or at another rate: "
    said += "baud=auto)"
    assert said == str(info.value)


def test_switch_baud(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """switch_baud=38400 moves a 9600-baud robot to 38400 (HOSTBAUD) and keeps talking."""
    emu = make_emulator()
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600&switch_baud=38400")
    info = base.connect(timeout_s=10)
    base.rotate_by(10, timeout_s=5)
    assert (38400, 38400) == (info.baud, emu.baud)


def test_missing_port_is_device_not_found(make_base) -> None:  # type: ignore[no-untyped-def]
    """A serial path that does not exist raises DeviceNotFoundError naming it."""
    base = make_base("arcos:///dev/does-not-exist-0?baud=9600")
    with pytest.raises(DeviceNotFoundError, match="/dev/does-not-exist-0"):
        base.connect(timeout_s=2)


def test_tcp_refused_is_device_not_found(make_base) -> None:  # type: ignore[no-untyped-def]
    """Nothing listening on the TCP port raises DeviceNotFoundError."""
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    base = make_base(f"arcos+tcp://127.0.0.1:{port}")
    with pytest.raises(DeviceNotFoundError, match=f"127.0.0.1:{port}"):
        base.connect(timeout_s=2)


def test_still_open_session_is_closed_and_resynced(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """A session left open by a vanished client is CLOSEd and the handshake redone."""
    emu = make_emulator()
    path = emu.start_pty()
    first = make_base(f"arcos://{path}?baud=9600")
    first.connect(timeout_s=10)
    first._stop_io.set()  # the client vanishes without CLOSE
    first._thread.join(2)
    first._close_port()
    assert wait_until(lambda: emu.session == "open", 1.0)
    second = make_base(f"arcos://{path}?baud=9600")
    second.connect(timeout_s=10)
    assert (1, 2) == (second.sessions_closed, emu.sessions_opened)


def test_old_firmware_without_config(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """A P2OS that never answers CONFIG still connects, with no firmware string."""
    emu = make_emulator(config=False, sip_fields="p2os")
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    info = base.connect(timeout_s=10)
    assert ("", None) == (info.firmware, base.config)


def test_p2os_sip_rotation_from_wheels(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """Without the ROTVEL extra, turning still completes (speed from the wheel speeds)."""
    emu = make_emulator(sip_fields="p2os")
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    assert False is base.rotate_by(20, timeout_s=5).moving


def test_config_watchdog_read(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """The watchdog period comes from CONFIG and the PULSE period stays well inside it."""
    emu = make_emulator(watchdog_ms=800)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    assert (800, 0.2) == (base.config.watchdog_ms, base._pulse_s)


def test_pulses_keep_the_link(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """An idle driver sends PULSEs, so the robot's watchdog never trips."""
    emu = make_emulator(watchdog_ms=600)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    base._write(Cmd.RVEL, 20)
    time.sleep(1.5)
    base.stop()
    assert (0, True) == (emu.watchdog_trips, len(emu.received(Cmd.PULSE)) >= 5)


def test_watchdog_stops_robot_when_driver_silent(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """When the driver goes silent the robot stops after its watchdog period."""
    emu = make_emulator(watchdog_ms=500)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    base._write(Cmd.RVEL, 60)
    assert wait_until(lambda: emu.model.moving, 1.0)
    base.keepalive_paused = True
    assert wait_until(lambda: emu.watchdog_trips == 1 and not emu.model.moving, 2.0)


def test_firmware_resumes_motion_after_watchdog(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """The emulated firmware resumes the last motion on the next PULSE (the hazard)."""
    emu = make_emulator(watchdog_ms=400)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    base._write(Cmd.RVEL, 60)
    base.keepalive_paused = True
    assert wait_until(lambda: emu.watchdog_trips == 1 and not emu.model.moving, 2.0)
    base._write(Cmd.PULSE)
    assert wait_until(lambda: emu.model.moving, 1.0)
    base.stop()


def test_reconnect_after_pty_disconnect_sends_stop_first(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """After a dead link the driver re-syncs, and its first packet is STOP: no resume."""
    emu = make_emulator(watchdog_ms=400)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600&link_timeout_ms=400")
    base.connect(timeout_s=10)
    base._write(Cmd.RVEL, 60)
    assert wait_until(lambda: emu.model.moving, 1.0)
    emu.inject_disconnect(1.2)
    back = emu._dead_until
    assert wait_until(lambda: base.reconnects == 1 and base._up, 8.0)
    first_after = next(c for t, c, _ in emu.command_log() if t >= back)
    time.sleep(0.3)
    assert (Cmd.STOP, False, 1) == (first_after, emu.model.moving, base.sessions_closed)


def test_rotate_works_after_pty_reconnect(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """After recovering from a disconnect the base turns again."""
    emu = make_emulator()
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600&link_timeout_ms=400")
    base.connect(timeout_s=10)
    emu.inject_disconnect(0.8)
    assert wait_until(lambda: base.reconnects == 1 and base._up, 8.0)
    assert False is base.rotate_by(10, timeout_s=5).moving


def test_rotate_works_after_tcp_disconnect(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """A dropped TCP connection is redialled and the base turns again."""
    emu = make_emulator()
    host, port = emu.start_tcp()
    base = make_base(f"arcos+tcp://{host}:{port}")
    base.connect(timeout_s=10)
    emu.inject_disconnect(0.5)
    assert wait_until(lambda: base.reconnects == 1 and base._up, 8.0)
    assert False is base.rotate_by(10, timeout_s=5).moving


def test_turns_through_garbage_corruption_and_drops(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """With noise, flipped bits, unknown packets and lost packets, 10 deg steps still land."""
    emu = make_emulator(garbage=0.2, corrupt=0.1, drop=0.05, seed=7)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=15)
    for _ in range(6):
        base.rotate_by(10, timeout_s=5)
    assert abs(emu.model.odo_heading_deg - 60.0) <= 1.5 * 6
    assert base._pk.bad_packets + base._pk.skipped_bytes > 0


def test_turns_with_latency(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """60 ms of link latency each way still gives a clean 10 deg step."""
    emu = make_emulator(latency_ms=60)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    st = base.rotate_by(10, timeout_s=5)
    assert abs(st.pose.heading_deg - 10.0) <= 1.5


def test_close_disables_motors_and_closes(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """close() sends STOP, ENABLE 0 and CLOSE, and the robot goes back to its wait state."""
    emu = make_emulator()
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    base.close()
    assert wait_until(lambda: emu.session == "wait", 1.0)
    assert [Cmd.STOP, Cmd.ENABLE, Cmd.CLOSE] == [c for c in _cmds(emu) if c != Cmd.PULSE][-3:]


def test_pose_file_follows_true_heading(make_emulator, make_base, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The emulator publishes its true pose: a 90 deg turn from 37 deg reads 127 deg."""
    from hal.sim_pose import FilePoseSource

    pose_file = tmp_path / "pose.json"
    emu = make_emulator(heading_deg=37.0, pose_file=str(pose_file), place="lab")
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    base.rotate_by(90, timeout_s=5)
    time.sleep(0.15)
    pose = FilePoseSource(pose_file).true_pose()
    assert ("lab", 127.0) == (pose.place, round(pose.heading_deg, 1))


def test_base_is_arcos_class(make_base) -> None:  # type: ignore[no-untyped-def]
    """open_base picks ArcosBase for arcos+tcp:// URLs."""
    assert isinstance(make_base("arcos+tcp://127.0.0.1:8101"), ArcosBase)


def test_scheduled_disconnect_option_recovers(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """--disconnect-after (EmulatorOptions.disconnect_after_s) kills the link once; the
    driver reconnects by itself."""
    emu = make_emulator(disconnect_after_s=0.5, disconnect_for_s=0.6)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600&link_timeout_ms=300")
    base.connect(timeout_s=10)
    assert wait_until(lambda: base.reconnects == 1 and base._up, 8.0)


def test_real_defaults_sip_rate_and_watchdog(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """With the firmware defaults (SIPs every 100 ms, 2 s watchdog) a silent driver's robot
    keeps going at 1.5 s and has stopped by 2.6 s."""
    emu = make_emulator(sip_ms=100, watchdog_ms=2000)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600&link_timeout_ms=5000")
    base.connect(timeout_s=10)
    seq0 = base._sip_seq
    base._write(Cmd.RVEL, 30)
    base.keepalive_paused = True
    time.sleep(1.5)
    moving_at_1_5 = emu.model.moving
    sips = base._sip_seq - seq0
    time.sleep(1.1)
    assert (True, False, True) == (moving_at_1_5, emu.model.moving, 11 <= sips <= 17)


def test_emulator_registers_true_pose_in_process(make_emulator) -> None:  # type: ignore[no-untyped-def]
    """With robot=NAME the emulator is the pose source a sim://?robot=NAME camera looks up."""
    from hal import sim_pose

    emu = make_emulator(robot="emu-reg", heading_deg=-20.0, place="hall")
    emu.start_pty()
    pose = sim_pose.lookup("emu-reg").true_pose()
    assert ("hall", -20.0) == (pose.place, pose.heading_deg)


def test_whole_chain_emulator_to_sim_camera(make_emulator, make_base, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Driver -> pty bytes -> emulator -> pose file -> sim camera: the frame after a 90 deg
    turn is the view at the true heading 37 + 90 deg."""
    import numpy as np

    from hal.camera import open_camera
    from hal.sim_pose import TruePose, write_pose_file

    pose_file = tmp_path / "pose.json"
    emu = make_emulator(heading_deg=37.0, place="kitchen", pose_file=str(pose_file))
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    rest = base.rotate_by(90, timeout_s=5).stamp_s
    time.sleep(0.15)  # one SIP cycle: the emulator rewrites the pose file
    with open_camera(f"sim://?pose_file={pose_file}&imperfect=none&width=160&height=120") as cam:
        cam.open(timeout_s=5)
        got = cam.grab(timeout_s=5, not_before_s=rest).image
    ref_file = tmp_path / "ref.json"
    write_pose_file(ref_file, TruePose("demo", "kitchen", 0.0, 0.0, 127.0))
    with open_camera(f"sim://?pose_file={ref_file}&imperfect=none&width=160&height=120") as cam:
        cam.open(timeout_s=5)
        want = cam.grab(timeout_s=5).image
    assert 2.0 > float(np.abs(got.astype(int) - want.astype(int)).mean())


def test_reconnect_after_baud_switch(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """After a HOSTBAUD switch a dead link is recovered at the switched rate."""
    emu = make_emulator()
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600&switch_baud=38400&link_timeout_ms=400")
    base.connect(timeout_s=10)
    emu.inject_disconnect(0.8)
    assert wait_until(lambda: base.reconnects == 1 and base._up, 8.0)
    assert (38400, False) == (base.baud, base.rotate_by(10, timeout_s=5).moving)


@pytest.mark.parametrize("reconnect", ["1", "0"])
def test_a_link_lost_and_back_is_told_to_a_sweep(make_emulator, make_base, reconnect: str) -> None:  # type: ignore[no-untyped-def]
    """The driver counts its link losses, so robotd's sweep learns of one that came and went
    while no call of its own failed (robotd.base_link), and knows whether to wait for the
    link: with reconnect=0 it does not come back, and the error is the sweep's to fail on."""
    from robotd.base_link import BaseLinkLost, check_link, lost_link

    emu = make_emulator()
    base = make_base(
        f"arcos://{emu.start_pty()}?baud=9600&link_timeout_ms=300&reconnect={reconnect}"
    )
    base.connect(timeout_s=10)
    before = base.link_losses()
    check_link(base, before)  # nothing lost: no error
    emu.inject_disconnect(0.6)
    assert wait_until(lambda: base.link_down() is not None, 5.0)
    if reconnect == "0":
        err = HalError(base.link_down() or "")
        assert (False, None) == (base.link_recovers(), lost_link(base, err))
        return
    assert wait_until(lambda: base.link_down() is None, 8.0)
    with pytest.raises(BaseLinkLost, match="went down and came back") as lost:
        check_link(base, before)
    assert (1, True, str(lost.value)) == (
        base.link_losses() - before,
        base.link_recovers(),
        lost_link(base, lost.value),
    )
