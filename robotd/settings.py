"""robotd's settings: a TOML file plus ROBOTD_... environment variables (pydantic-settings).

Precedence, highest first: environment (``ROBOTD_SWEEP__STEP_DEG=5``, ``__`` nests), the TOML
file (``/etc/robotd/robotd.toml`` by default, ``robotd --config FILE`` to override), defaults.
Every model forbids unknown keys, so a typo stops start-up with a ConfigError naming the key.
Built once in ``main()`` and passed down; nothing else reads the environment.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from functools import partial
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, cast, get_args, get_origin

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)
from pydantic_settings import (
    BaseSettings,
    InitSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from hal.base import MIN_TOLERANCE_DEG
from offload import client_defaults as client
from offload.endpoints import check_endpoint
from robotd.errors import ConfigError
from robotd.order import sweep_order
from robotd.settings_errors import UNKNOWN, Sources, closest, describe

DEFAULT_CONFIG = Path("/etc/robotd/robotd.toml")
ENV_PREFIX = "ROBOTD_"


class _Section(BaseModel):
    # no NaN or infinity: `settle_s = nan` passes no bound check ("less than or equal to
    # 10" said of it), and an infinite timeout is a hang
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _not_empty(value: Any) -> Any:
    # pydantic reads "" as Path("."): `ROBOTD_STATE_DIR=` would put the job store and the
    # spool in whatever folder robotd was started in, without a word
    if isinstance(value, str) and not value.strip():
        raise ValueError(
            f"an empty path ({value!r}) would be the folder robotd is started in: give a "
            "path, or leave the setting out for its default"
        )
    return value


# Every path setting: an empty one is refused by name, in the file and the environment alike.
SettingPath = Annotated[Path, BeforeValidator(_not_empty)]


class BaseSettingsSection(_Section):
    """The mobile base (hal.base URL)."""

    url: str = "arcos:///dev/ttyS0?baud=auto"
    connect_timeout_s: float = Field(10.0, gt=0)
    rotate_timeout_s: float = Field(15.0, gt=0)
    # at least what rotate_by takes: the firmware takes headings in whole degrees
    tolerance_deg: float = Field(1.5, ge=MIN_TOLERANCE_DEG, le=10)
    # A sweep whose base link goes down (a cable, a controller reset) waits this long for
    # the driver to reconnect, then starts again from its first frame (robotd.base_link);
    # 0 fails it at once. A link that keeps going fails the job after `link_restarts`.
    link_wait_s: float = Field(30.0, ge=0)
    link_restarts: int = Field(3, ge=0, le=100)


class CameraSection(_Section):
    """The camera (hal.camera URL) and how frames are encoded for the worker."""

    url: str = "v4l2:///dev/video0?width=640&height=480"
    open_timeout_s: float = Field(5.0, gt=0)
    grab_timeout_s: float = Field(2.0, gt=0)
    # A grab that times out mid-sweep (a USB camera dropped and reconnecting: the v4l2
    # backend reopens it) is tried again for this long; the robot stands still meanwhile,
    # so the frame it gets is the one it would have had. 0: the sweep fails at once.
    lost_wait_s: float = Field(30.0, ge=0)
    jpeg_quality: int = Field(90, ge=10, le=100)


Endpoint = Annotated[str, AfterValidator(partial(check_endpoint, bind=False))]


class WorkerSection(_Section):
    """The offload worker(s): ZeroMQ endpoints and CURVE keys (secure unless `insecure`)."""

    endpoints: list[Endpoint] = Field(
        default_factory=lambda: ["tcp://127.0.0.1:5555"], min_length=1
    )
    # From `offload keys init DIR`: DIR/worker.key (the worker's public key) and
    # DIR/robot.key_secret (this robot's pair). Not read with insecure = true.
    server_public_key: SettingPath = Path("/etc/robotd/keys/worker.key")
    client_key: SettingPath = Path("/etc/robotd/keys/robot.key_secret")
    insecure: bool = False
    # The link's defaults are OffloadClient's own (offload.client_defaults).
    max_in_flight: int = Field(client.MAX_IN_FLIGHT, ge=1, le=64)
    # no reply that long: reconnect and resend
    reply_timeout_s: float = Field(client.REPLY_TIMEOUT_S, gt=0)
    # reconnects in a row before the worker is "down"
    retries: int = Field(client.RETRIES, ge=0, le=100)
    # the end of a sweep (a learn stores it)
    decision_timeout_s: float = Field(client.END_TIMEOUT_S, gt=0)
    # default: <state_dir>/spool. Checked before the union: inside it, "" would also be
    # refused by the None branch, in a second error of pydantic's words.
    spool_dir: Annotated[Path | None, BeforeValidator(_not_empty)] = None
    # ZeroMQ heartbeats on the link: a ping every heartbeat_ivl_s; a link silent for
    # heartbeat_timeout_s after one is dropped, a try as a worker gone is: a network gone
    # silent (no reset ever comes) is seen within their sum, not after a reply timeout.
    heartbeat_ivl_s: float = Field(client.HEARTBEAT_IVL_S, gt=0)
    heartbeat_timeout_s: float = Field(client.HEARTBEAT_TIMEOUT_S, gt=0)

    @model_validator(mode="after")
    def _heartbeat_timeout_exceeds_interval(self) -> WorkerSection:
        if self.heartbeat_timeout_s <= self.heartbeat_ivl_s:
            raise ValueError(
                f"heartbeat_timeout_s ({self.heartbeat_timeout_s:g}) must exceed "
                f"heartbeat_ivl_s ({self.heartbeat_ivl_s:g}), so that a link is pinged again "
                "before it is dropped"
            )
        return self


StopOn = Literal["place", "area"]
STOP_ON: tuple[str, ...] = get_args(StopOn)


class SweepSection(_Section):
    """Sweep defaults. Early stop follows the worker's `safe` flag; robotd adds no rule."""

    step_deg: float = Field(10.0, gt=0, le=90)
    frames: int = Field(36, ge=1, le=360)
    settle_s: float = Field(0.3, ge=0, le=10)
    early_stop: bool = True
    min_frames: int = Field(3, ge=1)
    require_safe: bool = True  # stop only on the worker's safe flag (its decision rule)
    # "area": a localise sweep also stops once the worker is sure of the open-plan area the
    # best place belongs to (`area_safe`; areas are declared with `offload db area`), where a
    # lab acts on the area and the place inside it would need more turning, or never comes.
    stop_on: StopOn = "place"
    # A localise sweep looks round coarse first: every coarse_deg deg round, then the next
    # lap one step on (robotd.order; a multiple of step_deg): sure sooner and less often
    # wrong in a room never taught, for more turning (docs/bench.md "Coarse first").
    # 0: one step at a time, as the thesis. Learn sweeps always go one step at a time.
    coarse_deg: float = Field(30.0, ge=0, lt=360)

    @model_validator(mode="after")
    def _min_frames_fit(self) -> SweepSection:
        if self.min_frames > self.frames:
            raise ValueError(f"min_frames ({self.min_frames}) exceeds frames ({self.frames})")
        turn = self.frames * self.step_deg
        if turn > 360.0 + 1e-6:
            # past the start every heading is seen again, and a learn of it is refused
            # by the worker only once the robot is round (a heading stored twice)
            raise ValueError(
                f"frames ({self.frames}) x step_deg ({self.step_deg:g}) turns {turn:g} deg: a "
                f"sweep turns at most once round (at step_deg {self.step_deg:g}, frames <= "
                f"{math.floor(360.0 / self.step_deg + 1e-9)})"
            )
        sweep_order(self.frames, self.step_deg, self.coarse_deg)  # a multiple of the step
        return self


