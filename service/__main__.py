"""Command line of the service.

    python -m service [serve] [--host 127.0.0.1] [--port 8000] [--source auto] [--check-config] ...
    python -m service keys create --role admin|clinician|device --name NAME   (prints the key once)
    python -m service keys list | keys revoke KEY_ID
    python -m service run [--source demo|0|/dev/video0|FILE|URL|replay:REC.npz] [--seconds N]
    python -m service process VIDEO --out angles.mot [--keypoints raw.npz] [--estimator SPEC]

``serve`` (the default) runs the web service under uvicorn with the built-in default: the local
camera if one opens, else the bundled demo clip on a loop, through MediaPipe; settings come
from flags and ``JOINTANGLES_*`` variables (service/server/settings.py). ``keys`` manages API keys
in the data directory's store. ``run`` starts the supervised capture/inference worker
(default: the bundled walking clip, looping, through MediaPipe on the CPU) and prints live
angles and worker health once a second, without the web service.

``process`` runs an estimator and the extractor over a whole file as fast as the machine allows
(no frame is dropped) and writes ``.mot`` (OpenSim) or ``.csv``; ``--keypoints`` also writes the
estimator's raw output as a ``.npz`` recording that ``python -m core.extract`` can re-read.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
from collections.abc import Sequence
from pathlib import Path

from core.extract import summary
from core.filters import FilterSpec
from core.io.motfile import write_angles
from core.io.recording import RecordingError, save_recording
from core.tables import SchemaError
from service.assets import DEMO_CLIP
from service.capture.estimators import (
    DEFAULT_ESTIMATOR,
    OFFLINE_ESTIMATOR,
    EstimatorError,
    create_estimator,
    default_estimator,
)
from service.logs import install_redaction, redact_text
from service.server.settings import ENV_PREFIX, Settings, SettingsError, add_arguments, settings_from
from service.source_spec import NO_SOURCE, is_live
from service.store.base import StoreError

COMMANDS = ("serve", "keys", "run", "process")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m service", description="Clinical joint angles from video.")
    sub = p.add_subparsers(dest="command", required=True)
    serve = sub.add_parser("serve", help="the web service (the default command)")
    add_arguments(serve)
    serve.add_argument("--check-config", action="store_true", help="print the settings and exit")
    keys = sub.add_parser("keys", help="API keys in the data directory's store")
    keys.add_argument("action", choices=("create", "list", "revoke"))
    keys.add_argument("key_id", nargs="?", help="with revoke: the key's id")
    keys.add_argument("--role", choices=("admin", "clinician", "device"), default="clinician")
    keys.add_argument("--name", default="", help="what the key is for (e.g. 'kiosk 2', 'Dr A')")
    keys.add_argument("--data-dir", type=Path, help="default: JOINTANGLES_DATA_DIR or ./data")
    keys.add_argument("--database", help="the server's --database (postgresql://...); default: "
                                         "JOINTANGLES_DATABASE, else SQLite in the data directory")
    keys.add_argument("--subject-key-file", type=Path,
                      help="the server's --subject-key-file; default: JOINTANGLES_SUBJECT_KEY_FILE")
    keys.add_argument("--redis", help="with revoke: the replicas' --redis, told at once (default: "
                                      "JOINTANGLES_REDIS; without it, servers see it within 0.5 s on "
                                      "sockets and 5 s on REST)")
    keys.add_argument("--redis-prefix", help="the replicas' --redis-prefix (default: "
                                             "JOINTANGLES_REDIS_PREFIX or jointangles:)")
    run = sub.add_parser("run", help="live: worker process -> ring -> angles on the console")
    run.add_argument("--source", default="demo", type=_console_source,
                     help="'demo' (bundled clip), a camera index or /dev/video*, a file, an rtsp/http "
                          "URL, or replay:REC.npz (default: demo)")
    run.add_argument("--estimator", default=DEFAULT_ESTIMATOR,
                     help="'mediapipe' (default: full model + body-model fit, CPU), "
                          "'mediapipe:lite|full|heavy[:rig]' or 'onnx:MANIFEST.json'")
    run.add_argument("--no-loop", action="store_true", help="stop at the end of a file or replay")
    run.add_argument("--table", help="calibration table of a replay (default: the recording's)")
    run.add_argument("--seconds", type=float, help="stop after this many seconds (default: Ctrl-C)")
    proc = sub.add_parser("process", help="a whole video file -> angles (.mot/.csv), no dropping")
    proc.add_argument("video", type=Path, help=f"video file (the bundled demo: {DEMO_CLIP})")
    proc.add_argument("--out", type=Path, required=True, help="angles: .mot (OpenSim) or .csv")
    proc.add_argument("--keypoints", type=Path, help="also write the raw estimator output (.npz recording)")
    proc.add_argument("--estimator",
                      help=f"default '{OFFLINE_ESTIMATOR}' offline (both models, one body-model fit on "
                           f"their mean image landmarks), '{DEFAULT_ESTIMATOR}' with --mode live (full "
                           "model + fit); 'mediapipe:lite|full|heavy[:rig]' or 'onnx:MANIFEST.json'")
    proc.add_argument("--mode", choices=("offline", "live"), default="offline",
                      help="the body-model fit over the whole recording (default) or causal, as live")
    proc.add_argument("--table", help="calibration table (default: the estimator's own)")
    proc.add_argument("--filter", choices=("butterworth", "one_euro", "none"), default="butterworth")
    proc.add_argument("--cutoff-hz", "--cutoff", dest="cutoff", type=float, default=6.0,
                      help="Butterworth cut-off in Hz (default 6)")
    proc.add_argument("--max-frames", type=int, help="stop after this many frames")
    proc.add_argument("--quiet", action="store_true", help="print nothing on success")
    return p


def _process(args: argparse.Namespace) -> None:
    from service.cli.process import process_file  # keeps `--help` fast

    if args.out.suffix.lower() not in (".mot", ".sto", ".csv"):
        raise ValueError(f"--out: expected a .mot or .csv file name, got {args.out.name!r}")
    estimator = create_estimator(args.estimator or default_estimator(args.mode))
    try:
        result = process_file(args.video, estimator, table=args.table, max_frames=args.max_frames,
                              filter=FilterSpec(kind=args.filter, cutoff_hz=args.cutoff), mode=args.mode)
    finally:
        estimator.close()
    series = result.series
    write_angles(args.out, series.t, series.angles, [c.name for c in series.channels])
    if args.keypoints is not None:
        save_recording(args.keypoints, result.recording, float32=True)
    if not args.quiet:
        print(summary(result.table, result.recording, series, args.out))
        print(f"{result.frames} frames in {result.seconds:.1f} s "
              f"({result.frames / result.seconds:.1f} frames/s), person found in {result.valid}")
        if args.keypoints is not None:
            print(f"raw estimator output -> {args.keypoints}")


def _console_source(spec: str) -> str:
    """``run --source``: any worker source but ``push``, which only ``/ws/camera`` connections feed."""
    if spec.strip() == NO_SOURCE:
        raise argparse.ArgumentTypeError("'none' (no source) is for `serve` as an API-only replica; "
                                         "`run` needs a source to show")
    if spec.strip() == "push":
        raise argparse.ArgumentTypeError("'push' frames come only from a browser on /ws/camera (each "
                                         "connection gets its own worker in `serve`); nothing feeds it here")
    return spec


def _run(args: argparse.Namespace) -> None:
    from service.capture.worker import WorkerConfig
    from service.cli.console import run_console

    config = WorkerConfig(source=args.source, estimator=args.estimator, loop=not args.no_loop,
                          table=args.table)
    print(f"worker: {config.describe()}; Ctrl-C stops", flush=True)
    frames = run_console(config, seconds=args.seconds, out=lambda line: print(line, flush=True))
    print(f"{frames} frames read from the ring")


def _source(settings: Settings) -> str:
    """``auto``: the local camera 0 if it opens and gives a frame, else the bundled demo clip."""
    if settings.source != "auto":
        return settings.source
    from service.capture.sources import probe_camera

    why_not = probe_camera(0)  # OpenCV's own warnings silenced: this line says it once
    if why_not is None:
        return "0"
    print(f"no local camera (camera 0: {why_not}): serving the bundled demo clip", flush=True)
    return "demo"


def _serve(args: argparse.Namespace) -> None:
    import uvicorn

    from service.capture.worker import WorkerConfig
    from service.server.app import create_app
    from service.store.backends import open_store

    settings = settings_from(args)
    if args.check_config:
        print(settings.describe())
        return
    source = _source(settings)
    live = is_live(source)  # a file, the demo or a replay loops; a camera or a stream does not
    config = WorkerConfig(source=source, estimator=settings.estimator, table=settings.table,
                          loop=not live)
    what = "no source (an API-only replica)" if source == NO_SOURCE else config.describe()
    started = f"jointangles: {what}; http://{settings.host}:{settings.port}/"
    print(redact_text(started), flush=True)  # a source URL's password never reaches the console
    if settings.preview:
        print("preview on: clinician/admin pages may watch the camera (GET /api/preview.mjpg)", flush=True)
    store = open_store(data_dir=settings.data_dir, database=settings.database,
                       subject_key_file=settings.subject_key_file)
    try:
        _first_key(store, settings)
        app = create_app(settings=settings, store=store, source=config)
        server = uvicorn.Server(uvicorn.Config(
            app, log_level=settings.log_level, ws_per_message_deflate=False, ws_max_size=1 << 20,
            ws_ping_interval=10.0, ws_ping_timeout=10.0, timeout_graceful_shutdown=5))
        _log_without_secrets()  # after uvicorn.Config, which (re)configures uvicorn's loggers
        server.run(sockets=[_listen(settings.host, settings.port)])
    finally:
        store.close()


def _log_without_secrets() -> None:
    """Every log line through ``service.logs.RedactingFilter``: the app's (root, which gets a
    stderr handler for warnings if it has none) and uvicorn's, its access log included."""
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s:     %(name)s: %(message)s"))
        root.addHandler(handler)
    install_redaction()


