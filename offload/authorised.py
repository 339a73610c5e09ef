"""Who may talk to a CURVE server while it serves: the public keys in an authorised-key
folder (``robots/``, ``workers/``, offload.keys), re-read when the folder changes.

ZeroMQ's ZAP handler checks a key only at the handshake, so a key removed from the folder
would go on being served on its open connection. `AuthorisedKeys` is therefore asked
twice, from one key set: by the ZAP handler (`start_authenticator`) at each handshake, and
by the serving loops (`admits`) for each message's sender (offload.transport `peer_of`).
The folder is looked at at most every `CHECK_S`: its listing (names, inodes, sizes,
modification times) compared, and the keys re-read only when it changed. A folder that
cannot be read, or a file in it that is not a certificate, keeps the last good set (an
error logged once, naming it), as a worker refuses to start on one: ZeroMQ's own loader
would then have authorised none of the folder's keys.

Each key is known by its file's name too (robots/NAME.key, from `offload keys add NAME`),
so the logs name a robot as the lab does (`name_of`); `KeyNames` names keys by a folder
for a process that does not authorise by it (a pool worker, offload.pool_worker).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from pathlib import Path

import structlog
import zmq
from zmq.auth.thread import ThreadAuthenticator

from offload import keys
from robotd.errors import ConfigError

log = structlog.get_logger("offload.keys")
# how often, at most, a folder is looked at: a revocation takes effect within about this
CHECK_S = 1.0
# refused keys remembered for `refused_within`: anyone may try a handshake, so bounded
MAX_REFUSED = 64

Listing = tuple[tuple[str, int, int, int], ...]


def _listing(folder: Path) -> Listing:
    """(name, inode, size, mtime ns) of each ``*.key`` in `folder` (keys.key_files).
    Raises ConfigError naming the folder where it is gone or cannot be read."""
    found = []
    for e in keys.key_files(folder):
        try:
            st = e.stat()
        except FileNotFoundError:  # removed while listed: the next look sees it gone
            continue
        except OSError as err:
            raise ConfigError(f"cannot read {e.path}: {err.strerror}") from err
        found.append((e.name, st.st_ino, st.st_size, st.st_mtime_ns))
    return tuple(found)


def _names(found: Mapping[Path, bytes]) -> dict[bytes, str]:
    """Key -> NAME for each NAME.key of `keys.authorised_keys`; a key in two files (a copy)
    keeps the first file's name, by name."""
    names: dict[bytes, str] = {}
    for path in sorted(found):
        names.setdefault(found[path], path.stem)
    return names


def label(names: Mapping[bytes, str], key: str) -> str:
    """A robot as the logs name it: the NAME of its NAME.key in `names`, else its key's
    first 8 characters (a key with no file: revoked since); "" without CURVE (key "")."""
    return names.get(key.encode(), key[:8])


