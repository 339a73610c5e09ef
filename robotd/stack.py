"""Run the whole stack as real processes: offload worker, ARCOS emulator, robotd.

Used by `python -m robotd.demo` and the end-to-end tests. Every process is started by
`Stack.start` and ended by `Stack.close` (SIGTERM, then SIGKILL after a grace period), by
its own pid; each one's output goes to a log file in the stack's folder.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import tomli_w

from robotd.control_client import ControlClient
from robotd.errors import RobotdError


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Stack:
    """Processes of one run, all under `root`."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("ROBOTD_")}
        self.env.update(PYTHONUNBUFFERED="1")
        self.env.pop("NOTIFY_SOCKET", None)

    # --- processes --------------------------------------------------------------------
    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> Any:
        """Start `argv` (a python -m module line) as process `name`, output to name.log."""
        if name in self.procs and self.procs[name].poll() is None:
            raise RobotdError(f"{name} is already running")
        log = open(self.root / f"{name}.log", "ab")  # noqa: SIM115 (closed with the process)
        proc = subprocess.Popen(
            [sys.executable, *argv],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**self.env, **(env or {})},
            cwd=self.root,
        )
        log.close()
        self.procs[name] = proc
        return proc

    def stop(self, name: str, timeout_s: float = 10.0) -> int | None:
        """SIGTERM process `name`, SIGKILL it after `timeout_s`; its exit code."""
        proc = self.procs.pop(name, None)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        return proc.returncode

    def kill(self, name: str) -> None:
        """SIGKILL process `name` (a crash)."""
        proc = self.procs.pop(name)
        proc.kill()
        proc.wait(5)

    def close(self) -> None:
        # robotd first (it stops the robot), then the robot, then the worker.
        for name in sorted(self.procs, key=lambda n: (not n.startswith("robotd"), n)):
            self.stop(name)

    def log_text(self, name: str) -> str:
        p = self.root / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    # --- the pieces ----------------------------------------------------------------
    def keys(self) -> Path:
        """CURVE keys for one worker and one robot (offload keys init)."""
        d = self.root / "keys"
        if not (d / "worker.key_secret").exists():
            from offload.keys import init_keys

            init_keys(d)
        return d

    def worker(self, db: Path, port: int, insecure: bool = False, name: str = "worker") -> str:
        """Start `offload serve` on 127.0.0.1:`port`; returns its endpoint."""
        sec = ["--insecure"] if insecure else ["--keys", str(self.keys())]
        endpoint = f"tcp://127.0.0.1:{port}"
        self.start(
            name,
            [
                "-m",
                "offload.cli",
                "serve",
                "--db",
                str(db),
                "--bind",
                endpoint,
                *sec,
                "--json-logs",
            ],
        )
        return endpoint

    def emulator(
        self,
        port: int,
        place: str,
        x_m: float = 0.0,
        y_m: float = 0.0,
        heading_deg: float = 0.0,
        seed: int = 1,
        extra: list[str] | None = None,
        name: str = "emulator",
    ) -> tuple[str, Path]:
        """Start the ARCOS emulator at a place; returns (base URL, true-pose file)."""
        pose = self.root / f"{name}.pose.json"
        self.start(
            name,
            [
                "-m",
                "hal.arcos_emulator",
                "--tcp",
                f"127.0.0.1:{port}",
                "--world",
                "demo",
                "--place",
                place,
                "--x",
                str(x_m),
                "--y",
                str(y_m),
                "--heading",
                str(heading_deg),
                "--seed",
                str(seed),
                "--pose-file",
                str(pose),
                *(extra or []),
            ],
        )
        wait_for(lambda: _port_open(port), 20.0, f"ARCOS emulator on port {port}")
        return f"arcos+tcp://127.0.0.1:{port}", pose

    def robotd_config(
        self,
        name: str,
        base_url: str,
        camera_url: str,
        endpoint: str,
        insecure: bool = False,
        **sections: dict[str, Any],
    ) -> Path:
        """Write robotd's TOML for this stack; `sections` override (e.g. sweep={...})."""
        cfg: dict[str, Any] = {
            "state_dir": str(self.root / f"{name}-state"),
            "control_socket": str(self.root / f"{name}.sock"),
            "control_group": "",
            "base": {"url": base_url},
            "camera": {"url": camera_url},
            "worker": {"endpoints": [endpoint], "insecure": insecure},
            "log": {"format": "json"},
        }
        if not insecure:
            k = self.keys()
            cfg["worker"].update(
                server_public_key=str(k / "worker.key"), client_key=str(k / "robot.key_secret")
            )
        for section, values in sections.items():
            cfg.setdefault(section, {}).update(values)
        path = self.root / f"{name}.toml"
        path.write_text(tomli_w.dumps(cfg))
        return path

    def robotd(self, config: Path, name: str = "robotd", timeout_s: float = 30.0) -> Path:
        """Start robotd with `config`; returns its control socket once it answers."""
        import tomllib

        # a socket a SIGKILLed robotd left behind is robotd's to replace (robotd.control)
        sock = Path(tomllib.loads(config.read_text())["control_socket"])
        proc = self.start(name, ["-m", "robotd.main", "--config", str(config)])

        def up() -> bool:
            if proc.poll() is not None:
                raise RobotdError(f"robotd exited with {proc.returncode}:\n{self.log_text(name)}")
            try:
                with ControlClient(sock, timeout_s=2.0) as c:
                    return bool(c.request({"cmd": "status"}).get("ok"))
            except (ConnectionError, OSError):
                return False

        wait_for(up, timeout_s, "robotd's control socket")
        return sock


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def wait_for(pred: Any, timeout_s: float, what: str, interval_s: float = 0.05) -> None:
    """Poll `pred` until true; RobotdError naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise RobotdError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def request(sock: Path, req: dict[str, Any], timeout_s: float = 10.0) -> dict[str, Any]:
    """One control request to robotd at `sock`."""
    with ControlClient(sock, timeout_s=timeout_s) as c:
        return c.request(req)


def wait_job(sock: Path, job_id: int, timeout_s: float) -> dict[str, Any]:
    """Poll until job `job_id` has finished; returns it."""
    out: dict[str, Any] = {}

    def done() -> bool:
        out.update(request(sock, {"cmd": "job", "id": job_id})["job"])
        return out["state"] in ("succeeded", "failed", "cancelled")

    wait_for(done, timeout_s, f"job {job_id}", interval_s=0.2)
    return out
