"""CURVE key pairs for the offload link, and applying them to ZeroMQ sockets.

`offload keys init DIR` lays out::

    DIR/worker.key          worker public key   (copy to every robot)
    DIR/worker.key_secret   worker secret key   (laptop only; also used by `offload pool`)
    DIR/robot.key           robot public key
    DIR/robot.key_secret    robot secret key    (copy to the robot)
    DIR/robots/             public keys of the robots the worker serves
    DIR/workers/            public keys of the workers a pool broker accepts

The files are pyzmq's ZPL certificates (`zmq.auth.create_certificates`); secret files
are mode 0600. A worker serves only robots whose public key is in ``robots/``, looked at
while it serves (offload.authorised): `revoke_robot` takes effect without a restart.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.utils import z85

from robotd.errors import ConfigError

ROBOTS_DIR = "robots"
WORKERS_DIR = "workers"
WORKER = "worker"  # the worker's pair: worker.key, worker.key_secret


@dataclass(frozen=True)
class KeyPair:
    """A CURVE key pair (Z85 bytes); `secret` is None for a public-only certificate."""

    public: bytes
    secret: bytes | None


def load_keypair(path: str | os.PathLike[str]) -> KeyPair:
    """Load ``NAME.key_secret`` (or ``NAME.key``, or ``NAME``) as a key pair.

    Raises ConfigError naming the file when it is missing or malformed.
    """
    p = Path(path)
    candidates = (
        [p]
        if p.suffix in (".key", ".key_secret")
        else [
            p.with_name(p.name + ".key_secret"),
            p.with_name(p.name + ".key"),
        ]
    )
    for c in candidates:
        if c.is_file():
            try:
                public, secret = zmq.auth.load_certificate(c)
            except OSError as err:  # a valid file this user may not read (a missed chown)
                raise ConfigError(
                    f"cannot read {c}: {err.strerror} (run as its owner, or chown it to the "
                    "service's user)"
                ) from err
            except ValueError as err:
                raise ConfigError(f"{c}: not a CURVE certificate ({err})") from err
            for what, key in (("public", public), ("secret", secret)):
                if key is not None and not is_z85_key(key):
                    raise ConfigError(
                        f"{c}: not a CURVE certificate (its {what} key is not 40 Z85 characters)"
                    )
            return KeyPair(public, secret)
    raise ConfigError(f"no CURVE key at {p} (looked for {', '.join(map(str, candidates))})")


def is_z85_key(key: bytes) -> bool:
    """Whether `key` is a 32-byte CURVE key in Z85 (40 characters)."""
    try:
        return len(key) == 40 and len(z85.decode(key)) == 32
    except (ValueError, KeyError):  # z85.decode raises KeyError on a character outside Z85
        return False


def load_public(path: str | os.PathLike[str]) -> bytes:
    """The public key in a certificate file (public or secret)."""
    return load_keypair(path).public


def key_files(folder: Path) -> list[os.DirEntry[str]]:
    """The ``*.key`` entries of an authorised-key folder (``robots/``, ``workers/``), by
    name: what a worker serves, and what `offload keys` shows and revokes. Raises
    ConfigError naming the folder where it is missing, not a folder or cannot be read
    (os.scandir says so; Path.glob would list nothing, as of an empty folder)."""
    try:
        with os.scandir(folder) as entries:
            found = [e for e in entries if e.name.endswith(".key")]
    except FileNotFoundError as err:
        raise ConfigError(f"no authorised-key folder {folder}") from err
    except NotADirectoryError as err:
        raise ConfigError(f"cannot read {folder}: it is a file, not a folder") from err
    except OSError as err:
        raise ConfigError(f"cannot read {folder}: {err.strerror}") from err
    return sorted(found, key=lambda e: e.name)


def authorised_keys(folder: Path) -> dict[Path, bytes]:
    """The public key of each certificate (``*.key``) in an authorised-key folder
    (``robots/``, ``workers/``), by file. Raises ConfigError naming the folder when it is
    missing or cannot be read (`key_files`), and every file that is not a certificate:
    ZeroMQ's authenticator, given such a folder, authorises none of its keys."""
    found, bad = {}, []
    for f in (Path(e.path) for e in key_files(folder)):
        try:
            found[f] = load_public(f)
        except ConfigError as err:
            bad.append(str(err))
    if bad:
        raise ConfigError(
            "; ".join(bad) + f": no key in {folder} would be authorised; replace or remove "
            f"{'it' if len(bad) == 1 else 'them'}"
        )
    return found


