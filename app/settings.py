"""Service settings: environment variables `RFID_POSE_*` (nested with `__`) over an optional TOML file.

Precedence, highest first: explicit overrides (command-line flags such as `--port`), environment
variables, the TOML file given with `--config`, the defaults below. Every key is documented in
`docs/service.md`; the env names of the reader, PML, camera and token keys are contracts.

Validation happens once, at start, and a bad value stops the program with one line per problem that
names the variable the user would set (`RFID_POSE_READER__POLL_INTERVAL_S: ...`), never a traceback.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)
from pydantic_settings import SettingsError as _PydanticSettingsError

ENV_PREFIX = "RFID_POSE_"
ENV_NESTED = "__"


class SettingsError(Exception):
    """Settings that cannot run the service; the message is meant for the user, one line per problem."""


def _split_list(value: Any) -> Any:
    """Accept `a,b,c` as well as a JSON/TOML list, so that env vars stay easy to write."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            import json

            return json.loads(text)
        return [part.strip() for part in text.split(",") if part.strip()]
    return value


class ReaderSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    protocol: str = Field(default="r2000", description="reader protocol: r2000, bri, llrp")
    url: str | None = Field(
        default=None,
        description="device path (/dev/ttyUSB0, /dev/pts/3) or pyserial URL (socket://host:2189); "
        "llrp: tcp://host:5084 or host:5084",
    )
    poll_interval_s: float = Field(
        default=0.1, gt=0, le=60, description="time between inventory rounds, start to start"
    )
    antennas: Annotated[list[int], NoDecode] = Field(
        default_factory=lambda: [1], description="antennas to read (1-based), comma-separated or a list"
    )
    baudrate: int = Field(default=115200, gt=0, description="serial speed")
    reply_timeout_s: float = Field(
        default=1.0, gt=0, le=60, description="longest silence while a reply is due"
    )
    reads_to_arrive: int = Field(
        default=2, ge=1, le=100, description="reads within window_s that make a tag present"
    )
    window_s: float = Field(default=1.0, gt=0, le=600, description="window for reads_to_arrive")
    lost_timeout_s: float = Field(default=2.0, gt=0, le=3600, description="unread this long -> departed")
    keepalive_s: float = Field(
        default=5.0,
        ge=0.05,
        le=3600,
        description="llrp: KEEPALIVE period asked of the reader; two missed periods = dead link, reconnect",
    )

    @field_validator("protocol")
    @classmethod
    def _lower(cls, v: str) -> str:
        v = v.strip().lower()
        if not v:
            raise ValueError("must not be empty")
        return v

    @field_validator("url")
    @classmethod
    def _url_fits_protocol(cls, v: str | None, info: ValidationInfo) -> str | None:
        if v is not None and info.data.get("protocol") == "llrp":
            from drivers.readers.llrp.driver import parse_llrp_url

            parse_llrp_url(v)  # raises ValueError with the accepted forms
        return v

    @field_validator("antennas", mode="before")
    @classmethod
    def _split(cls, v: Any) -> Any:
        return [v] if isinstance(v, int) else _split_list(v)

    @field_validator("antennas")
    @classmethod
    def _one_based(cls, v: list[int], info: ValidationInfo) -> list[int]:
        if v == [0]:
            if info.data.get("protocol") != "llrp":
                raise ValueError("must be one or more 1-based antenna numbers (0, all antennas, is for llrp)")
            return v
        if not v or any(not 1 <= a <= 255 for a in v):
            raise ValueError("must be one or more 1-based antenna numbers (llrp: or 0 for all)")
        return v

    def reader_options(self) -> dict[str, Any]:
        """Keyword options for drivers.readers.registry.create_reader."""
        return {
            "antennas": tuple(self.antennas),
            "baudrate": self.baudrate,
            "poll_interval_s": self.poll_interval_s,
            "reply_timeout_s": self.reply_timeout_s,
            "keepalive_s": self.keepalive_s,
        }


class PmlSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    url_template: str = Field(
        default="http://127.0.0.1:8081/{epc}.xml",
        description="URL of an EPC's PML file; {epc} is replaced by the 24 upper-case hex digits",
    )
    connect_timeout_s: float = Field(
        default=2.0, gt=0, le=120, description="TCP connect timeout of a PML fetch"
    )
    read_timeout_s: float = Field(default=5.0, gt=0, le=120, description="read timeout of a PML fetch")
    retries: int = Field(default=2, ge=0, le=10, description="retries after connection failures and 5xx")
    ttl_s: float = Field(
        default=60.0, ge=0, description="a cached PML younger than this is used without asking"
    )
    max_bytes: int = Field(default=64_000, gt=0, description="largest PML document accepted")
    default_unit: Literal["mm", "cm", "m", "in"] = Field(
        default="mm", description="unit of PML files that carry no UNIT attribute"
    )

    @field_validator("url_template")
    @classmethod
    def _has_epc(cls, v: str) -> str:
        if "{epc}" not in v:
            raise ValueError("must contain {epc}, e.g. http://127.0.0.1:8081/{epc}.xml")
        if not v.startswith(("http://", "https://", "file://")):
            raise ValueError("must be an http://, https:// or file:// URL")
        return v


class CameraSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    source: str = Field(
        default="synthetic",
        description="opencv:<index|path|url>, file:<image path>, synthetic or synthetic:<scene.json>",
    )
    calibration: Path | None = Field(
        default=None, description="calibration JSON (SPEC §6); the synthetic camera brings its own if unset"
    )
    capture_timeout_s: float = Field(default=2.0, gt=0, le=60, description="longest wait for a fresh frame")
    width: int | None = Field(
        default=None, gt=0, le=10000, description="requested frame width (opencv, synthetic)"
    )
    height: int | None = Field(
        default=None, gt=0, le=10000, description="requested frame height (opencv, synthetic)"
    )

    @field_validator("source")
    @classmethod
    def _parse(cls, v: str) -> str:
        from drivers.cameras.registry import parse_camera_source

        parse_camera_source(v)  # raises ValueError with the accepted forms
        return v.strip()

    @field_validator("calibration")
    @classmethod
    def _exists(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_file():
            raise ValueError(f"calibration file {str(v)!r} does not exist")
        return v


class PoseSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    method: Literal["pinhole", "thesis"] = Field(
        default="pinhole", description="pose method of the pose core"
    )
    repose_interval_s: float = Field(
        default=1.0, ge=0, le=3600, description="re-pose a box that stays this often; 0 = only on arrival"
    )
    fresh_timeout_s: float = Field(
        default=5.0, gt=0, le=120, description="bound of GET /pose/{epc}?fresh=true"
    )
    workers: int = Field(default=1, ge=1, le=16, description="worker threads that run the pose core")
    max_xy_95: float | None = Field(
        default=None,
        gt=0,
        allow_inf_nan=False,
        description="a pose whose xy_95 exceeds this (calibration units) is `uncertain`; unset = off",
    )
    policy: Literal["shelf", "thesis"] = Field(
        default="shelf",
        description="shelf: every EPC in the field posed (SPEC §12); thesis: only while exactly one is",
    )
    continuity_mm: float = Field(
        default=5.0,
        gt=0,
        le=1000,
        description="shelf policy: a pattern this close to an EPC's last pose keeps it",
    )
    continuity_deg: float = Field(
        default=5.0, gt=0, le=180, description="shelf policy: ... and turned by at most this much"
    )
    zones: dict[int, list[list[tuple[float, float]]]] = Field(
        default_factory=dict,
        description="shelf policy: per antenna, polygons on the surface (calibration units) its tags lie in; "
        'JSON, e.g. {"1": [[[0,0],[200,0],[200,305],[0,305]]]}',
    )

    @field_validator("zones")
    @classmethod
    def _zones(
        cls, v: dict[int, list[list[tuple[float, float]]]]
    ) -> dict[int, list[list[tuple[float, float]]]]:
        for antenna, polygons in v.items():
            if not 1 <= antenna <= 255:
                raise ValueError(f"antenna {antenna}: antennas are 1-based (1..255)")
            if any(len(p) < 3 for p in polygons):
                raise ValueError(f"antenna {antenna}: a zone needs at least 3 corners")
        return v


class HttpSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    host: str = Field(default="127.0.0.1", description="address `serve` listens on")
    port: int = Field(default=8000, ge=0, le=65535, description="port `serve` listens on")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="origins allowed by CORS, comma-separated or a JSON list; empty = no CORS",
    )
    max_upload_bytes: int = Field(
        default=20_000_000, gt=0, description="largest image accepted by POST /detect"
    )
    access_log: bool = Field(default=False, description="uvicorn access log (off: it costs req/s)")
    max_upload_pixels: int = Field(
        default=24_000_000, gt=0, description="largest image (width x height) POST /detect decodes"
    )
    detect_workers: int = Field(
        default=1, ge=1, le=16, description="threads of POST /detect's own pool (never the live pipeline's)"
    )
    detect_timeout_s: float = Field(
        default=30.0, gt=0, le=3600, description="deadline of one POST /detect, queueing included (504)"
    )
    shutdown_grace_s: float = Field(
        default=5.0, gt=0, le=600, description="longest wait for open requests at shutdown"
    )
    insecure: bool = Field(
        default=False, description="let `serve` listen on a non-loopback address without an API token"
    )

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _origins(cls, v: Any) -> Any:
        return _split_list(v)


class WsSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    max_lag_s: float = Field(
        default=5.0,
        gt=0,
        le=3600,
        description="a websocket client with an update undelivered this long is closed (1013)",
    )
    max_pending: int = Field(
        default=10_000,
        ge=1,
        description="distinct EPCs waiting in one client's mailbox before it is closed (1013)",
    )
    send_timeout_s: float = Field(
        default=2.0, gt=0, le=60, description="bound of the close handshake of a slow client"
    )
    max_clients: int = Field(
        default=100, ge=1, description="websocket clients at once; more are refused (close 1013)"
    )
    snapshot_interval_s: float = Field(
        default=1.0, ge=0, le=600, description="shortest time between two re-subscribe snapshots of a client"
    )
    max_snapshot: int = Field(
        default=1000,
        ge=1,
        le=100_000,
        description="poses in one websocket snapshot at most (the newest changes); past it the client "
        "is told the snapshot was truncated and pages the rest with GET /poses?limit=&offset=",
    )


def default_station() -> str:
    """The host name, every character outside [A-Za-z0-9_-] made `-` (SPEC §14)."""
    import socket

    return station_id_from(socket.gethostname())


def station_id_from(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "-", name) or "station"


class MqttSettings(BaseModel):
    """Publishing poses to an MQTT broker (SPEC §14); off while `url` is unset."""

    model_config = ConfigDict(extra="forbid")

    url: str | None = Field(
        default=None, description="broker URL, mqtt://host:1883 or mqtts://host:8883; unset = no MQTT"
    )
    topic_prefix: str = Field(default="rfid-pose", description="first topic level(s): {prefix}/{station}/...")
    username: str | None = Field(default=None, description="user name for the broker")
    password: SecretStr | None = Field(default=None, description="password for the broker")
    qos: int = Field(default=1, ge=0, le=2, description="QoS of every message (0, 1, 2)")
    ca_file: Path | None = Field(
        default=None, description="CA bundle (PEM) that signs the broker's certificate (mqtts://)"
    )
    keepalive_s: int = Field(
        default=30, ge=5, le=3600, description="MQTT keepalive; the will fires after 1.5x this"
    )
    outbox_max: int = Field(
        default=10_000, ge=1, le=1_000_000, description="distinct messages waiting for the broker at most"
    )

    @field_validator("url")
    @classmethod
    def _url(cls, v: str | None) -> str | None:
        if v is None or not v.strip():
            return None
        from urllib.parse import urlsplit

        v = v.strip()
        parts = urlsplit(v)
        if parts.scheme not in ("mqtt", "mqtts"):
            raise ValueError("must be mqtt://host[:port] or mqtts://host[:port]")
        try:
            parts.port  # noqa: B018 (raises ValueError for a bad port)
        except ValueError:
            raise ValueError("has a bad port number") from None
        if not parts.hostname:
            raise ValueError("has no host name")
        if parts.path not in ("", "/") or parts.query or parts.fragment:
            raise ValueError("must be only scheme://host[:port] (give the topic prefix separately)")
        if parts.username is not None or parts.password is not None:
            raise ValueError("must not carry credentials: use RFID_POSE_MQTT__USERNAME / __PASSWORD")
        return v

    @field_validator("topic_prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        if not v or v.startswith("/") or v.endswith("/") or "//" in v or any(c in v for c in "+#\x00"):
            raise ValueError(
                "must be topic levels like rfid-pose or site/hall-2, without + # or empty levels"
            )
        return v

    @model_validator(mode="after")
    def _credentials(self) -> MqttSettings:
        if self.password is not None and not self.username:
            raise ValueError("RFID_POSE_MQTT__PASSWORD is set without RFID_POSE_MQTT__USERNAME")
        return self

    @field_validator("ca_file")
    @classmethod
    def _ca_exists(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_file():
            raise ValueError(f"CA file {str(v)!r} does not exist")
        return v


class Settings(BaseSettings):
    """All settings of `rfid-pose serve`; build with `load_settings`, which also reads `--config`."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter=ENV_NESTED,
        extra="forbid",
        case_sensitive=False,
        validate_default=True,
    )

    reader: ReaderSettings = Field(default_factory=ReaderSettings)
    pml: PmlSettings = Field(default_factory=PmlSettings)
    camera: CameraSettings = Field(default_factory=CameraSettings)
    pose: PoseSettings = Field(default_factory=PoseSettings)
    http: HttpSettings = Field(default_factory=HttpSettings)
    ws: WsSettings = Field(default_factory=WsSettings)
    mqtt: MqttSettings = Field(default_factory=MqttSettings)
    station: str = Field(
        default_factory=default_station,
        description="station id in MQTT topics and poses, [A-Za-z0-9_-]+; default the host name",
    )
    api_token: SecretStr | None = Field(
        default=None, description="when set, every route but /healthz needs Authorization: Bearer <token>"
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field(default="info", description="log level")

    @field_validator("api_token")
    @classmethod
    def _token(cls, v: SecretStr | None) -> SecretStr | None:
        if v is None or v.get_secret_value() == "":
            return None  # an empty variable means "no token", not "the empty token"
        if len(v.get_secret_value()) < 8:
            raise ValueError("must be at least 8 characters (or unset for no authentication)")
        return v

    @field_validator("station")
    @classmethod
    def _station(cls, v: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9_-]+", v):
            raise ValueError("must be letters, digits, '_' and '-' only (it is an MQTT topic level)")
        return v

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if settings_cls.model_config.get("toml_file"):
            sources.append(TomlConfigSettingsSource(settings_cls))
        return tuple(sources)


def _where(loc: tuple[int | str, ...], from_file: bool) -> str:
    env = ENV_PREFIX + ENV_NESTED.join(str(p).upper() for p in loc)
    if from_file and len(loc) > 1:
        return f"{env} (or [{loc[0]}] {'.'.join(str(p) for p in loc[1:])} in the config file)"
    if from_file:
        return f"{env} (or {loc[0]} in the config file)"
    return env


def format_validation_error(exc: ValidationError, *, from_file: bool = False) -> str:
    lines = []
    for err in exc.errors(include_url=False):
        loc = tuple(err.get("loc", ()))
        msg = err.get("msg", "invalid")
        if err.get("type") == "extra_forbidden":
            msg = "unknown setting"
        # Never echo a token back into a log.
        shown = (
            ""
            if "api_token" in loc
            or "password" in loc
            or "input" not in err
            or isinstance(err["input"], dict)
            or ("mqtt" in loc and "@" in str(err["input"]))  # a broker URL with credentials in it
            else f" (got {err['input']!r})"
        )
        lines.append(f"{_where(loc, from_file) if loc else 'settings'}: {msg}{shown}")
    return "invalid settings:\n  " + "\n  ".join(lines)


def load_settings(config_file: str | Path | None = None, **overrides: Any) -> Settings:
    """Settings from overrides > environment > `config_file` (TOML) > defaults; raises SettingsError."""
    import os

    from app.env_names import describe_unknown, unknown_variables

    unknown = unknown_variables(os.environ, Settings, ENV_PREFIX, ENV_NESTED)
    if unknown:  # a misspelt name must not run with defaults (pydantic ignores unknown groups)
        raise SettingsError(describe_unknown(unknown))
    cls: type[Settings] = Settings
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise SettingsError(f"config file {str(path)!r} does not exist")
        try:
            with path.open("rb") as fh:
                tomllib.load(fh)  # parse once here for a clear message; the source parses it again
        except tomllib.TOMLDecodeError as exc:
            raise SettingsError(f"config file {str(path)!r} is not valid TOML: {exc}") from None

        class _FromFile(Settings):
            model_config = SettingsConfigDict(toml_file=path)

        cls = _FromFile
    try:
        return cls(**overrides)
    except ValidationError as exc:
        raise SettingsError(format_validation_error(exc, from_file=config_file is not None)) from None
    except _PydanticSettingsError as exc:  # e.g. an env var holding malformed JSON for a dict field
        raise SettingsError(f"invalid settings: {exc}") from None
