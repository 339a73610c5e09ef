"""Settings: TOML file, ROBOTD_ environment, errors naming the key, --print-config."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from robotd.errors import ConfigError
from robotd.settings import load_settings


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for k in list(os.environ):
        if k.upper().startswith("ROBOTD_"):
            monkeypatch.delenv(k)


def _toml(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robotd.toml"
    p.write_text(text)
    return p


def _robotd(cfg: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd.main", "--config", str(cfg), *args],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )


def test_defaults_are_the_thesis_sweep(tmp_path: Path) -> None:
    """With an empty file the sweep is 36 frames of 10 degrees, a localise sweep taking
    them every 30 degrees round first (robotd.order)."""
    s = load_settings(_toml(tmp_path, ""))
    assert (36, 10.0, 30.0) == (s.sweep.frames, s.sweep.step_deg, s.sweep.coarse_deg)


def test_toml_values_are_read(tmp_path: Path) -> None:
    """A value in the TOML file is used."""
    s = load_settings(_toml(tmp_path, '[base]\nurl = "sim://?world=demo"\n'))
    assert "sim://?world=demo" == s.base.url


def test_environment_overrides_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """ROBOTD_SWEEP__STEP_DEG beats the file."""
    monkeypatch.setenv("ROBOTD_SWEEP__STEP_DEG", "5")
    s = load_settings(_toml(tmp_path, "[sweep]\nstep_deg = 20\n"))
    assert 5.0 == s.sweep.step_deg


def test_typo_in_file_names_the_key(tmp_path: Path) -> None:
    """A misspelt key in the file is a ConfigError naming it."""
    with pytest.raises(ConfigError, match=r"sweep\.step_dg: unknown key"):
        load_settings(_toml(tmp_path, "[sweep]\nstep_dg = 5\n"))


def test_an_unknown_key_may_be_a_newer_robotds_and_names_the_closest_known_one(
    tmp_path: Path,
) -> None:
    """A key this robotd does not know is said to be a typo or a newer robotd's setting
    (a rollback meets those), with the closest known key of its section."""
    with pytest.raises(ConfigError) as err:
        load_settings(_toml(tmp_path, "[base]\nlink_wait_secs = 5\n"))
    assert (
        f"invalid settings ({tmp_path / 'robotd.toml'}): base.link_wait_secs: unknown key (a"
        " typo, or a setting of a newer robotd?); closest known key: base.link_wait_s"
    ) == str(err.value)


def test_an_unknown_key_like_no_known_one_names_none(tmp_path: Path) -> None:
    """A key close to no known one (a newer robotd's new setting) is not given a guess."""
    with pytest.raises(ConfigError) as err:
        load_settings(_toml(tmp_path, "[sweep]\nspiral = true\n"))
    said = str(err.value)
    assert (True, False) == (
        said.endswith("sweep.spiral: unknown key (a typo, or a setting of a newer robotd?)"),
        "closest" in said,
    )


def test_an_unknown_section_names_the_closest_section(tmp_path: Path) -> None:
    """[bse] names base."""
    with pytest.raises(ConfigError, match=r"bse: unknown key .*; closest known key: base$"):
        load_settings(_toml(tmp_path, '[bse]\nurl = "sim://"\n'))


def test_an_unknown_variable_names_the_closest_known_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ROBOTD_STATEDIR names ROBOTD_STATE_DIR (as a variable: where it is corrected)."""
    monkeypatch.setenv("ROBOTD_STATEDIR", "/tmp/x")
    with pytest.raises(ConfigError) as err:
        load_settings(_toml(tmp_path, ""))
    assert (
        "invalid settings (environment): ROBOTD_STATEDIR: unknown key (a typo, or a setting"
        " of a newer robotd?); closest known key: ROBOTD_STATE_DIR"
    ) == str(err.value)


def test_a_newer_robotds_settings_file_stops_robotd_with_exit_2_naming_the_key(
    tmp_path: Path,
) -> None:
    """robotd started on a file with a key it does not know exits 2 (not restarted by
    systemd), saying the key may be a newer robotd's."""
    r = _print_config(_toml(tmp_path, "[sweep]\nspiral_deg = 5\n"))
    assert (2, True) == (
        r.returncode,
        "sweep.spiral_deg: unknown key (a typo, or a setting of a newer robotd?)" in r.stderr,
    )


def test_bad_value_names_the_key(tmp_path: Path) -> None:
    """An out-of-range value is a ConfigError naming the key."""
    with pytest.raises(ConfigError, match=r"camera\.jpeg_quality"):
        load_settings(_toml(tmp_path, "[camera]\njpeg_quality = 500\n"))


def test_a_turn_tolerance_finer_than_the_firmware_is_refused_at_start(tmp_path: Path) -> None:
    """base.tolerance_deg below hal.base's 0.5 deg floor (whole-degree headings) is named
    when the settings are read, not by every turn failing later."""
    from hal.base import MIN_TOLERANCE_DEG

    with pytest.raises(ConfigError, match=r"base\.tolerance_deg"):
        load_settings(_toml(tmp_path, "[base]\ntolerance_deg = 0.2\n"))
    ok = load_settings(_toml(tmp_path, f"[base]\ntolerance_deg = {MIN_TOLERANCE_DEG}\n"))
    assert MIN_TOLERANCE_DEG == ok.base.tolerance_deg


def test_stop_on_is_place_or_area(tmp_path: Path) -> None:
    """`sweep.stop_on` is read, and anything but place or area is refused by name."""
    assert "area" == load_settings(_toml(tmp_path, '[sweep]\nstop_on = "area"\n')).sweep.stop_on
    with pytest.raises(ConfigError, match=r"sweep\.stop_on"):
        load_settings(_toml(tmp_path, '[sweep]\nstop_on = "room"\n'))


def test_typo_in_environment_names_the_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An unknown top-level ROBOTD_ variable is a ConfigError naming it."""
    monkeypatch.setenv("ROBOTD_STATE_DIRR", "/tmp/x")
    with pytest.raises(ConfigError, match="ROBOTD_STATE_DIRR"):
        load_settings(_toml(tmp_path, ""))


def test_nested_typo_in_environment_names_the_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An unknown nested ROBOTD_ variable is a ConfigError naming the key."""
    monkeypatch.setenv("ROBOTD_SWEEP__FRAMS", "3")
    with pytest.raises(ConfigError, match=r"sweep\.frams"):
        load_settings(_toml(tmp_path, ""))


def test_nested_typo_in_environment_names_the_variable_not_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ROBOTD_SWEEP__FRAMS is named as the environment's, not blamed on the TOML file,
    where the user would look for sweep.frams in vain."""
    monkeypatch.setenv("ROBOTD_SWEEP__FRAMS", "3")
    with pytest.raises(ConfigError) as err:
        load_settings(_toml(tmp_path, ""))
    want = (
        "invalid settings (environment): ROBOTD_SWEEP__FRAMS: sweep.frams: unknown key (a"
        " typo, or a setting of a newer robotd?); closest known key: ROBOTD_SWEEP__FRAMES"
    )
    assert want == str(err.value)


def test_a_key_set_twice_is_named_with_its_file_and_line(tmp_path: Path) -> None:
    """A duplicate key names the file, the key and its line, where tomllib says only
    "Cannot overwrite a value (at line 4, column 10)"."""
    cfg = _toml(tmp_path, '[base]\nurl = "sim://"\nconnect_timeout_s = 5\nurl = "sim://?x=1"\n')
    with pytest.raises(ConfigError) as err:
        load_settings(cfg)
    assert f'cannot read settings ({cfg}): Key "url" already exists. at line 4 col 0' == str(
        err.value
    )


@pytest.mark.parametrize(
    ("text", "key"),
    [
        (
            '[worker]\nendpoints = ["tcp://a:5555"]\nendpoints = [\n  "tcp://b:5555",\n]\n',
            "endpoints",
        ),
        ('log = 1\nlog.level = "info"\n', "log"),
        ('base = 1\n[base]\nurl = "sim://"\n', "base"),
    ],
)
def test_a_key_set_twice_in_other_shapes_is_named(tmp_path: Path, text: str, key: str) -> None:
    """Over several lines, a dotted key below a value, a table over a value: each named."""
    with pytest.raises(ConfigError, match=f'Key "{key}" already exists'):
        load_settings(_toml(tmp_path, text))


def test_other_toml_syntax_errors_keep_tomllib_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A TOML syntax error other than a duplicate is tomllib's message with its line, the
    file alone named: the environment (set here too) has no part in it."""
    monkeypatch.setenv("ROBOTD_SWEEP__FRAMES", "12")
    cfg = _toml(tmp_path, "[sweep]\nframes = \n")
    with pytest.raises(ConfigError) as err:
        load_settings(cfg)
    assert f"cannot read settings ({cfg}): Invalid value (at line 2, column 10)" == str(err.value)


def test_missing_explicit_config_is_an_error(tmp_path: Path) -> None:
    """--config naming a missing file is a ConfigError."""
    with pytest.raises(ConfigError, match="does not exist"):
        load_settings(tmp_path / "nope.toml")


def test_a_sweep_that_would_turn_past_its_start_is_an_error(tmp_path: Path) -> None:
    """36 frames at step_deg 20 turn 720 deg: refused at start (and by --print-config),
    naming both and the most frames that fit, not found by the worker once a learn is
    round (a heading stored twice). 18 at 20 is one turn."""
    with pytest.raises(ConfigError, match=re.escape("turns 720 deg: a sweep turns at most")):
        load_settings(_toml(tmp_path, "[sweep]\nstep_deg = 20\ncoarse_deg = 60\n"))
    s = load_settings(_toml(tmp_path, "[sweep]\nstep_deg = 20\ncoarse_deg = 60\nframes = 18\n"))
    assert 360 == s.sweep.frames * s.sweep.step_deg


def test_min_frames_above_frames_is_an_error(tmp_path: Path) -> None:
    """min_frames larger than frames is rejected."""
    with pytest.raises(ConfigError, match="min_frames"):
        load_settings(_toml(tmp_path, "[sweep]\nframes = 4\nmin_frames = 5\n"))


def test_a_coarse_step_must_be_a_multiple_of_the_step(tmp_path: Path) -> None:
    """sweep.coarse_deg 30 over 10 deg steps is a sweep order; 25 is refused at load."""
    assert 30.0 == load_settings(_toml(tmp_path, "[sweep]\ncoarse_deg = 30\n")).sweep.coarse_deg
    with pytest.raises(ConfigError, match=r"sweep.*coarse_deg 25 is not a multiple"):
        load_settings(_toml(tmp_path, "[sweep]\ncoarse_deg = 25\n"))


def _print_config(cfg: Path) -> subprocess.CompletedProcess[str]:
    """`robotd --config CFG --print-config`, run as a lab runs it."""
    return subprocess.run(
        [sys.executable, "-m", "robotd.main", "--config", str(cfg), "--print-config"],
        capture_output=True,
        text=True,
        timeout=30,
    )


def test_print_config_round_trips(tmp_path: Path) -> None:
    """`robotd --print-config` prints TOML that loads back to the same settings."""
    cfg = _toml(tmp_path, "[sweep]\nframes = 12\n[worker]\ninsecure = true\n")
    r = _print_config(cfg)
    assert 0 == r.returncode, r.stderr
    out = r.stdout
    again = load_settings(_toml(tmp_path, out))
    assert load_settings(cfg).model_dump() == again.model_dump()


def test_robotd_exits_2_naming_the_key(tmp_path: Path) -> None:
    """robotd with a typo in its config exits 2 and names the key on stderr."""
    cfg = _toml(tmp_path, "[sweep]\nstep_dg = 5\n")
    r = _print_config(cfg)
    assert (2, True) == (r.returncode, "sweep.step_dg" in r.stderr)


def test_print_config_refuses_a_sim_place_the_world_does_not_hold(tmp_path: Path) -> None:
    """A sim base put down in a place its world lacks is refused by --print-config (and
    so at start), exit 2, naming the key and the places there are."""
    cfg = _toml(tmp_path, '[base]\nurl = "sim://?world=demo&place=nowhere"\n')
    r = _print_config(cfg)
    assert 2 == r.returncode
    assert "base.url: option world or place" in r.stderr and "known: bedroom" in r.stderr


def test_example_config_is_valid() -> None:
    """systemd/robotd.toml.example loads without error."""
    example = Path(__file__).parents[2] / "systemd" / "robotd.toml.example"
    s = load_settings(example)
    assert tomllib.loads(example.read_text())["base"]["url"] == s.base.url


def test_a_heartbeat_timeout_not_above_its_interval_is_refused_naming_both(
    tmp_path: Path,
) -> None:
    """worker.heartbeat_timeout_s at or below worker.heartbeat_ivl_s is refused at load,
    the error naming both keys and their values."""
    cfg = _toml(tmp_path, "[worker]\nheartbeat_ivl_s = 2\nheartbeat_timeout_s = 1\n")
    with pytest.raises(
        ConfigError, match=r"worker: heartbeat_timeout_s \(1\) must exceed heartbeat_ivl_s \(2\)"
    ):
        load_settings(cfg)


def test_a_heartbeat_interval_of_zero_is_refused_naming_it(tmp_path: Path) -> None:
    """worker.heartbeat_ivl_s = 0 (ZeroMQ's "no heartbeats") is refused naming the key."""
    with pytest.raises(ConfigError, match=r"worker\.heartbeat_ivl_s = 0: Input should be greater"):
        load_settings(_toml(tmp_path, "[worker]\nheartbeat_ivl_s = 0\n"))


def test_the_heartbeat_settings_reach_the_client(tmp_path: Path) -> None:
    """worker.heartbeat_ivl_s and heartbeat_timeout_s are what robotd's client is built with."""
    from robotd.main import make_link

    cfg = "[worker]\ninsecure = true\nheartbeat_ivl_s = 0.5\nheartbeat_timeout_s = 3\n"
    s = load_settings(_toml(tmp_path, cfg), state_dir=tmp_path)
    with make_link(s) as link:
        got = (link.heartbeat_ivl_s, link.heartbeat_timeout_s)
    assert (0.5, 3.0) == got


@pytest.mark.parametrize(
    ("endpoint", "message"),
    [
        ("127.0.0.1:5601", "worker.endpoints[0]: endpoint '127.0.0.1:5601' is not one"),
        ("tcp://127.0.0.1", "worker.endpoints[0]: endpoint 'tcp://127.0.0.1': no HOST:PORT"),
        ("tcp://h:0", "worker.endpoints[0]: endpoint 'tcp://h:0': port 0 is not 1-65535"),
        ("tcp://h:70000", "worker.endpoints[0]: endpoint 'tcp://h:70000': port 70000 is not"),
    ],
)
def test_a_bad_worker_endpoint_is_refused_naming_it(
    tmp_path: Path, endpoint: str, message: str
) -> None:
    """An endpoint that is not tcp://HOST:PORT (1-65535) or ipc://PATH is refused at load."""
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_settings(_toml(tmp_path, f'[worker]\nendpoints = ["{endpoint}"]\n'))


def test_good_worker_endpoints_are_kept(tmp_path: Path) -> None:
    """tcp with a host name, an IPv6 address, and ipc endpoints are taken as given."""
    eps = ["tcp://laptop.local:5555", "tcp://[::1]:5555", "ipc:///run/offload.sock"]
    text = "[worker]\nendpoints = [" + ", ".join(f'"{e}"' for e in eps) + "]\n"
    assert eps == load_settings(_toml(tmp_path, text)).worker.endpoints


def test_endpoints_in_the_environment_must_be_a_json_list(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ROBOTD_WORKER__ENDPOINTS=tcp://a:5555 (no JSON list) is refused naming the key."""
    monkeypatch.setenv("ROBOTD_WORKER__ENDPOINTS", "tcp://a:5555")
    with pytest.raises(ConfigError, match=re.escape("worker.endpoints needs a JSON list, e.g.")):
        load_settings(_toml(tmp_path, ""))
    monkeypatch.setenv("ROBOTD_WORKER__ENDPOINTS", '["tcp://a:5555"]')
    assert ["tcp://a:5555"] == load_settings(_toml(tmp_path, "")).worker.endpoints


@pytest.mark.parametrize(
    ("section", "url", "message"),
    [
        ("base", "serial://", "base.url: unknown base URL scheme 'serial'"),
        ("base", "sim://?speeed=6", "base.url: unknown option(s) ['speeed']"),
        ("camera", "usb://0", "camera.url: unknown camera URL scheme 'usb'"),
        ("camera", "v4l2:///dev/video0?width=abc", "camera.url: option width"),
    ],
)
def test_print_config_refuses_a_bad_device_url_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], section: str, url: str, message: str
) -> None:
    """A base or camera URL its backend would refuse exits 2 naming the key, opening no
    device, with --print-config as at start-up."""
    from robotd.main import main

    cfg = _toml(tmp_path, f'[{section}]\nurl = "{url}"\n')
    rc = main(["--config", str(cfg), "--print-config"])
    assert (2, True) == (rc, message in capsys.readouterr().err)


