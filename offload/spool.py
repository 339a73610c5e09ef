"""The robot-side disk spool: every frame of an open sweep, durable before it is sent.

Layout under the spool directory::

    <sweep_id>/sweep.json        {"mode", "place", "visit", "started"}
    <sweep_id>/000007.frame      b"OFS1" + u32 header length (big-endian) + msgpack header + image

Each file is written to a temporary name, fsynced, renamed into place and the folder
fsynced, so a frame is either wholly in the spool or absent even if the robot loses
power; a write that fails (a full disk) leaves no temporary file and raises OffloadError
saying so. A sweep's folder is removed only once its `final` answer has been received,
so a restarted robotd (or a new worker) can be given the whole sweep again. `check` reads
a sweep back whole before it is resumed, so a damaged file (torn, empty, foreign) fails
that one sweep with a reason naming the file rather than midway through its replay.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import struct
import time
from pathlib import Path

from pydantic import ValidationError

from offload.codec import pack, unpack_header
from offload.protocol import SWEEP_ID_RE, Frame, Mode
from robotd.errors import ConfigError, OffloadError, ProtocolError

_MAGIC = b"OFS1"
_LEN = struct.Struct(">I")


def _write_atomic(path: Path, data: bytes) -> None:
    """`data` as `path`, durably, or not at all: raises OffloadError (the temporary file
    removed) when the disk is full or the write fails otherwise."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            view = memoryview(data)
            while view:  # os.write may write less than it was given
                view = view[os.write(fd, view) :]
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
    except OSError as err:
        tmp.unlink(missing_ok=True)
        full = " (the disk is full)" if err.errno in (errno.ENOSPC, errno.EDQUOT) else ""
        raise OffloadError(
            f"cannot spool {path.parent.name}/{path.name} under {path.parent.parent}: "
            f"{err.strerror or err}{full}"
        ) from err


