"""The service's settings: one typed object, read from flags and environment in one place.

Every setting has a flag and a ``JOINTANGLES_*`` environment variable (flag wins); a bad value
fails at start with a message naming the setting. ``python -m service --check-config`` prints
the result and exits.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from core.filters import FilterSpec
from service.urls import redact_url

__all__ = ["LOOPBACK_HOSTS", "Settings", "SettingsError", "add_arguments", "settings_from"]

ENV_PREFIX = "JOINTANGLES_"
#: Host names (as a Host header carries them, IPv6 in brackets) that always reach the service.
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")


class SettingsError(ValueError):
    """A setting has a value the service cannot use; the message names it."""


@dataclass(frozen=True, slots=True)
class Settings:
    """What the service runs with (see README "Settings" for each one)."""

    host: str = "127.0.0.1"
    port: int = 8000
    source: str = "auto"  # auto: camera 0 if it opens, else the bundled demo clip
    estimator: str = "mediapipe"
    table: str | None = None  # override the estimator's own table
    filter: str = "butterworth"
    cutoff_hz: float = 6.0
    data_dir: Path = Path("data")
    no_auth: bool = False
    allowed_origins: tuple[str, ...] = ()
    public_url: str | None = None  # e.g. https://clinic.example: required beyond loopback
    max_camera_streams: int = 1
    max_camera_pixels: int = 1920 * 1080  # a browser camera's JPEG, width x height, either way
    instance: str = "default"  # names the shared-memory ring
    preview: bool = False  # the server camera's image and 2D keypoints to the pages (opt-in)
    log_level: str = "info"
    database: str | None = None  # postgresql://...: the session store on PostgreSQL (default: SQLite)
    subject_key_file: Path | None = None  # the audit log's subject key (default: in data_dir)
    redis: str | None = None  # redis://host:port/db: share streams and tickets with other replicas
    redis_prefix: str = "jointangles:"  # every Redis key and channel of this deployment starts so
    clinic_name: str | None = None  # printed at the top of the kiosk's report
    extra: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise SettingsError(f"port: expected 1-65535, got {self.port}")
        if self.no_auth and not _is_loopback(self.host):
            raise SettingsError(f"no_auth: refused with host {self.host!r}; development mode without "
                                "keys only binds loopback (127.0.0.1 or ::1)")
        if not self.public_url:  # JOINTANGLES_PUBLIC_URL= (empty) is no public URL
            object.__setattr__(self, "public_url", None)
        if self.public_url is not None:
            object.__setattr__(self, "public_url", _origin("public_url", self.public_url))
        elif not _is_loopback(self.host):
            raise SettingsError(f"public_url: required with host {self.host!r} (beyond loopback): the "
                                "address browsers use, e.g. --public-url https://clinic.example "
                                "(JOINTANGLES_PUBLIC_URL); only its Host header and Origin are served")
        object.__setattr__(self, "allowed_origins",
                           tuple(_origin("allowed_origins", o) for o in self.allowed_origins))
        if self.max_camera_streams < 0:
            raise SettingsError(f"max_camera_streams: expected >= 0, got {self.max_camera_streams}")
        if self.max_camera_pixels < 1:
            raise SettingsError(f"max_camera_pixels: expected >= 1, got {self.max_camera_pixels}")
        if self.source == "push":  # pushed frames come from /ws/camera, each connection its own worker
            raise SettingsError("source: 'push' is not a source of the service's own stream; a browser "
                                "camera connects to /ws/camera and gets a worker of its own "
                                "(--max-camera-streams)")
        object.__setattr__(self, "clinic_name", _clinic_name(self.clinic_name))
        self.filter_spec()  # validates filter and cutoff
        self._check_database()
        self._check_redis()

    def _check_redis(self) -> None:
        if not self.redis:  # JOINTANGLES_REDIS= (empty) is no Redis
            object.__setattr__(self, "redis", None)
            return
        scheme = urlsplit(self.redis).scheme
        if scheme not in ("redis", "rediss", "unix"):
            raise SettingsError(f"redis: expected a redis://, rediss:// or unix:// URL, got scheme "
                                f"{scheme!r}")
        if not self.redis_prefix:
            raise SettingsError("redis_prefix: expected a non-empty prefix such as 'jointangles:'")

    def _check_database(self) -> None:
        if not self.database:  # JOINTANGLES_DATABASE= (empty) is the default: SQLite in data_dir
            object.__setattr__(self, "database", None)
            return
        if not self.database.strip().lower().startswith(("postgresql://", "postgres://")):
            scheme = self.database.split("://", 1)[0] if "://" in self.database else "no scheme"
            raise SettingsError(f"database: expected a postgresql://[user[:password]@]host[:port]/dbname "
                                f"URL (or none: SQLite in the data directory), got {scheme!r}")

    def filter_spec(self) -> FilterSpec:
        try:
            return FilterSpec(kind=self.filter, cutoff_hz=self.cutoff_hz)  # type: ignore[arg-type]
        except ValueError as exc:
            raise SettingsError(f"filter/cutoff_hz: {exc}") from None

    @property
    def origins(self) -> tuple[str, ...]:
        """Browser Origins allowed (WebSockets; without keys, state-changing requests): the public
        URL's, loopback's on the service's port and ``allowed_origins``."""
        own = {f"http://{host}:{self.port}" for host in self._loopback_hosts()}
        if self.public_url is not None:
            own.add(self.public_url)
        return tuple(sorted(own | set(self.allowed_origins)))

    @property
    def allowed_hosts(self) -> tuple[str, ...]:
        """Host header names served (any port; DNS rebinding sends a foreign one): loopback's,
        the public URL's and those of ``allowed_origins``."""
        hosts = set(self._loopback_hosts())
        for origin in (self.public_url, *self.allowed_origins):
            if origin is not None:
                hosts.add(_host_of(origin))
        return tuple(sorted(hosts))

    def _loopback_hosts(self) -> tuple[str, ...]:
        own = f"[{self.host}]" if ":" in self.host else self.host
        return LOOPBACK_HOSTS + ((own,) if _is_loopback(self.host) and own not in LOOPBACK_HOSTS else ())

    def describe(self) -> str:
        d = asdict(self)
        d.pop("extra")
        if d.get("database"):
            d["database"] = redact_url(d["database"])  # never print its password
        if d.get("redis"):
            d["redis"] = redact_url(d["redis"])  # never print its password
        return "\n".join(f"{k} = {v}" for k, v in d.items())