def test_robotd_exits_2_for_a_bad_endpoint_or_url_without_a_traceback(tmp_path: Path) -> None:
    """robotd started (not --print-config) with a bad base URL or worker endpoint exits 2
    naming the key, with no traceback."""
    out = []
    for text in ('[base]\nurl = "usb://0"\n', '[worker]\nendpoints = ["127.0.0.1:5601"]\n'):
        r = _robotd(_toml(tmp_path, f'state_dir = "{tmp_path / "state"}"\n{text}'))
        out.append((r.returncode, "Traceback" in r.stderr + r.stdout))
    assert [(2, False), (2, False)] == out


def _leaves(d: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def test_the_example_config_lists_every_key_with_its_default() -> None:
    """systemd/robotd.toml.example holds every setting at its default (worker.endpoints an
    example; a key without a TOML default commented out), and docs/robotd.md's table names
    every key."""
    from robotd.settings import Settings

    root = Path(__file__).parents[2]
    example = (root / "systemd" / "robotd.toml.example").read_text()
    given = _leaves(tomllib.loads(example))
    fields = {
        f"{name}.{sub}" if sub else name
        for name, f in Settings.model_fields.items()
        for sub in (getattr(f.annotation, "model_fields", None) or {"": None})
    }
    defaults = _leaves(Settings.model_construct().model_dump(mode="json"))
    commented = {k for k in fields - set(given) if f"# {k.split('.')[-1]} = " in example}
    differs = {k for k, v in given.items() if defaults.get(k) != v}
    docs = (root / "docs" / "robotd.md").read_text()
    rows = "\n".join(line for line in docs.splitlines() if line.startswith("| `"))
    undocumented = {
        k for k in fields if f"`{k}`" not in rows and f"`{k.split('.')[-1]}`" not in rows
    }
    assert (fields, {"worker.endpoints"}, set()) == (
        set(given) | commented,
        differs,
        undocumented,
    )


def test_print_config_checks_the_key_files_start_up_reads(tmp_path: Path) -> None:
    """The install's check step (`--print-config`) exits 2 naming the setting where a key
    file is missing, where the robot's key is the public half, or where the worker's is
    its secret one (it stays on the laptop), as start-up would."""
    from offload.keys import init_keys

    init_keys(tmp_path / "keys")
    k = tmp_path / "keys"
    secret = f"worker.server_public_key: {k / 'worker.key_secret'} holds the worker's secret"
    cases = [
        (tmp_path / "nope.key", k / "robot.key_secret", 2, "worker.server_public_key"),
        (k / "worker.key", k / "robot.key", 2, "worker.client_key: " + str(k / "robot.key")),
        (k / "worker.key_secret", k / "robot.key_secret", 2, secret),
        (k / "worker.key", k / "robot.key_secret", 0, ""),
    ]
    for server, client, code, said in cases:
        text = f'[worker]\nserver_public_key = "{server}"\nclient_key = "{client}"\n'
        out = _robotd(_toml(tmp_path, text), "--print-config")
        assert (code, True) == (out.returncode, said in out.stderr), out.stderr


def test_a_key_setting_naming_the_keys_folder_says_it_is_a_folder(tmp_path: Path) -> None:
    """worker.client_key set to the keys folder itself: exit 2 saying it is a folder and
    naming the file in it, not that it "does not exist"."""
    from offload.keys import init_keys

    k = tmp_path / "keys"
    init_keys(k)
    text = f'[worker]\nserver_public_key = "{k / "worker.key"}"\nclient_key = "{k}"\n'
    out = _robotd(_toml(tmp_path, text), "--print-config")
    want = (
        f"robotd: worker.client_key: {k} is a folder, not a key file: name the file in it"
        f" (e.g. {k / 'robot.key_secret'})"
    )
    assert (2, want) == (out.returncode, out.stderr.strip()), out.stderr


def test_a_job_store_robotd_refuses_exits_2_so_systemd_does_not_loop(tmp_path: Path) -> None:
    """A jobs.sqlite from a newer robotd (or damaged) is refused at every start alike:
    exit 2 naming it (RestartPreventExitStatus=2), not 1 (restarted every 3 s)."""
    import sqlite3

    state = tmp_path / "state"
    state.mkdir()
    with sqlite3.connect(state / "jobs.sqlite") as db:
        db.execute("PRAGMA user_version = 999")
    r = _robotd(_toml(tmp_path, f'state_dir = "{state}"\n'))
    assert (2, True) == (r.returncode, "schema version 999" in r.stderr + r.stdout), r.stderr


def test_the_worker_defaults_are_the_offload_clients() -> None:
    """worker.max_in_flight, reply_timeout_s, retries, decision_timeout_s and the heartbeats
    default to what OffloadClient takes when not given them."""
    import inspect

    from offload.client import OffloadClient
    from robotd.settings import WorkerSection

    args = inspect.signature(OffloadClient).parameters
    end = inspect.signature(OffloadClient.end_sweep).parameters["timeout_s"]
    w = WorkerSection()
    assert [
        args["max_in_flight"].default,
        args["timeout_s"].default,
        args["retries"].default,
        end.default,
        args["heartbeat_ivl_s"].default,
        args["heartbeat_timeout_s"].default,
    ] == [
        w.max_in_flight,
        w.reply_timeout_s,
        w.retries,
        w.decision_timeout_s,
        w.heartbeat_ivl_s,
        w.heartbeat_timeout_s,
    ]


PATH_SETTINGS = [
    ("ROBOTD_STATE_DIR", "state_dir", 'state_dir = ""\n'),
    ("ROBOTD_CONTROL_SOCKET", "control_socket", 'control_socket = ""\n'),
    ("ROBOTD_WORKER__SPOOL_DIR", "worker.spool_dir", '[worker]\nspool_dir = ""\n'),
    (
        "ROBOTD_WORKER__SERVER_PUBLIC_KEY",
        "worker.server_public_key",
        '[worker]\nserver_public_key = ""\n',
    ),
    ("ROBOTD_WORKER__CLIENT_KEY", "worker.client_key", '[worker]\nclient_key = ""\n'),
]


def test_every_path_setting_is_in_the_empty_path_list() -> None:
    """The cases below cover each Path-typed setting, so a new one is not left out."""
    from robotd.settings import Settings

    paths = {
        f"{name}.{sub}" if sub else name
        for name, f in Settings.model_fields.items()
        for sub, g in (getattr(f.annotation, "model_fields", None) or {"": f}).items()
        if "Path" in str(g.annotation)
    }
    assert paths == {key for _, key, _ in PATH_SETTINGS}


@pytest.mark.parametrize(("var", "key", "_text"), PATH_SETTINGS)
def test_an_empty_path_in_the_environment_is_refused_naming_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, var: str, key: str, _text: str
) -> None:
    """`ROBOTD_STATE_DIR=` (and every path setting's variable) is refused naming the
    variable and the key, where it meant the folder robotd was started in."""
    monkeypatch.setenv(var, "")
    with pytest.raises(ConfigError) as err:
        load_settings(_toml(tmp_path, ""))
    assert str(err.value).startswith(
        f"invalid settings ({var} in the environment): {key}: an empty path ('') would be "
        "the folder robotd is started in"
    )


