"""OffloadClient's arguments as a lab's own program gives them (docs/offload.md section 4):
each mistake is refused at once by a ConfigError or ProtocolError naming it, not a bare
ZeroMQ "Invalid argument", an OSError, or a client that reconnects at every wait. A
client made where one should have been refused is closed: its ZeroMQ context left open
would keep the test process from exiting."""

from __future__ import annotations

from pathlib import Path

import pytest
from zmq.utils import z85

from offload import keys
from offload.client import OffloadClient
from robotd.errors import ConfigError, ProtocolError

EP = "tcp://127.0.0.1:59490"  # nothing listens: the checks come before any connection


@pytest.mark.parametrize(
    ("endpoint", "said"),
    [
        ("laptop:5555", "endpoint 'laptop:5555' is not one; expected tcp://HOST:PORT"),
        ("tcp://laptop", "endpoint 'tcp://laptop': no HOST:PORT"),
        ("tcp://127.0.0.1:99999", "port 99999 is not 1-65535"),
    ],
)
def test_an_endpoint_zeromq_cannot_connect_to_is_refused_naming_it(
    tmp_path: Path, endpoint: str, said: str
) -> None:
    """An endpoint without a port, or with one beyond 65535, is a ConfigError naming it."""
    with pytest.raises(ConfigError, match=said):
        OffloadClient([EP, endpoint], tmp_path / "spool", insecure=True).close()


def test_a_server_key_given_as_bytes_that_are_no_z85_key_is_refused(tmp_path: Path) -> None:
    """A path given as bytes is not taken for a key (ZeroMQ: "Invalid argument")."""
    keys.init_keys(tmp_path / "keys")
    with pytest.raises(ConfigError, match=r"server_public_key b'/.*' is not a Z85 public key \(40"):
        OffloadClient(
            [EP],
            tmp_path / "spool",
            server_public_key=str(tmp_path / "keys" / "worker.key").encode(),
            client_keys=tmp_path / "keys" / "robot.key_secret",
        ).close()


@pytest.mark.parametrize(
    ("timeout_s", "retries", "said"),
    [
        (0.0, 3, r"timeout_s \(0\) must be > 0"),
        (-1.0, 3, r"timeout_s \(-1\) must be > 0"),
        (5.0, -1, r"retries \(-1\) >= 0"),
    ],
)
def test_a_timeout_not_above_zero_or_negative_retries_are_refused(
    tmp_path: Path, timeout_s: float, retries: int, said: str
) -> None:
    """timeout_s must be > 0 and retries >= 0."""
    with pytest.raises(ConfigError, match=said):
        OffloadClient(
            [EP], tmp_path / "spool", insecure=True, timeout_s=timeout_s, retries=retries
        ).close()


def test_a_spool_folder_that_is_a_file_is_refused_naming_it(tmp_path: Path) -> None:
    """A file where the spool folder belongs is a ConfigError, not a FileExistsError."""
    (tmp_path / "spool").write_text("")
    with pytest.raises(ConfigError, match=f"spool folder {tmp_path / 'spool'} is a file"):
        OffloadClient([EP], tmp_path / "spool", insecure=True).close()


def test_a_bad_frame_argument_is_one_line_naming_the_field(tmp_path: Path) -> None:
    """send_frame with width 0 says so in one line, without pydantic's layout and URL."""
    with OffloadClient([EP], tmp_path / "spool", insecure=True) as c:
        c.start_sweep("s", "localise")
        with pytest.raises(ProtocolError) as err:
            c.send_frame("s", 0, 0.0, None, b"\xff\xd8\xff", width=0, height=480)
    assert "frame 0 of sweep s: width: Input should be greater than 0" == str(err.value)


def test_a_sweep_id_that_names_no_spool_folder_is_a_protocol_error(tmp_path: Path) -> None:
    """start_sweep("../x") is a ProtocolError (of the project's tree), nothing spooled."""
    with (
        OffloadClient([EP], tmp_path / "spool", insecure=True) as c,
        pytest.raises(ProtocolError, match=r"sweep id '\.\./x' must match"),
    ):
        c.start_sweep("../x", "localise")
    assert [] == list((tmp_path / "spool").iterdir())


@pytest.mark.parametrize("half", ["public", "secret"])
def test_a_hand_built_key_pair_that_is_no_z85_is_named(tmp_path: Path, half: str) -> None:
    """A KeyPair made by hand from the raw 32 bytes instead of Z85 is a ConfigError naming
    which half is wrong (ZeroMQ said only 'Invalid argument'), the secret's value unshown."""
    keys.init_keys(tmp_path / "keys", ("r1",))
    good = keys.load_keypair(tmp_path / "keys" / "r1.key_secret")
    assert good.secret is not None
    raw = z85.decode(good.public if half == "public" else good.secret)
    pair = keys.KeyPair(
        raw if half == "public" else good.public, raw if half == "secret" else good.secret
    )
    with pytest.raises(ConfigError, match=f"client's {half} key \\(32 bytes\\) is not a Z85"):
        OffloadClient(
            ["tcp://127.0.0.1:5555"],
            tmp_path / "spool",
            server_public_key=tmp_path / "keys" / "worker.key",
            client_keys=pair,
        )