#: Where the first start writes the first admin key (owner-only), inside the data directory.
FIRST_KEY_FILENAME = "first-admin-key.txt"


def _first_key(store: object, settings: Settings) -> None:
    """On a fresh data directory (no keys at all), make one admin key and write it to
    ``<data dir>/first-admin-key.txt`` (mode 0600); print the file's path, never the key (stdout
    ends up in journald and CI logs)."""
    from service.store import Role, SqliteStore
    from service.store.postgres import PostgresStore

    assert isinstance(store, SqliteStore | PostgresStore)
    if settings.no_auth or store.list_api_keys():
        return
    record, key = store.create_api_key(name="first admin (created at first start)", role=Role.ADMIN)
    path = Path(store.data_dir) / FIRST_KEY_FILENAME
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        os.fchmod(f.fileno(), 0o600)  # also when an older file was there
        f.write(key + "\n")
    print(f"No API keys existed in {settings.data_dir}: created admin key {record.id}, written to\n"
          f"    {path}\n"
          f"(owner-only). Keep it somewhere safe and delete the file; make per-person keys on the admin\n"
          f"page ({_admin_url(settings)}, with that key) or with\n"
          f"    {keys_command(settings)}", flush=True)


def _admin_url(settings: Settings) -> str:
    """The admin page's address: under the public URL where one is set, else the bound one."""
    if settings.public_url:
        return settings.public_url.rstrip("/") + "/admin"
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    return f"http://{host}:{settings.port}/admin"