class Spool:
    """Frames of open sweeps on disk, one file per frame (see module docstring)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        """The spool in folder `root`, made if absent; ConfigError naming it where it
        cannot be (a file there, no permission)."""
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except FileExistsError as err:
            raise ConfigError(f"spool folder {self.root} is a file, not a folder") from err
        except OSError as err:
            raise ConfigError(f"cannot make the spool folder {self.root}: {err.strerror}") from err

    def _dir(self, sweep_id: str) -> Path:
        if not SWEEP_ID_RE.match(sweep_id):
            raise ProtocolError(f"sweep id {sweep_id!r} must match {SWEEP_ID_RE.pattern}")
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
        try:
            d.mkdir(exist_ok=True)
        except OSError as err:
            # a spool folder made read-only, or a file where the sweep's folder goes: the
            # job fails saying so, as for a frame that cannot be written (not a traceback)
            what = " (a file is where the sweep's folder goes)" if d.exists() else ""
            raise OffloadError(
                f"cannot spool sweep {sweep_id} under {self.root}: {err.strerror or err}{what}"
            ) from err
        _write_atomic(d / "sweep.json", json.dumps({**meta, "started": time.time()}).encode())

    def meta(self, sweep_id: str) -> dict[str, object]:
        """The sweep's settings; OffloadError if it is not spooled, ProtocolError naming
        sweep.json where it is damaged (empty, torn, not a sweep's settings)."""
        try:
            raw = (self._dir(sweep_id) / "sweep.json").read_bytes()
        except FileNotFoundError as err:
            raise OffloadError(f"no spooled sweep {sweep_id} under {self.root}") from err
        except OSError as err:
            raise self._damaged(sweep_id, "sweep.json", err.strerror or str(err)) from err
        try:
            meta = json.loads(raw)
        except ValueError as err:
            raise self._damaged(
                sweep_id, "sweep.json", f"not JSON ({len(raw)} bytes): {err}"
            ) from err
        if not isinstance(meta, dict) or meta.get("mode") not in ("learn", "localise"):
            raise self._damaged(sweep_id, "sweep.json", f"not a sweep's settings: {meta!r:.200}")
        return meta

    def _damaged(self, sweep_id: str, name: str, why: str) -> ProtocolError:
        return ProtocolError(
            f"spooled sweep {sweep_id} is damaged: {self._dir(sweep_id) / name}: {why}"
        )

    def put(self, frame: Frame, image: bytes) -> None:
        """Store one frame durably (returns after fsync)."""
        header = pack(frame)
        data = _MAGIC + _LEN.pack(len(header)) + header + image
        _write_atomic(self._dir(frame.sweep_id) / f"{frame.seq:06d}.frame", data)

    def get(self, sweep_id: str, seq: int) -> tuple[Frame, bytes]:
        """Read a spooled frame back; ProtocolError if the file is damaged."""
        data = (self._dir(sweep_id) / f"{seq:06d}.frame").read_bytes()
        if data[:4] != _MAGIC or len(data) < 8:
            raise ProtocolError(f"spooled frame {sweep_id}/{seq} is damaged ({len(data)} bytes)")
        (n,) = _LEN.unpack_from(data, 4)
        if 8 + n > len(data):
            raise ProtocolError(f"spooled frame {sweep_id}/{seq} is torn ({len(data)} bytes)")
        try:
            frame = Frame.model_validate(unpack_header(data[8 : 8 + n]))
        except ValidationError as err:
            raise ProtocolError(f"spooled frame {sweep_id}/{seq} has a bad header: {err}") from err
        return frame, data[8 + n :]

    def check(self, sweep_id: str) -> tuple[dict[str, object], list[int]]:
        """Read the whole spooled sweep back (its settings and every frame) and return
        (its settings, its seqs). Raises OffloadError if it is not spooled, ProtocolError
        naming the first file that is damaged (empty, torn, not a frame of this sweep, or
        not a file at all)."""
        meta = self.meta(sweep_id)
        d = self._dir(sweep_id)

        def damaged(name: str, why: str) -> ProtocolError:
            return self._damaged(sweep_id, name, why)

        for name in sorted(p.name for p in d.glob("*.frame")):
            stem = name.removesuffix(".frame")
            if not (stem.isdigit() and len(stem) == 6):
                raise damaged(name, "not a frame's name (NNNNNN.frame)")
        seqs = self.seqs(sweep_id)
        for seq in seqs:
            name = f"{seq:06d}.frame"
            try:
                frame, image = self.get(sweep_id, seq)
            except OSError as err:
                raise damaged(name, err.strerror or str(err)) from err
            except ProtocolError as err:
                raise damaged(name, str(err)) from err
            if (frame.sweep_id, frame.seq) != (sweep_id, seq):
                raise damaged(name, f"holds frame {frame.seq} of sweep {frame.sweep_id}")
            if frame.nbytes != len(image):
                raise damaged(name, f"image of {len(image)} bytes, its header says {frame.nbytes}")
        return meta, seqs

    def seqs(self, sweep_id: str) -> list[int]:
        """Sequence numbers spooled for a sweep, ascending."""
        d = self._dir(sweep_id)
        if not d.is_dir():
            return []
        return sorted(int(p.stem) for p in d.glob("*.frame") if p.stem.isdigit())

    def sweeps(self) -> list[str]:
        """Ids of every sweep still in the spool (not yet finished)."""
        return sorted(p.parent.name for p in self.root.glob("*/sweep.json"))

    def folders(self) -> list[str]:
        """Every folder named like a sweep id, whether or not its sweep.json was written
        (a crash may come between the two); anything else in the spool is not ours."""
        dirs = (p for p in self.root.iterdir() if p.is_dir())
        return sorted(p.name for p in dirs if SWEEP_ID_RE.match(p.name))

    def has(self, sweep_id: str) -> bool:
        """Whether the sweep is spooled (its sweep.json is there)."""
        return (self._dir(sweep_id) / "sweep.json").is_file()

    def drop(self, sweep_id: str) -> None:
        """Forget a finished sweep (its final answer was received). Its sweep.json goes
        first (durably), so a drop cut short by a crash leaves no sweep to resume with
        some of its frames missing, only a folder that `has` says is not spooled."""
        d = self._dir(sweep_id)
        try:
            (d / "sweep.json").unlink()
            dfd = os.open(d, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass  # not there (already dropped, or never written): the folder goes anyway
        shutil.rmtree(d, ignore_errors=True)