DEFAULT_RETRY_MAX_S = 60.0  # jobs.retry_max_s unset: the longest wait between tries


class JobsSection(_Section):
    """The durable job queue."""

    # What a job found running after a crash becomes: resumed from its last spooled frame,
    # or failed with a clear reason.
    on_interrupted: Literal["resume", "fail"] = "resume"
    history_keep: int = Field(1000, ge=10)
    poll_s: float = Field(0.2, gt=0, le=5)
    # A job whose worker is unreachable waits (interrupted) and is retried; after this many
    # tries it fails. Spooled frames are kept between tries, so a lost network costs no work.
    max_attempts: int = Field(5, ge=1)
    retry_after_s: float = Field(10.0, ge=0)
    # The wait after each failed try is the one before times retry_backoff (1: a fixed
    # wait), at most retry_max_s: a blip is tried again soon, a long outage not every 10 s,
    # and the tries last longer into one (docs/robotd.md "Lost network" says how long).
    retry_backoff: float = Field(2.0, ge=1, le=10)
    # unset: 60 s, or retry_after_s where that is longer (a robotd.toml from before the
    # back-off, retry_after_s = 120 say, keeps its wait rather than being refused)
    retry_max_s: float | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _retry_max_covers_the_first_wait(self) -> JobsSection:
        if self.retry_max_s is not None and self.retry_max_s < self.retry_after_s:
            raise ValueError(
                f"retry_max_s ({self.retry_max_s:g}) is below retry_after_s "
                f"({self.retry_after_s:g}): it caps the waits that grow from retry_after_s"
            )
        return self

    def retry_wait_s(self, attempt: int) -> float:
        """Seconds robotd waits after a job's try number `attempt` (from 1) found no worker:
        retry_after_s, times retry_backoff for each try before, at most `retry_cap_s`."""
        wait_s, cap_s = self.retry_after_s, self.retry_cap_s
        for _ in range(attempt - 1):
            if wait_s >= cap_s:
                break  # capped: the loop ends however many tries (and no float overflow)
            wait_s *= self.retry_backoff
        return min(wait_s, cap_s)

    @property
    def retry_cap_s(self) -> float:
        """The longest wait between tries: retry_max_s, unset 60 s or retry_after_s."""
        if self.retry_max_s is not None:
            return self.retry_max_s
        return max(DEFAULT_RETRY_MAX_S, self.retry_after_s)


