"""`offload keys revoke` and the authorised-key set a serving process keeps current
(offload.authorised), looked at with an injected clock: no sockets, no waiting."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from offload import keys
from offload.authorised import CHECK_S, AuthorisedKeys
from offload.cli import main
from robotd.errors import ConfigError


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the worker and robots r1, r2."""
    keys.init_keys(tmp_path / "keys", ("r1", "r2"))
    return tmp_path / "keys"


def _files(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())


def test_revoke_removes_the_authorisation_and_keeps_the_pair(
    key_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`keys revoke DIR r1` removes robots/r1.key only, says so, and `keys show` then
    says r1 is not authorised."""
    before = _files(key_dir)
    assert 0 == main(["keys", "revoke", str(key_dir), "r1"])
    out = capsys.readouterr()
    assert [f for f in before if f != "robots/r1.key"] == _files(key_dir)
    assert f"removed {key_dir / 'robots' / 'r1.key'}\n" == out.out
    assert f"copy {key_dir / 'r1.key'} into {key_dir / 'robots'}" in out.err
    main(["keys", "show", str(key_dir)])
    shown = [line.split(maxsplit=2) for line in capsys.readouterr().out.splitlines()]
    assert {"r1": "not authorised", "r2": "authorised"} == {
        row[0]: row[2] for row in shown if row[0] != "worker"
    }


def test_revoke_removes_a_copy_of_the_key_under_another_name(key_dir: Path) -> None:
    """A copy of r1's key in robots/ under another name would keep it served: it goes too."""
    shutil.copy(key_dir / "r1.key", key_dir / "robots" / "old-r1.key")
    removed = keys.revoke_robot(key_dir, "r1")
    assert [key_dir / "robots" / n for n in ("r1.key", "old-r1.key")] == removed
    assert ["r2.key"] == sorted(p.name for p in (key_dir / "robots").iterdir())


def test_revoke_of_a_robot_not_authorised_names_the_file(
    key_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A second revoke is an error naming the file (exit 2), with nothing removed."""
    keys.revoke_robot(key_dir, "r1")
    before = _files(key_dir)
    assert 2 == main(["keys", "revoke", str(key_dir), "r1"])
    assert (
        f"offload: error: {key_dir / 'robots' / 'r1.key'}: no such file: robot 'r1' is not "
        "authorised (nothing removed)\n"
    ) == capsys.readouterr().err
    assert before == _files(key_dir)


@pytest.mark.parametrize(
    ("name", "said"),
    [("worker", "taken by the worker's key pair"), ("../r1", "use letters, digits")],
)
def test_revoke_refuses_the_worker_and_a_path(key_dir: Path, name: str, said: str) -> None:
    """`worker` is no robot, and a name is no path: refused, nothing removed."""
    before = _files(key_dir)
    with pytest.raises(ConfigError, match=said):
        keys.revoke_robot(key_dir, name)
    assert before == _files(key_dir)


class Clock:
    """A monotonic clock the test moves."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _key(key_dir: Path, name: str) -> bytes:
    return keys.load_public(key_dir / f"{name}.key")


def test_a_removed_key_is_refused_from_the_next_look(key_dir: Path) -> None:
    """Removed, a key is allowed until the folder is next looked at (CHECK_S on), then not;
    copied back it is allowed again."""
    clock = Clock()
    allowed = AuthorisedKeys("robots", key_dir / "robots", clock)
    keys.revoke_robot(key_dir, "r1")
    still = allowed.allows(_key(key_dir, "r1"))
    clock.now += CHECK_S
    after = allowed.allows(_key(key_dir, "r1")), allowed.allows(_key(key_dir, "r2"))
    shutil.copy(key_dir / "r1.key", key_dir / "robots")
    clock.now += CHECK_S
    assert (True, (False, True), True) == (still, after, allowed.allows(_key(key_dir, "r1")))


def test_a_junk_file_keeps_the_last_good_set(key_dir: Path) -> None:
    """A file that is no certificate appearing while serving: the keys read before stay,
    the folder's other changes wait until it is fixed, then apply."""
    clock = Clock()
    allowed = AuthorisedKeys("robots", key_dir / "robots", clock)
    (key_dir / "robots" / "junk.key").write_text("junk\n")
    keys.revoke_robot(key_dir, "r1")
    seen = []
    for _ in range(3):
        clock.now += CHECK_S
        seen.append(allowed.allows(_key(key_dir, "r1")))
    (key_dir / "robots" / "junk.key").unlink()
    clock.now += CHECK_S
    assert [True, True, True, False] == [*seen, allowed.allows(_key(key_dir, "r1"))]


def test_a_folder_gone_keeps_the_last_good_set(key_dir: Path) -> None:
    """robots/ removed (or unreadable) while serving is no revocation of every robot."""
    clock = Clock()
    allowed = AuthorisedKeys("robots", key_dir / "robots", clock)
    shutil.rmtree(key_dir / "robots")
    clock.now += CHECK_S
    assert allowed.allows(_key(key_dir, "r1"))


def test_a_missing_folder_is_refused_at_start(tmp_path: Path) -> None:
    """At start a missing folder is an error naming it, as before."""
    with pytest.raises(ConfigError, match=f"no authorised-key folder {tmp_path / 'robots'}"):
        AuthorisedKeys("robots", tmp_path / "robots")


def test_refused_keys_are_told_within_their_window_until_authorised(key_dir: Path) -> None:
    """A key refused at a handshake (`callback`) or on a message (`admits`, revoked) is
    told by `refused_within` while in the window, not after it, nor once authorised again:
    what a pool broker's `no_worker` says of workers that run and are refused."""
    clock = Clock()
    allowed = AuthorisedKeys("robots", key_dir / "robots", clock)
    r1, r2 = _key(key_dir, "r1"), _key(key_dir, "r2")
    keys.revoke_robot(key_dir, "r1")
    keys.revoke_robot(key_dir, "r2")
    clock.now += CHECK_S
    allowed.callback("robots", r1)
    clock.now += 10
    allowed.admits(r2.decode())
    both = allowed.refused_within(30)
    window = allowed.refused_within(5)
    shutil.copy(key_dir / "r1.key", key_dir / "robots")
    clock.now += CHECK_S
    back = allowed.refused_within(30)
    assert ([r2[:8].decode(), r1[:8].decode()], [r2[:8].decode()], [r2[:8].decode()]) == (
        both,
        window,
        back,
    )