def _origin(name: str, url: str) -> str:
    """``url`` as a browser's Origin (``scheme://host[:port]``, lower case, default port left out)."""
    parts = urlsplit(url.strip())
    try:
        port = parts.port
    except ValueError:
        port = -1
    if (parts.scheme not in ("http", "https") or not parts.hostname or parts.username is not None
            or parts.password is not None or parts.path not in ("", "/") or parts.query or parts.fragment
            or port == -1):
        shown = "a URL with credentials" if "@" in parts.netloc else repr(url)  # never echo a password
        raise SettingsError(f"{name}: expected an origin like https://clinic.example[:port] (http or "
                            f"https, a host, no path, query or credentials), got {shown}")
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    default = 443 if parts.scheme == "https" else 80
    return f"{parts.scheme}://{host}" + (f":{port}" if port is not None and port != default else "")


#: The longest clinic name a report heading holds on one line.
MAX_CLINIC_NAME = 120


def _clinic_name(name: str | None) -> str | None:
    """The clinic's name as printed (outer spaces removed; empty is none), or a SettingsError."""
    if name is None or not name.strip():
        return None
    text = " ".join(name.split())
    if len(text) > MAX_CLINIC_NAME:
        raise SettingsError(f"clinic_name: expected at most {MAX_CLINIC_NAME} characters, got {len(text)}")
    if any(not c.isprintable() for c in text):
        raise SettingsError("clinic_name: expected printable text (no control characters)")
    return text


def _host_of(origin: str) -> str:
    """The Host header name of an origin made by ``_origin`` (IPv6 stays in brackets)."""
    netloc = origin.split("://", 1)[1]
    return netloc[: netloc.index("]") + 1] if netloc.startswith("[") else netloc.split(":")[0]


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