class LogSection(_Section):
    format: Literal["auto", "json", "console"] = "auto"
    level: Literal["debug", "info", "warning", "error"] = "info"


class Settings(BaseSettings):
    """Everything robotd needs. See docs/robotd.md for each key."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter="__",
        extra="forbid",
        frozen=True,
        case_sensitive=False,
        allow_inf_nan=False,
    )
    # the TOML file's settings, read (and its syntax checked) by load_settings
    toml_data: ClassVar[dict[str, Any]] = {}

    state_dir: SettingPath = Path("/var/lib/robotd")
    control_socket: SettingPath = Path("/run/robotd/control.sock")
    control_group: str | None = "robotd"  # socket group; None keeps the process's group
    watchdog_s: float = Field(0.0, ge=0)  # 0: use WATCHDOG_USEC from systemd if set
    base: BaseSettingsSection = BaseSettingsSection()
    camera: CameraSection = CameraSection()
    worker: WorkerSection = WorkerSection()
    sweep: SweepSection = SweepSection()
    jobs: JobsSection = JobsSection()
    log: LogSection = LogSection()

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # the file as load_settings read it, once (TomlConfigSettingsSource would read it
        # again: a pipe, `--config <(...)`, is empty the second time)
        toml = cast(type[Settings], settings_cls).toml_data
        return init_settings, env_settings, InitSettingsSource(settings_cls, toml)

    @property
    def spool_dir(self) -> Path:
        return self.worker.spool_dir or self.state_dir / "spool"

    @property
    def jobs_db(self) -> Path:
        return self.state_dir / "jobs.sqlite"


def _check_env_keys() -> None:
    # pydantic-settings silently ignores unknown top-level ROBOTD_* variables; a typo there
    # must stop start-up like one in the file does.
    known = {name.upper() for name in Settings.model_fields}
    for name in os.environ:
        if name.upper().startswith(ENV_PREFIX):
            head = name[len(ENV_PREFIX) :].split("__", 1)[0].upper()
            if head not in known:
                close = closest(head, known)
                why = (
                    f"closest known key: {ENV_PREFIX}{close}"
                    if close
                    else f"known: {', '.join(sorted(ENV_PREFIX + k for k in known))}"
                )
                raise ConfigError(f"invalid settings (environment): {name}: {UNKNOWN}; {why}")
            _check_env_key(name, os.environ[name])


def _check_env_key(name: str, value: str) -> None:
    # pydantic names an unknown nested key (sweep.frams) as if it were in the file, where
    # the user then looks for it: name the variable. A list in the environment is JSON;
    # pydantic-settings' own error for anything else names only the section ('error
    # parsing value for field "worker"'), not the key.
    path = name[len(ENV_PREFIX) :].lower().split("__")
    model: Any = Settings
    annotation: Any = None
    for depth, part in enumerate(path):
        fields = getattr(model, "model_fields", None)
        if fields is None:
            return  # below a value that is no section: pydantic says what is wrong
        if part not in fields:
            # the closest as a variable: that is where the user corrects it
            close = closest(part, fields)
            var = "__".join([*path[:depth], close]).upper() if close else ""
            said = f"{UNKNOWN}; closest known key: {ENV_PREFIX}{var}" if close else UNKNOWN
            raise ConfigError(
                f"invalid settings (environment): {name}: {'.'.join(path[: depth + 1])}: {said}"
            )
        annotation = fields[part].annotation
        model = annotation
    if get_origin(annotation) is not list:
        return
    try:
        ok = isinstance(json.loads(value), list)
    except ValueError:
        ok = False
    if not ok:
        example = '["tcp://laptop:5555"]' if path[-1] == "endpoints" else '["..."]'
        raise ConfigError(
            f"invalid settings (environment): {name}: {'.'.join(path)} needs a JSON list, "
            f"e.g. {name}='{example}', got {value!r}"
        )


def load_settings(config: str | os.PathLike[str] | None = None, **overrides: Any) -> Settings:
    """The effective settings from `config` (default /etc/robotd/robotd.toml, skipped when
    absent), the environment and `overrides`. Raises ConfigError naming the bad key, the
    value given and where it was given (the file, or the ROBOTD_ variable)."""
    _check_env_keys()
    toml_file = _config_file(config)
    toml = _read_toml(toml_file) if toml_file is not None else {}
    cls = type("Settings", (Settings,), {"toml_data": toml, "__doc__": None})
    try:
        settings: Settings = cls(**overrides)
    except ValidationError as err:
        sources = Sources(ENV_PREFIX, toml_file, toml, overrides)
        raise ConfigError(describe(err, sources, Settings)) from err
    except ValueError as err:  # the file is read: pydantic-settings' own, of a variable
        raise ConfigError(f"cannot read settings ({ENV_PREFIX}* environment): {err}") from err
    return settings


def _config_file(config: str | os.PathLike[str] | None) -> Path | None:
    """The TOML file to read: `config`, else the default where there is one. Raises
    ConfigError where `config` is missing, or either is a folder."""
    path = Path(config) if config is not None else DEFAULT_CONFIG
    if path.is_dir():  # a folder is not "missing": say what it is
        raise ConfigError(
            f"config file {path} is a folder, not a file: name the TOML file in it "
            f"(e.g. {path / DEFAULT_CONFIG.name})"
        )
    if path.exists():  # a file, or a pipe (`--config <(...)`), read once
        return path
    if config is not None:
        raise ConfigError(f"config file {path} does not exist")
    return None


def _read_toml(path: Path) -> dict[str, Any]:
    """The file's settings. A syntax error is the file's alone, so it is named alone (the
    environment is not read yet): ConfigError with the file and tomllib's line."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read settings ({path}): {err.strerror}") from err
    try:
        return tomllib.loads(data.decode())
    except UnicodeDecodeError as err:
        raise ConfigError(f"cannot read settings ({path}): not UTF-8 text: {err}") from err
    except tomllib.TOMLDecodeError as err:
        said = _key_set_twice(data.decode(), err) or str(err)
        raise ConfigError(f"cannot read settings ({path}): {said}") from err


def _key_set_twice(text: str, err: ValueError) -> str | None:
    """tomllib's "Cannot overwrite a value (at line 4, column 10)" says where, not which
    key: tomlkit's parser names it ('Key "url" already exists. at line 4 col 0')."""
    if not str(err).startswith("Cannot overwrite a value"):
        return None
    import tomlkit
    from tomlkit.exceptions import ParseError

    try:
        tomlkit.parse(text)
    except ParseError as named:
        return str(named)
    return None


def effective_toml(settings: Settings) -> dict[str, Any]:
    """The settings as a TOML-ready dict (None dropped: TOML has no null)."""

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items() if x is not None}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    return cast(dict[str, Any], clean(settings.model_dump(mode="json")))