def _make_pair(key_dir: Path, name: str) -> tuple[Path, Path]:
    public, secret = zmq.auth.create_certificates(key_dir, name)
    os.chmod(secret, 0o600)
    return Path(public), Path(secret)


def check_robot_name(name: str) -> None:
    """Raise ConfigError unless `name` can name a robot's key files."""
    if not name.replace("-", "").replace("_", "").isalnum():
        raise ConfigError(f"robot name {name!r}: use letters, digits, - and _")
    if name == WORKER:
        raise ConfigError(f"robot name {name!r}: taken by the worker's key pair")


def init_keys(key_dir: str | os.PathLike[str], robots: tuple[str, ...] = ("robot",)) -> list[Path]:
    """Create the worker pair, one pair per robot name, and the authorised-key folders.

    Every name and file is checked before anything is written: a bad or repeated robot
    name, or a key file already there (a re-run would silently lock robots out), is
    refused (ConfigError) with the folder left as it was. Returns the files written.
    """
    d = Path(key_dir)
    for name in robots:
        check_robot_name(name)
    twice = sorted({n for n in robots if robots.count(n) > 1})
    if twice:
        raise ConfigError(f"robot name {twice[0]!r} given twice")
    if d.exists() and not d.is_dir():
        raise ConfigError(f"{d}: not a folder")
    for name in (WORKER, *robots):
        for f in (d / f"{name}.key_secret", d / f"{name}.key"):
            if f.exists():
                raise ConfigError(f"{f} exists; remove it to make new keys")
    d.mkdir(parents=True, exist_ok=True)
    (d / ROBOTS_DIR).mkdir(exist_ok=True)
    (d / WORKERS_DIR).mkdir(exist_ok=True)
    written = list(_make_pair(d, WORKER))
    shutil.copy(d / "worker.key", d / WORKERS_DIR / "worker.key")
    written.append(d / WORKERS_DIR / "worker.key")
    for name in robots:
        written += _authorise_new(d, name)
    return written


def add_robot(key_dir: str | os.PathLike[str], name: str) -> list[Path]:
    """Make a key pair for robot `name` and authorise its public key, in a folder made by
    `init_keys` (ConfigError otherwise, and for a bad name or a pair already there)."""
    d = Path(key_dir)
    check_robot_name(name)
    if not (d / "worker.key_secret").is_file():
        raise ConfigError(
            f"{d}: no worker key pair (worker.key_secret) here: make the folder with "
            f"`offload keys init {d}` first"
        )
    for f in (d / f"{name}.key_secret", d / f"{name}.key"):
        if f.exists():
            raise ConfigError(f"{f} exists: {_has_pair(d, name)}")
    return _authorise_new(d, name)


def _has_pair(d: Path, name: str) -> str:
    """What to do where robot `name` has a pair already: a revoked robot is authorised
    again by copying its public key back, which `keys add` cannot do."""
    public = d / f"{name}.key"
    if (d / ROBOTS_DIR / public.name).exists():
        return f"robot {name} has its keys and is authorised (`offload keys show {d}`)"
    return (
        f"robot {name} has its keys, not authorised (revoked?): copy {public} into "
        f"{d / ROBOTS_DIR} to authorise it again, or delete {public} and {name}.key_secret "
        "for a new pair"
    )


def _authorise_new(d: Path, name: str) -> list[Path]:
    (d / ROBOTS_DIR).mkdir(exist_ok=True)
    public, secret = _make_pair(d, name)
    shutil.copy(public, d / ROBOTS_DIR / public.name)
    return [public, secret, d / ROBOTS_DIR / public.name]