class AuthorisedKeys:
    """The public keys (Z85) authorised in `folder` for ZAP `domain` ("robots",
    "workers"), kept current while serving (module docstring); thread-safe, as the ZAP
    handler's thread and a serving loop ask it.

    Raises ConfigError naming the folder when it is missing or unreadable, and every file
    in it that is not a certificate: a server refuses to start on those. `clock` (seconds,
    monotonic) is for tests.
    """

    def __init__(
        self, domain: str, folder: Path, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.domain, self.folder, self._clock = domain, folder, clock
        self._lock = threading.Lock()
        self._listing = _listing(folder)
        self._names = _names(keys.authorised_keys(folder))
        self._keys = frozenset(self._names)
        self._due = clock() + CHECK_S
        self._reported = ""  # the error last logged, so a lasting one is logged once
        self._told: set[bytes] = set()  # revoked keys whose messages were logged as dropped
        self._gone: dict[bytes, str] = {}  # names of keys removed since (`name_of`)
        # key -> when last refused (`clock`), least recently first: for `refused_within`
        self._refused: OrderedDict[bytes, float] = OrderedDict()
        if not self._keys:
            self._warn_empty()

    def look(self) -> None:
        """Look at the folder if due: the serving loops call it as they wake, so a change
        is applied and logged (`authorised_keys_reloaded`) within about CHECK_S, not only
        when a robot next speaks."""
        with self._lock:
            self._refresh()

    def allows(self, key: str | bytes) -> bool:
        """Whether `key` (Z85) is authorised now (the folder looked at first if due)."""
        key = key.encode() if isinstance(key, str) else key
        with self._lock:
            self._refresh()
            return key in self._keys

    def name_of(self, key: str) -> str:
        """The name `key` (Z85) is known by here (`label`): its NAME.key's NAME, as of
        the folder's last reading; a key removed since keeps the name it had (a revoked
        robot's last lines name it)."""
        with self._lock:
            self._refresh()
            return self._names.get(key.encode()) or label(self._gone, key)

    def callback(self, domain: str, key: bytes) -> bool:
        """pyzmq's CURVE credentials provider (`configure_curve_callback`): at a handshake.
        A key refused is logged (`robot_refused`, `worker_refused`, with its first
        characters): its client only times out, so the server's log is where a key not
        copied into the folder shows. A handshake is one per connection (a client's try),
        not one per message, so each is logged."""
        if self.allows(key):
            return True
        with self._lock:
            self._note_refused(key)
        log.warning(
            f"{self.domain.rstrip('s')}_refused",
            key=key[:8].decode(errors="replace"),
            folder=str(self.folder),
            consequence="its CURVE handshake failed: no reply; copy its public key "
            f"(NAME.key) into {self.folder} to serve it",
        )
        return False

    def admits(self, key: str) -> bool:
        """`allows` for a message's sender (`peer_of`), which ZAP admitted at its handshake:
        a refused one has been revoked since, and is logged once (`robot_revoked`,
        `worker_revoked`, with the key's first characters) until it is authorised again."""
        if self.allows(key):
            return True
        with self._lock:
            first = key.encode() not in self._told
            self._told.add(key.encode())
            self._note_refused(key.encode())
        if first:
            log.warning(
                f"{self.domain.rstrip('s')}_revoked",
                key=key[:8],
                folder=str(self.folder),
                consequence="its messages are dropped unanswered",
            )
        return False

    def refused_within(self, window_s: float) -> list[str]:
        """The keys (their first 8 characters) refused in the last `window_s` seconds, at a
        handshake or on a message, and not authorised now; the most recent first. A pool
        broker's `no_worker` tells from it workers that run and are refused, for whom
        starting a worker would not help (offload.pool_members)."""
        with self._lock:
            self._refresh()
            since = self._clock() - window_s
            return [
                k[:8].decode(errors="replace")
                for k, at in reversed(self._refused.items())
                if at >= since and k not in self._keys
            ]

    def _note_refused(self, key: bytes) -> None:
        """Remember `key` refused now (the caller holds the lock)."""
        self._refused[key] = self._clock()
        self._refused.move_to_end(key)
        while len(self._refused) > MAX_REFUSED:
            self._refused.popitem(last=False)

    def _refresh(self) -> None:
        """Re-read the folder if due and its listing changed (the caller holds the lock)."""
        now = self._clock()
        if now < self._due:
            return
        self._due = now + CHECK_S
        try:
            listing = _listing(self.folder)
            if listing == self._listing:
                return
            names = _names(keys.authorised_keys(self.folder))
        except ConfigError as err:
            # the listing is left as it was: the folder is read again at each look until fixed
            if str(err) != self._reported:
                self._reported = str(err)
                log.error(
                    "authorised_keys_not_reloaded",
                    domain=self.domain,
                    error=str(err),
                    consequence="the keys read before stay authorised, its changes are "
                    "not applied until it is fixed",
                )
            return
        self._listing = listing
        found = frozenset(names)
        self._gone.update((k, n) for k, n in self._names.items() if k not in names)
        for k in names:
            self._gone.pop(k, None)
        if len(self._gone) > MAX_REFUSED:  # bounded as the refused: oldest removed first
            self._gone = dict(list(self._gone.items())[-MAX_REFUSED:])
        self._names = names
        if found != self._keys or self._reported:
            log.info(
                "authorised_keys_reloaded",
                domain=self.domain,
                folder=str(self.folder),
                keys=len(found),
                added=sorted(k[:8].decode() for k in found - self._keys),
                removed=sorted(k[:8].decode() for k in self._keys - found),
            )
            if not found:
                self._warn_empty()
        self._keys, self._reported = found, ""
        self._told -= found

    def _warn_empty(self) -> None:
        log.warning(
            "no_authorised_keys",
            domain=self.domain,
            folder=str(self.folder),
            consequence=f"no {self.domain.rstrip('s')} can connect",
        )


class KeyNames:
    """Key -> NAME by the NAME.key files of `folder`, for naming robots in the logs of a
    process that does not authorise them itself: a pool worker, whose broker authorised
    them and tells it their keys. Re-read as AuthorisedKeys is (at most every CHECK_S,
    when its listing changed); while the folder is missing or a file in it unreadable, the
    names read last are kept (none at first: `label` gives the keys' first characters)
    and it is read again at each look. Thread-safe."""

    def __init__(self, folder: Path, clock: Callable[[], float] = time.monotonic) -> None:
        self.folder, self._clock = folder, clock
        self._lock = threading.Lock()
        self._listing: Listing | None = None
        self._names: dict[bytes, str] = {}
        self._due = clock()

    def name_of(self, key: str) -> str:
        """The name `key` (Z85) is known by (`label`), the folder looked at first if due."""
        with self._lock:
            now = self._clock()
            if now >= self._due:
                self._due = now + CHECK_S
                self._read()
            return label(self._names, key)

    def _read(self) -> None:
        try:
            listing = _listing(self.folder)
            if listing != self._listing:
                self._names = _names(keys.authorised_keys(self.folder))
        except ConfigError:  # names are for the logs only: the last ones read are kept
            return
        self._listing = listing


def start_authenticator(
    ctx: zmq.SyncContext, allowed: dict[str, Path]
) -> tuple[ThreadAuthenticator, dict[str, AuthorisedKeys]]:
    """Start a ZAP handler allowing, per domain, the public keys in a folder, and return
    it with each domain's `AuthorisedKeys` for the serving loops to check senders by.

    A client whose key is not authorised fails the handshake and never gets a reply.
    Raises ConfigError (before any thread is started) naming a missing folder or a file
    in it that is not a certificate; a folder without keys is logged as a warning
    (`no_authorised_keys`).
    """
    sets = {domain: AuthorisedKeys(domain, folder) for domain, folder in allowed.items()}
    auth = ThreadAuthenticator(ctx)
    auth.start()
    for domain, authorised in sets.items():
        auth.configure_curve_callback(domain, authorised)
    return auth, sets
