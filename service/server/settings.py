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

from core.filters import FilterSpec

__all__ = ["Settings", "SettingsError", "add_arguments", "settings_from"]

ENV_PREFIX = "JOINTANGLES_"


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
    max_camera_streams: int = 1
    max_camera_pixels: int = 1920 * 1080  # a browser camera's JPEG, width x height, either way
    instance: str = "default"  # names the shared-memory ring
    preview: bool = False  # the server camera's image and 2D keypoints to the pages (opt-in)
    log_level: str = "info"
    extra: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise SettingsError(f"port: expected 1-65535, got {self.port}")
        if self.no_auth and not _is_loopback(self.host):
            raise SettingsError(f"no_auth: refused with host {self.host!r}; development mode without "
                                "keys only binds loopback (127.0.0.1 or ::1)")
        if self.max_camera_streams < 0:
            raise SettingsError(f"max_camera_streams: expected >= 0, got {self.max_camera_streams}")
        if self.max_camera_pixels < 1:
            raise SettingsError(f"max_camera_pixels: expected >= 1, got {self.max_camera_pixels}")
        if self.source == "push":  # pushed frames come from /ws/camera, each connection its own worker
            raise SettingsError("source: 'push' is not a source of the service's own stream; a browser "
                                "camera connects to /ws/camera and gets a worker of its own "
                                "(--max-camera-streams)")
        self.filter_spec()  # validates filter and cutoff

    def filter_spec(self) -> FilterSpec:
        try:
            return FilterSpec(kind=self.filter, cutoff_hz=self.cutoff_hz)  # type: ignore[arg-type]
        except ValueError as exc:
            raise SettingsError(f"filter/cutoff_hz: {exc}") from None

    @property
    def origins(self) -> tuple[str, ...]:
        """Origins allowed on WebSockets: the configured ones plus the service's own."""
        own = {f"http://{self.host}:{self.port}", f"http://localhost:{self.port}",
               f"http://127.0.0.1:{self.port}"}
        return tuple(sorted(own | set(self.allowed_origins)))

    def describe(self) -> str:
        d = asdict(self)
        d.pop("extra")
        return "\n".join(f"{k} = {v}" for k, v in d.items())


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


_FIELDS: dict[str, type] = {
    "host": str, "port": int, "source": str, "estimator": str, "table": str, "filter": str,
    "cutoff_hz": float, "data_dir": Path, "no_auth": bool, "allowed_origins": tuple,
    "max_camera_streams": int, "max_camera_pixels": int, "instance": str, "log_level": str, "preview": bool,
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
    p.add_argument("--allowed-origins", help="comma-separated extra Origins allowed on WebSockets")
    p.add_argument("--max-camera-streams", type=int, help="browser-camera streams admitted at once")
    p.add_argument("--max-camera-pixels", type=int, help="largest browser-camera JPEG, width x height, "
                                                          "read from its header (default 2073600: 1920x1080)")
    p.add_argument("--instance", help="names the shared-memory ring (one per service on a host)")
    p.add_argument("--log-level", help="uvicorn log level (default info)")
    p.add_argument("--preview", action="store_true", default=None,
                   help="send a preview of the server's own camera (MJPEG) and its 2D keypoints to "
                        "clinician/admin pages; off by default: no video leaves the worker")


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