def keys_command(settings: Settings, *, role: str = "clinician") -> str:
    """The ``keys create`` command line that reaches this server's store: its ``--data-dir``
    (absolute, so any working directory will do) and ``--database`` where the settings have one
    (a password in it masked: this goes to the console); without them the command would make keys
    in ``./data``, which the server never reads."""
    import shlex

    words = ["python", "-m", "service", "keys", "create", "--role", role, "--name", "NAME",
             "--data-dir", str(Path(settings.data_dir).resolve())]
    database = getattr(settings, "database", None)
    if database:
        words += ["--database", str(database)]
    if settings.subject_key_file is not None:
        words += ["--subject-key-file", str(Path(settings.subject_key_file).resolve())]
    return redact_text(shlex.join(words))


#: Kernel send buffer of each connection (accepted sockets inherit it from the listener). Angle
#: frames are ~250 bytes: a small buffer costs no throughput, and a client that stopped reading
#: then blocks the server's sends (and is closed with 1013) within seconds instead of minutes.
SEND_BUFFER_BYTES = 32 * 1024


def _listen(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
    sock.bind((host, port))
    return sock


def _keys(args: argparse.Namespace) -> None:
    from service.store import Role
    from service.store.backends import open_store

    # only the data directory and the database: the other settings (a container's host 0.0.0.0
    # without a public URL, say) are the server's business, not the key command's
    data_dir = args.data_dir or Path(os.environ.get(f"{ENV_PREFIX}DATA_DIR", str(Settings().data_dir)))
    database = args.database or os.environ.get(f"{ENV_PREFIX}DATABASE", "").strip() or None
    key_file = args.subject_key_file or os.environ.get(f"{ENV_PREFIX}SUBJECT_KEY_FILE", "").strip() or None
    store = open_store(data_dir=data_dir, database=database, subject_key_file=key_file)
    try:
        if args.action == "create":
            record, key = store.create_api_key(name=args.name, role=Role(args.role))
            print(f"{record.role.value} key {record.id} ({record.name or 'unnamed'}); it is shown once:")
            print(key)
        elif args.action == "list":
            for k in store.list_api_keys():
                state = "active" if k.active else "revoked"
                print(f"{k.id}\t{k.role.value}\t{state}\t{k.name}")
        else:
            if not args.key_id:
                raise ValueError("keys revoke: give the key's id (see 'keys list')")
            print(f"revoked {store.revoke_api_key(args.key_id).id}")
            _announce_revocation(args, args.key_id)
    finally:
        store.close()


def _announce_revocation(args: argparse.Namespace, key_id: str) -> None:
    """Tell the replicas on ``--redis`` that ``key_id`` was revoked (docs/scaling.md)."""
    url = args.redis or os.environ.get(f"{ENV_PREFIX}REDIS", "").strip()
    if not url:
        return
    from redis import RedisError

    from service.server.bus.revocations import announce
    from service.server.grants import Revocation

    prefix = args.redis_prefix or os.environ.get(f"{ENV_PREFIX}REDIS_PREFIX", "").strip() or "jointangles:"
    try:
        told = announce(url, prefix, Revocation("key", key_id))
    except (OSError, RedisError) as exc:
        print(f"warning: Redis did not answer ({type(exc).__name__}); the servers close the key's sockets "
              f"within 0.5 s and refuse it on REST within 5 s", file=sys.stderr)
        return
    print(f"told {told} replica(s)")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0] not in COMMANDS and argv[0] not in ("-h", "--help")):
        argv = ["serve", *argv]  # `python -m service [--flags]` serves
    args = parser().parse_args(argv)
    try:
        if args.command == "serve":
            _serve(args)
        elif args.command == "keys":
            _keys(args)
        elif args.command == "process":
            _process(args)
        elif args.command == "run":
            _run(args)
    except (SchemaError, RecordingError, EstimatorError, SettingsError, StoreError, ValueError,
            OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