_FIELDS: dict[str, type] = {
    "host": str, "port": int, "source": str, "estimator": str, "table": str, "filter": str,
    "cutoff_hz": float, "data_dir": Path, "no_auth": bool, "allowed_origins": tuple, "public_url": str,
    "max_camera_streams": int, "max_camera_pixels": int, "instance": str, "log_level": str, "preview": bool,
    "database": str, "subject_key_file": Path,
    "redis": str, "redis_prefix": str,
    "clinic_name": str,
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The settings' flags (defaults None so the environment can fill what a flag leaves out)."""
    p.add_argument("--host", help="address to bind (default 127.0.0.1: loopback only)")
    p.add_argument("--port", type=int, help="port (default 8000)")
    p.add_argument("--source", help="auto (camera 0, else the demo clip), demo, a camera index or "
                                    "/dev/video*, a file, an rtsp/http URL, replay:REC.npz")
    p.add_argument("--estimator", help="mediapipe (default) or onnx:MANIFEST.json")
    p.add_argument("--table", help="calibration table overriding the estimator's own")
    p.add_argument("--filter", choices=("butterworth", "one_euro", "none"), help="live filter")
    p.add_argument("--cutoff-hz", "--cutoff", type=float, help="Butterworth cut-off in Hz (default 6)")
    p.add_argument("--data-dir", type=Path, help="database and exports (default ./data)")
    p.add_argument("--no-auth", action="store_true", default=None,
                   help="development only: no API keys; refused unless bound to loopback")
    p.add_argument("--public-url", help="the address browsers use (e.g. https://clinic.example): its Host "
                                        "and Origin are served besides loopback's; required beyond loopback")
    p.add_argument("--allowed-origins", help="comma-separated extra Origins (and their Host names) allowed, "
                                             "besides the public URL's and loopback's")
    p.add_argument("--max-camera-streams", type=int, help="browser-camera streams admitted at once")
    p.add_argument("--max-camera-pixels", type=int, help="largest browser-camera JPEG, width x height, "
                                                          "read from its header (default 2073600: 1920x1080)")
    p.add_argument("--instance", help="names the shared-memory ring (one per service on a host)")
    p.add_argument("--log-level", help="uvicorn log level (default info)")
    p.add_argument("--database", help="postgresql://USER@HOST:5432/DB: the session store on PostgreSQL, "
                                      "shared by API replicas (default: SQLite in the data directory)")
    p.add_argument("--subject-key-file", type=Path,
                   help="the audit log's subject key (64 hex digits; default: DATA_DIR/audit-subject.key, "
                        "made at first start); every replica of one --database needs the same one")
    p.add_argument("--redis", help="redis://HOST:6379/0: share live streams and tickets with the other API "
                                   "replicas through this Redis (default: none, all in process)")
    p.add_argument("--redis-prefix", help="prefix of this deployment's Redis keys (default jointangles:)")
    p.add_argument("--preview", action="store_true", default=None,
                   help="send a preview of the server's own camera (MJPEG) and its 2D keypoints to "
                        "clinician/admin pages; off by default: no video leaves the worker")
    p.add_argument("--clinic-name", help="the clinic's name, printed at the top of the kiosk's report")


def settings_from(args: argparse.Namespace | None = None, env: Mapping[str, str] | None = None) -> Settings:
    """Flags first, then ``JOINTANGLES_<NAME>`` variables, then the defaults."""
    environ = os.environ if env is None else env
    values: dict[str, object] = {}
    for name, kind in _FIELDS.items():
        flag = None if args is None else getattr(args, name, None)
        raw = flag if flag is not None else environ.get(ENV_PREFIX + name.upper())
        if raw is None:
            continue
        values[name] = _convert(name, kind, raw)
    try:
        return Settings(**values)  # type: ignore[arg-type]
    except TypeError as exc:  # pragma: no cover - a programming error, not a user's
        raise SettingsError(str(exc)) from None


def _convert(name: str, kind: type, raw: object) -> object:
    if not isinstance(raw, str):
        return tuple(raw) if kind is tuple and isinstance(raw, Sequence) else raw
    text = raw.strip()
    try:
        if kind is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off", ""):
                return False
            raise ValueError(text)
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
        if kind is Path:
            return Path(text)
        if kind is tuple:
            return tuple(s.strip() for s in text.split(",") if s.strip())
    except ValueError:
        raise SettingsError(f"{name}: cannot read {raw!r} as {kind.__name__}") from None
    return text
