"""A shell in a private mount namespace (`unshare -rm`), for tests that need a disk that
fills up or a folder made read-only and writable again while a worker serves it, without
root and without touching the host's mounts: what is mounted there is seen by the
processes started there alone, and goes when the shell ends.

with MountNamespace(tmp_path / "ns") as ns:   # skips the test where unshare is refused
    ns.run(f"mount -t tmpfs -o size=8m tmpfs {d}")  # (rc, output), waited for
    ns.spawn(f"exec python -m offload.cli serve --db {d}/db.sqlite ...", log)  # in the background
    ns.run(f"dd if=/dev/zero of={d}/fill bs=4k")    # the disk full, under the worker

The network is the host's, so a worker spawned there is reached on 127.0.0.1. The shell
takes its commands through files in its control folder, one at a time, in order; at the
end the processes spawned get SIGTERM and are waited for.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType

import pytest

ROOT = Path(__file__).resolve().parents[2]
# Runs N.sh (waited for: N.out, then N.rc) and N.bg (in the background, its pid kept)
# in turn until `stop` appears; then the background ones are stopped and waited for.
_LOOP = r"""
C=$1; n=0; pids=""
while [ ! -e "$C/stop" ]; do
  if [ -e "$C/$n.sh" ]; then
    sh "$C/$n.sh" > "$C/$n.out" 2>&1; echo $? > "$C/$n.tmp"; mv "$C/$n.tmp" "$C/$n.rc"
    n=$((n+1))
  elif [ -e "$C/$n.bg" ]; then
    sh "$C/$n.bg" & pids="$pids $!"; echo started > "$C/$n.tmp"; mv "$C/$n.tmp" "$C/$n.rc"
    n=$((n+1))
  else
    sleep 0.02
  fi
done
[ -n "$pids" ] && kill -TERM $pids 2>/dev/null
wait
"""


class MountNamespace:
    """The shell (see the module docstring); `ctl` is its control folder, made here."""

    def __init__(self, ctl: Path) -> None:
        if shutil.which("unshare") is None:
            pytest.skip("no unshare here: a private mount namespace is needed")
        probe = subprocess.run(
            ["unshare", "-rm", "sh", "-c", f"mount -t tmpfs tmpfs '{ctl.parent}'"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        if probe.returncode != 0:
            pytest.skip(f"no private mount namespace here (unshare -rm): {probe.stderr.strip()}")
        ctl.mkdir(parents=True)
        self.ctl, self._n = ctl, 0
        self._proc = subprocess.Popen(
            ["unshare", "-rm", "sh", "-c", _LOOP, "sh", str(ctl)],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )

    def run(self, command: str, timeout_s: float = 120.0) -> tuple[int, str]:
        """Run `command` there and wait for it: (its exit code, its output)."""
        n = self._submit(command, "sh", timeout_s)
        return int((self.ctl / f"{n}.rc").read_text()), (self.ctl / f"{n}.out").read_text()

    def spawn(self, command: str, log: Path) -> None:
        """Start `command` there in the background, its output to `log`; stopped at
        `close`. Use `exec` so the signal reaches the program, not a shell."""
        self._submit(f"{command} > '{log}' 2>&1", "bg", 10.0)

    def python(self, *args: str) -> str:
        """A command line running this interpreter with `args` (quoted)."""
        return shlex.join((sys.executable, *args))

    def _submit(self, command: str, kind: str, timeout_s: float) -> int:
        n, self._n = self._n, self._n + 1
        tmp = self.ctl / f"{n}.write"
        tmp.write_text(command + "\n")
        tmp.rename(self.ctl / f"{n}.{kind}")  # whole, so the shell never reads half of it
        deadline = time.monotonic() + timeout_s
        while not (self.ctl / f"{n}.rc").exists():
            if self._proc.poll() is not None:
                raise RuntimeError(f"the namespace's shell ended ({self._proc.returncode})")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{command!r} did not end within {timeout_s:g} s")
            time.sleep(0.02)
        return n

    def close(self) -> None:
        """Stop the processes spawned and the shell (safe to call twice)."""
        if self._proc.poll() is None:
            (self.ctl / "stop").touch()
            try:
                self._proc.wait(30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(10)

    def __enter__(self) -> MountNamespace:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