def revoke_robot(key_dir: str | os.PathLike[str], name: str) -> list[Path]:
    """Take robot `name`'s authorisation away: remove ``robots/NAME.key`` and every other
    file in ``robots/`` holding its public key (the pair's ``NAME.key``, a copy under
    another name), so no copy keeps it served. Running workers and brokers refuse it
    within `offload.authorised.CHECK_S`. The pair itself is kept (`describe_keys` says
    "not authorised"; copying ``NAME.key`` into ``robots/`` authorises it again).
    Returns the files removed. Raises ConfigError for a bad name or `worker`, a missing
    folder, and naming ``robots/NAME.key`` when NAME is not authorised (nothing removed).
    """
    d = Path(key_dir)
    check_robot_name(name)
    if not d.is_dir():
        raise ConfigError(f"{d}: no such key folder")
    listed = [Path(e.path) for e in key_files(d / ROBOTS_DIR)]
    own = d / ROBOTS_DIR / f"{name}.key"
    # own may be junk, which authorises nothing: it is removed by its name alone
    held = {k for f in (own, d / f"{name}.key") if (k := _public_or_none(f)) is not None}
    gone = [own] if own.is_file() else []
    gone += [f for f in listed if f != own and _public_or_none(f) in held]
    if not gone:
        raise ConfigError(
            f"{own}: no such file: robot {name!r} is not authorised (nothing removed)"
        )
    for f in gone:
        f.unlink()
    return gone


def _public_or_none(path: Path) -> bytes | None:
    try:
        return load_public(path)
    except ConfigError:
        return None


def describe_keys(
    key_dir: str | os.PathLike[str],
) -> tuple[list[tuple[str, bytes, str]], list[str]]:
    """(name, public key, note) for each key pair in `key_dir` and each authorised robot
    key without one, the note saying whether a worker serves it ("authorised", or why
    not); and the key files, or a ``robots/`` folder, that cannot be read, each named
    with why. A folder without ``robots/`` (a robot's copy) authorises no robot. Raises
    ConfigError naming the folder when it is missing or holds no keys."""
    d = Path(key_dir)
    if not d.is_dir():
        raise ConfigError(f"{d}: no such key folder (make one with `offload keys init {d}`)")
    rows, bad = [], []
    authorised: dict[Path, bytes] = {}
    robots = d / ROBOTS_DIR
    if robots.exists() or robots.is_symlink():
        try:
            authorised = authorised_keys(robots)
        except ConfigError as err:  # a worker refuses to start on it: it serves none
            bad.append(str(err))
    by_name = {f.name: k for f, k in authorised.items()}
    for path in sorted(d.glob("*.key")):
        try:
            public = load_public(path)
        except ConfigError as err:
            bad.append(str(err))
            continue
        held = by_name.pop(path.name, None)
        if path.stem == WORKER:
            note = ""
        elif held == public:
            note = "authorised"
        elif held is not None:
            note = f"not authorised: {d / ROBOTS_DIR / path.name} holds another key"
        else:
            note = "not authorised"
        rows.append((path.stem, public, note))
    rows += [(Path(n).stem, k, "authorised (public key only)") for n, k in by_name.items()]
    if not rows and not bad:
        raise ConfigError(f"{d}: no keys (make them with `offload keys init {d}`)")
    return rows, bad


def make_server(sock: zmq.SyncSocket, server: KeyPair, domain: str) -> None:
    """Make `sock` a CURVE server; ZAP `domain` picks which authorised keys apply."""
    if server.secret is None:
        raise ConfigError("a CURVE server needs the secret key (NAME.key_secret)")
    sock.curve_secretkey = server.secret
    sock.curve_publickey = server.public
    sock.curve_server = True
    sock.zap_domain = domain.encode()


def make_client(sock: zmq.SyncSocket, client: KeyPair, server_public: bytes) -> None:
    """Make `sock` a CURVE client that only completes a handshake with `server_public`."""
    if client.secret is None:
        raise ConfigError("a CURVE client needs its secret key (NAME.key_secret)")
    for half, key in (("public", client.public), ("secret", client.secret)):
        if not is_z85_key(key):  # else ZeroMQ says only "Invalid argument"
            raise ConfigError(
                # its value is not shown: a secret key stays out of logs
                f"the client's {half} key ({len(key)} bytes) is not a Z85 CURVE key (40 "
                "characters): load the pair with keys.load_keypair(NAME.key_secret)"
            )
    sock.curve_secretkey = client.secret
    sock.curve_publickey = client.public
    sock.curve_serverkey = server_public
