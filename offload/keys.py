"""CURVE key pairs for the offload link, and applying them to ZeroMQ sockets.

`offload keys init DIR` lays out::

    DIR/worker.key          worker public key   (copy to every robot)
    DIR/worker.key_secret   worker secret key   (laptop only; also used by `offload pool`)
    DIR/robot.key           robot public key
    DIR/robot.key_secret    robot secret key    (copy to the robot)
    DIR/robots/             public keys of the robots the worker serves
    DIR/workers/            public keys of the workers a pool broker accepts

The files are pyzmq's ZPL certificates (`zmq.auth.create_certificates`); secret files
are mode 0600. A worker serves only robots whose public key is in ``robots/``.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from robotd.errors import ConfigError

ROBOTS_DIR = "robots"
WORKERS_DIR = "workers"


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
            except (ValueError, OSError) as err:
                raise ConfigError(f"{c}: not a CURVE certificate ({err})") from err
            return KeyPair(public, secret)
    raise ConfigError(f"no CURVE key at {p} (looked for {', '.join(map(str, candidates))})")


def load_public(path: str | os.PathLike[str]) -> bytes:
    """The public key in a certificate file (public or secret)."""
    return load_keypair(path).public


def _make_pair(key_dir: Path, name: str) -> tuple[Path, Path]:
    public, secret = zmq.auth.create_certificates(key_dir, name)
    os.chmod(secret, 0o600)
    return Path(public), Path(secret)


def init_keys(key_dir: str | os.PathLike[str], robots: tuple[str, ...] = ("robot",)) -> list[Path]:
    """Create the worker pair, one pair per robot name, and the authorised-key folders.

    Refuses (ConfigError) to overwrite an existing worker key, so a re-run never
    silently locks robots out. Returns the files written.
    """
    d = Path(key_dir)
    if (d / "worker.key_secret").exists():
        raise ConfigError(f"{d / 'worker.key_secret'} exists; remove it to make new keys")
    d.mkdir(parents=True, exist_ok=True)
    (d / ROBOTS_DIR).mkdir(exist_ok=True)
    (d / WORKERS_DIR).mkdir(exist_ok=True)
    written = list(_make_pair(d, "worker"))
    shutil.copy(d / "worker.key", d / WORKERS_DIR / "worker.key")
    written.append(d / WORKERS_DIR / "worker.key")
    for name in robots:
        written += add_robot(d, name)
    return written


def add_robot(key_dir: str | os.PathLike[str], name: str) -> list[Path]:
    """Make a key pair for robot `name` and authorise its public key."""
    d = Path(key_dir)
    if not name.replace("-", "").replace("_", "").isalnum():
        raise ConfigError(f"robot name {name!r}: use letters, digits, - and _")
    if (d / f"{name}.key_secret").exists():
        raise ConfigError(f"{d / (name + '.key_secret')} exists")
    (d / ROBOTS_DIR).mkdir(parents=True, exist_ok=True)
    public, secret = _make_pair(d, name)
    shutil.copy(public, d / ROBOTS_DIR / public.name)
    return [public, secret, d / ROBOTS_DIR / public.name]


def make_server(sock: zmq.Socket, server: KeyPair, domain: str) -> None:
    """Make `sock` a CURVE server; ZAP `domain` picks which authorised keys apply."""
    if server.secret is None:
        raise ConfigError("a CURVE server needs the secret key (NAME.key_secret)")
    sock.curve_secretkey = server.secret
    sock.curve_publickey = server.public
    sock.curve_server = True
    sock.zap_domain = domain.encode()


def make_client(sock: zmq.Socket, client: KeyPair, server_public: bytes) -> None:
    """Make `sock` a CURVE client that only completes a handshake with `server_public`."""
    if client.secret is None:
        raise ConfigError("a CURVE client needs its secret key (NAME.key_secret)")
    sock.curve_secretkey = client.secret
    sock.curve_publickey = client.public
    sock.curve_serverkey = server_public


def start_authenticator(ctx: zmq.Context, allowed: dict[str, Path]) -> ThreadAuthenticator:
    """Start a ZAP handler allowing, per domain, the public keys in a folder.

    Keys are read once here; restart the process after adding a robot. A client whose
    key is not listed fails the handshake and never gets a reply.
    """
    for domain, folder in allowed.items():
        if not folder.is_dir():
            raise ConfigError(f"no authorised-key folder {folder} for {domain}")
    auth = ThreadAuthenticator(ctx)
    auth.start()
    for domain, folder in allowed.items():
        auth.configure_curve(domain=domain, location=str(folder))
    return auth
