"""The robot-side disk spool: every frame of an open sweep, durable before it is sent.

Layout under the spool directory::

    <sweep_id>/sweep.json        {"mode", "place", "visit", "started"}
    <sweep_id>/000007.frame      b"OFS1" + u32 header length (big-endian) + msgpack header + image

Each file is written to a temporary name, fsynced, renamed into place and the folder
fsynced, so a frame is either wholly in the spool or absent even if the robot loses
power. A sweep's folder is removed only once its `final` answer has been received,
so a restarted robotd (or a new worker) can be given the whole sweep again.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import time
from pathlib import Path

from offload.codec import pack, unpack_header
from offload.protocol import SWEEP_ID_RE, Frame, Mode
from robotd.errors import OffloadError, ProtocolError

_MAGIC = b"OFS1"
_LEN = struct.Struct(">I")


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    # The rename itself is durable only once the directory entry is on disk.
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


class Spool:
    """Frames of open sweeps on disk, one file per frame (see module docstring)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def _dir(self, sweep_id: str) -> Path:
        if not SWEEP_ID_RE.match(sweep_id):
            raise ValueError(f"sweep id {sweep_id!r} must match {SWEEP_ID_RE.pattern}")
        return self.root / sweep_id

    def open_sweep(self, sweep_id: str, mode: Mode, place: str | None, visit: str | None) -> None:
        """Record a new sweep; an existing one with other settings is an OffloadError."""
        d = self._dir(sweep_id)
        meta = {"mode": mode, "place": place, "visit": visit}
        if (d / "sweep.json").exists():
            old = self.meta(sweep_id)
            if {k: old.get(k) for k in meta} != meta:
                raise OffloadError(f"sweep {sweep_id} is already spooled as {old}; use resume()")
            return
        d.mkdir(exist_ok=True)
        _write_atomic(d / "sweep.json", json.dumps({**meta, "started": time.time()}).encode())

    def meta(self, sweep_id: str) -> dict[str, object]:
        """The sweep's settings; OffloadError if it is not spooled."""
        path = self._dir(sweep_id) / "sweep.json"
        try:
            return dict(json.loads(path.read_bytes()))
        except FileNotFoundError as err:
            raise OffloadError(f"no spooled sweep {sweep_id} under {self.root}") from err

    def put(self, frame: Frame, image: bytes) -> None:
        """Store one frame durably (returns after fsync)."""
        header = pack(frame)
        data = _MAGIC + _LEN.pack(len(header)) + header + image
        _write_atomic(self._dir(frame.sweep_id) / f"{frame.seq:06d}.frame", data)

    def get(self, sweep_id: str, seq: int) -> tuple[Frame, bytes]:
        """Read a spooled frame back; ProtocolError if the file is damaged."""
        data = (self._dir(sweep_id) / f"{seq:06d}.frame").read_bytes()
        if data[:4] != _MAGIC or len(data) < 8:
            raise ProtocolError(f"spooled frame {sweep_id}/{seq} is damaged")
        (n,) = _LEN.unpack_from(data, 4)
        frame = Frame.model_validate(unpack_header(data[8 : 8 + n]))
        return frame, data[8 + n :]

    def seqs(self, sweep_id: str) -> list[int]:
        """Sequence numbers spooled for a sweep, ascending."""
        d = self._dir(sweep_id)
        if not d.is_dir():
            return []
        return sorted(int(p.stem) for p in d.glob("*.frame") if p.stem.isdigit())

    def sweeps(self) -> list[str]:
        """Ids of every sweep still in the spool (not yet finished)."""
        return sorted(p.parent.name for p in self.root.glob("*/sweep.json"))

    def drop(self, sweep_id: str) -> None:
        """Forget a finished sweep (its final answer was received)."""
        shutil.rmtree(self._dir(sweep_id), ignore_errors=True)