@pytest.mark.parametrize(("_var", "key", "text"), PATH_SETTINGS)
def test_an_empty_path_in_the_file_is_refused_naming_it(
    tmp_path: Path, _var: str, key: str, text: str
) -> None:
    """An empty path in the TOML file is refused as in the environment, the file named."""
    cfg = _toml(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_settings(cfg)
    assert str(err.value).startswith(f"invalid settings ({cfg}): {key}: an empty path ('')")


def test_a_blank_state_dir_is_refused_and_a_dot_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Spaces only are as empty; "." asks for the current folder in so many words."""
    monkeypatch.setenv("ROBOTD_STATE_DIR", "  ")
    with pytest.raises(ConfigError, match=re.escape("state_dir: an empty path ('  ')")):
        load_settings(_toml(tmp_path, ""))
    monkeypatch.setenv("ROBOTD_STATE_DIR", ".")
    assert Path(".") == load_settings(_toml(tmp_path, "")).state_dir


def test_print_config_with_an_empty_state_dir_exits_2_and_prints_nothing(tmp_path: Path) -> None:
    """`ROBOTD_STATE_DIR= robotd --print-config` exits 2 naming it; it printed
    `state_dir = "."`."""
    import os

    env = {**os.environ, "ROBOTD_STATE_DIR": "", "ROBOTD_WORKER__INSECURE": "true"}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "robotd.main",
            "--config",
            str(_toml(tmp_path, "")),
            "--print-config",
        ],
        capture_output=True,
        text=True,
        timeout=30,
        env=env,
    )
    assert (2, "", True) == (
        r.returncode,
        r.stdout,
        r.stderr.startswith("robotd: invalid settings (ROBOTD_STATE_DIR in the environment)"),
    ), r.stderr


def test_a_config_that_is_a_folder_says_it_is_a_folder(tmp_path: Path) -> None:
    """`--config DIR` says DIR is a folder and names the file meant, not "does not exist"."""
    with pytest.raises(ConfigError) as err:
        load_settings(tmp_path)
    want = (
        f"config file {tmp_path} is a folder, not a file: name the TOML file in it "
        f"(e.g. {tmp_path / 'robotd.toml'})"
    )
    assert want == str(err.value)


def test_a_config_from_a_pipe_is_read(tmp_path: Path) -> None:
    """`robotd --config /dev/stdin` (or `<(...)`): a pipe is read once, its settings kept."""
    r = subprocess.run(
        [sys.executable, "-m", "robotd.main", "--config", "/dev/stdin", "--print-config"],
        input="[sweep]\nframes = 12\n[worker]\ninsecure = true\n",
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert (0, 12) == (r.returncode, tomllib.loads(r.stdout)["sweep"]["frames"]), r.stderr


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_number_that_is_not_finite_is_refused_saying_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, value: str
) -> None:
    """`ROBOTD_SWEEP__SETTLE_S=nan` is "a finite number" wanted, not "less than or equal to
    10" (NaN passes no bound); an infinite timeout too."""
    monkeypatch.setenv("ROBOTD_SWEEP__SETTLE_S", value)
    with pytest.raises(ConfigError) as err:
        load_settings(_toml(tmp_path, ""))
    want = (
        "invalid settings (ROBOTD_SWEEP__SETTLE_S in the environment): "
        f"sweep.settle_s = '{value}': Input should be a finite number"
    )
    assert want == str(err.value)


def test_a_nan_in_the_file_is_refused_naming_the_file(tmp_path: Path) -> None:
    """TOML's own nan (and inf) for a timeout is refused with the file named."""
    cfg = _toml(tmp_path, "[worker]\nreply_timeout_s = inf\n")
    with pytest.raises(ConfigError) as err:
        load_settings(cfg)
    want = (
        f"invalid settings ({cfg}): worker.reply_timeout_s = inf: Input should be a finite number"
    )
    assert want == str(err.value)


def test_a_bad_value_in_the_file_is_echoed_with_the_file_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`frames = "abc"` in the file: the key, the value and the file, and not the
    environment, which set something else."""
    monkeypatch.setenv("ROBOTD_SWEEP__STEP_DEG", "5")
    cfg = _toml(tmp_path, '[sweep]\nframes = "abc"\n')
    with pytest.raises(ConfigError) as err:
        load_settings(cfg)
    want = (
        f"invalid settings ({cfg}): sweep.frames = 'abc': Input should be a valid integer, "
        "unable to parse string as an integer"
    )
    assert want == str(err.value)


def test_the_environment_is_named_for_a_value_it_overrides_in_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bad ROBOTD_SWEEP__FRAMES over a good `frames` in the file is the variable's."""
    monkeypatch.setenv("ROBOTD_SWEEP__FRAMES", "abc")
    with pytest.raises(ConfigError) as err:
        load_settings(_toml(tmp_path, "[sweep]\nframes = 12\n"))
    assert str(err.value).startswith(
        "invalid settings (ROBOTD_SWEEP__FRAMES in the environment): sweep.frames = 'abc': "
    )


def test_bad_values_from_both_sources_are_each_named_with_theirs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One bad value in the file, another in the environment: each says where it was."""
    monkeypatch.setenv("ROBOTD_CAMERA__JPEG_QUALITY", "500")
    cfg = _toml(tmp_path, '[sweep]\nframes = "abc"\n')
    with pytest.raises(ConfigError) as err:
        load_settings(cfg)
    assert [
        "invalid settings: camera.jpeg_quality = '500': Input should be less than or equal to "
        "100 (ROBOTD_CAMERA__JPEG_QUALITY in the environment)",
        f" sweep.frames = 'abc': Input should be a valid integer, unable to parse string as an "
        f"integer ({cfg})",
    ] == str(err.value).split(";")


def test_a_sections_check_names_the_sources_of_its_keys(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """min_frames from the file over frames from the environment: both are named."""
    monkeypatch.setenv("ROBOTD_SWEEP__FRAMES", "2")
    cfg = _toml(tmp_path, "[sweep]\nmin_frames = 3\n")
    with pytest.raises(ConfigError) as err:
        load_settings(cfg)
    want = (
        f"invalid settings ({cfg} and ROBOTD_SWEEP__FRAMES in the environment): sweep: "
        "min_frames (3) exceeds frames (2)"
    )
    assert want == str(err.value)
