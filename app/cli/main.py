"""The ``badgetrack`` command line: serve, migrate, demo, mqtt, reprocess, keys, simulate.

Each sub-command is a thin shell around a library call, so that everything it does is also
reachable (and tested) from Python. Logging is configured here, once, as ``key=value`` lines
(one event per line, greppable, and parsed as-is by Loki/Vector/journald tooling); library
modules only ever call ``logging.getLogger(__name__)``.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from typing import Any, TextIO

import uvicorn

from app.common.time import as_utc
from app.settings import Settings, get_settings

log = logging.getLogger(__name__)

# Attributes every LogRecord has; anything else on a record came in through ``extra=`` and is
# printed as a key=value field of its own.
_STANDARD_RECORD_ATTRS = frozenset(
    vars(logging.LogRecord("", 0, "", 0, "", (), None)).keys()
    | {"message", "asctime", "taskName", "color_message"}  # uvicorn's ANSI-coloured duplicate
)


def _format_value(value: object) -> str:
    text = str(value)
    if text == "" or any(ch in text for ch in ' "=\n\t'):
        return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return text


class KeyValueFormatter(logging.Formatter):
    """``ts=... level=... logger=... msg="..." key=value ...`` (logfmt)."""

    def format(self, record: logging.LogRecord) -> str:
        timestamp = datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds")
        fields: list[tuple[str, object]] = [
            ("ts", timestamp.replace("+00:00", "Z")),
            ("level", record.levelname),
            ("logger", record.name),
            ("msg", record.getMessage()),
        ]
        fields.extend(
            (key, value) for key, value in vars(record).items() if key not in _STANDARD_RECORD_ATTRS
        )
        if record.exc_info:
            fields.append(("exc", self.formatException(record.exc_info)))
        return " ".join(f"{key}={_format_value(value)}" for key, value in fields)


# The packages whose loggers follow BADGETRACK_LOG_LEVEL; every other library stays at WARNING
# (numba alone writes megabytes at DEBUG while compiling), the server's own lines at INFO or above.
OUR_LOGGERS = ("app", "ingest", "fusion", "bench")
SERVER_LOGGERS = ("uvicorn", "alembic")


def configure_logging(level: str, stream: TextIO | None = None) -> None:
    """Route every logger (ours, uvicorn's, alembic's) through one key=value handler on stderr,
    tokens redacted (app/common/redact.py)."""
    from app.common.redact import RedactingFilter

    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(KeyValueFormatter())
    handler.addFilter(RedactingFilter())
    root = logging.getLogger()
    for existing in list(root.handlers):
        root.removeHandler(existing)
    root.addHandler(handler)
    chosen = logging.getLevelName(level.upper())
    root.setLevel(max(chosen, logging.WARNING))
    for name in OUR_LOGGERS:
        logging.getLogger(name).setLevel(chosen)
    for name in SERVER_LOGGERS:
        logging.getLogger(name).setLevel(max(chosen, logging.INFO))
    # uvicorn and alembic install handlers of their own when asked to; we pass log_config=None to
    # uvicorn and make sure theirs propagate to ours instead of printing twice.
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "alembic"):
        named = logging.getLogger(name)
        named.handlers.clear()
        named.propagate = True
    # One line per plugin alembic loads, and one per HTTP request the demo and the downlink
    # sender make: noise at INFO.
    for name in ("alembic.runtime.plugins", "httpx", "httpcore"):
        logging.getLogger(name).setLevel(logging.WARNING)


class UsageError(Exception):
    """An option value the parser could not check; reported in one line, exit status 2."""


# --------------------------------------------------------------------------- sub-commands


def _cmd_migrate(args: argparse.Namespace, settings: Settings) -> int:
    from app.db.migrate import upgrade

    upgrade(settings.database_url)
    return 0


def _cmd_serve(args: argparse.Namespace, settings: Settings) -> int:
    from app.api.app import create_app
    from app.cli.metrics import multiprocess_directory
    from app.cli.server import GRACEFUL_SHUTDOWN_S, run_server
    from app.cli.supervisor import WORKER_EXIT_S, Supervisor
    from app.db.migrate import upgrade

    if args.workers < 1:
        raise UsageError("--workers must be at least 1")
    upgrade(settings.database_url)  # once, before any worker starts
    if args.workers == 1:
        run_server(create_app(settings), drain_s=settings.shutdown_drain_s, host=args.host, port=args.port)
        return 0
    if not settings.redis_url:
        log.warning("several workers without BADGETRACK_REDIS_URL: each worker's live stream carries "
                    "only the uplinks that worker ingested", extra={"workers": args.workers})
    # Each worker process builds its own app from the environment (serve_worker below); the log
    # level chosen here reaches them through it.
    os.environ["BADGETRACK_LOG_LEVEL"] = logging.getLevelName(logging.getLogger("app").level)
    # Bound here once, shared by the workers; each builds its own app (the Config only binds).
    sock = uvicorn.Config("badgetrack", host=args.host, port=args.port, log_config=None).bind_socket()
    stop_timeout_s = settings.shutdown_drain_s + GRACEFUL_SHUTDOWN_S + WORKER_EXIT_S
    with multiprocess_directory():  # /metrics of any worker reports all of them
        return Supervisor(sock, serve_worker, workers=args.workers, stop_timeout_s=stop_timeout_s).run()


def serve_worker(sock: socket.socket) -> None:
    """One worker of ``serve --workers N`` (app/cli/supervisor.py starts it in a fresh
    interpreter): the settings from the environment, our logging, no migrations (the parent
    applied them), the server of a single-worker ``serve`` on the parent's listening socket; it
    exits when the parent dies (app/cli/parent_watch.py)."""
    from uvicorn.config import STARTUP_FAILURE

    from app.api.app import create_app
    from app.cli.parent_watch import exit_with_parent
    from app.cli.server import run_server

    exit_with_parent()
    settings = get_settings()
    configure_logging(settings.log_level)
    try:
        app = create_app(settings)
    except Exception:
        log.exception("worker could not build the app")
        sys.exit(STARTUP_FAILURE)  # the supervisor stops instead of starting it again
    run_server(app, drain_s=settings.shutdown_drain_s, sockets=[sock])


def _cmd_mqtt(args: argparse.Namespace, settings: Settings) -> int:
    from app.cli.mqtt import run_mqtt_service
    from app.db.migrate import upgrade
    from app.notify.mqtt import MqttOptions

    try:
        options = MqttOptions.from_url(
            args.url or settings.mqtt_url or "mqtt://127.0.0.1:1883",
            username=args.username or settings.mqtt_username,
            password=args.password or settings.mqtt_password,
            tls=args.tls,
            client_id=args.client_id,
            workers=args.workers,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    upgrade(settings.database_url)
    metrics_address = (args.metrics_host, args.metrics_port) if args.metrics_port is not None else None
    return run_mqtt_service(settings, options, topics=args.topic or None, metrics_address=metrics_address)


def _cmd_demo(args: argparse.Namespace, settings: Settings) -> int:
    from app.cli.demo import DemoOptions, run_demo

    try:
        options = DemoOptions(
            host=args.host,
            port=args.port,
            badges=args.badges,
            duration_s=args.duration,
            speed=args.speed,
            seed=args.seed,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return run_demo(settings, options)


class ProgressBar:
    """A one-line progress bar on a terminal (carriage-return redraw), plain lines otherwise."""

    def __init__(self, stream: TextIO, label: str, *, width: int = 30) -> None:
        self._stream = stream
        self._label = label
        self._width = width
        self._tty = stream.isatty()
        self._last_draw = 0.0
        self._started = time.monotonic()

    def update(self, done: int, total: int | None) -> None:
        now = time.monotonic()
        finished = total is not None and done >= total
        if not finished and now - self._last_draw < (0.1 if self._tty else 5.0):
            return
        self._last_draw = now
        elapsed_s = now - self._started
        if total:
            fraction = min(done / total, 1.0)
            filled = int(round(fraction * self._width))
            bar = "#" * filled + "-" * (self._width - filled)
            text = f"{self._label} [{bar}] {done}/{total} {fraction:4.0%} {elapsed_s:.0f}s"
        else:
            text = f"{self._label} {done} {elapsed_s:.0f}s"
        if self._tty:
            self._stream.write("\r" + text)
        else:
            self._stream.write(text + "\n")
        self._stream.flush()

    def close(self) -> None:
        if self._tty:
            self._stream.write("\n")
            self._stream.flush()


def _parse_since(text: str) -> datetime:
    """RFC 3339 / ISO 8601; a naive time is taken as UTC (what every API time in badgetrack is)."""
    try:
        value = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not an RFC 3339 time: {text!r}") from exc
    return as_utc(value)


def _cmd_reprocess(args: argparse.Namespace, settings: Settings) -> int:
    from app.db.engine import make_engine, make_session_factory
    from app.db.migrate import upgrade
    from app.pipeline.reprocess import UnknownBadgeError, reprocess

    upgrade(settings.database_url)
    engine = make_engine(settings.database_url)
    bar = ProgressBar(sys.stderr, "reprocess")
    try:
        report = reprocess(
            make_session_factory(engine),
            badge=args.badge,
            since=args.since,
            progress=bar.update,
        )
    except UnknownBadgeError as exc:
        bar.close()
        sys.stderr.write(f"badgetrack reprocess: {exc}\n")
        return 2
    finally:
        engine.dispose()
    bar.close()
    log.info(
        "reprocess finished",
        extra={
            "badges": report.badges,
            "uplinks": report.uplinks,
            "late_included": report.late_included,
            "decode_errors": report.decode_errors,
            "duration_s": round(report.duration_s, 3),
        },
    )
    return 0


# --------------------------------------------------------------------------- parser




def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="badgetrack",
        description="Smart Badge backend: LoRaWAN ingestion, per-badge EKF tracks, REST/WebSocket API.",
    )
    parser.add_argument("--log-level", help="overrides BADGETRACK_LOG_LEVEL (DEBUG, INFO, ...)")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    serve = commands.add_parser("serve", help="apply pending migrations, then run the HTTP server")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--workers", type=int, default=1,
                       help="worker processes on the port (default 1; several need BADGETRACK_REDIS_URL for the "
                            "live stream to carry every worker's uplinks)")
    serve.set_defaults(handler=_cmd_serve)

    migrate = commands.add_parser("migrate", help="create or upgrade the database schema")
    migrate.set_defaults(handler=_cmd_migrate)

    demo = commands.add_parser("demo", help="server + simulated fleet posting real webhooks")
    demo.add_argument("--host", default="127.0.0.1")
    demo.add_argument("--port", type=int, default=8000)
    demo.add_argument("--badges", type=int, default=8, help="number of simulated badges (default 8)")
    demo.add_argument(
        "--duration", type=float, default=2 * 3600.0, help="badge-time length of each walk, seconds"
    )
    demo.add_argument("--speed", type=float, default=1.0, help="badge seconds per wall-clock second")
    demo.add_argument("--seed", type=int, default=0, help="first simulator seed")
    demo.set_defaults(handler=_cmd_demo)

    mqtt = commands.add_parser("mqtt", help="ingest ChirpStack / The Things Stack MQTT uplinks")
    mqtt.add_argument(
        "--url", help="mqtt://host:port or mqtts:// (default: BADGETRACK_MQTT_URL, else mqtt://127.0.0.1:1883)"
    )
    mqtt.add_argument("--username")
    mqtt.add_argument("--password")
    mqtt.add_argument("--tls", action="store_true", help="TLS with the system CA store")
    mqtt.add_argument("--client-id", default="badgetrack-ingest", help="persistent-session client id")
    mqtt.add_argument("--workers", type=int, default=4, help="pipeline worker threads")
    mqtt.add_argument(
        "--topic",
        action="append",
        help="subscription filter (repeatable); default: ChirpStack and The Things Stack events",
    )
    mqtt.add_argument("--metrics-port", type=int, help="serve GET /metrics on this port (default: not served)")
    mqtt.add_argument("--metrics-host", default="127.0.0.1", help="address of the metrics port (default 127.0.0.1)")
    mqtt.set_defaults(handler=_cmd_mqtt)

    reprocess = commands.add_parser("reprocess", help="recompute stored tracks from the raw archive")
    reprocess.add_argument("--badge", help="DevEUI of one badge (default: all)")
    reprocess.add_argument("--since", type=_parse_since, help="only uplinks from this time on (RFC 3339)")
    reprocess.set_defaults(handler=_cmd_reprocess)

    from app.cli import archive as archive_cli
    from app.cli import keys as keys_cli
    from app.cli import simulate as simulate_cli

    keys_cli.register(commands)
    archive_cli.register(commands, ProgressBar, _parse_since)
    simulate_cli.register(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pydantic import ValidationError
    from sqlalchemy.exc import OperationalError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        settings = get_settings()
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}" for e in exc.errors())
        sys.stderr.write(f"badgetrack: invalid configuration: {problems}\n")
        return 2
    level = (args.log_level or settings.log_level).upper()
    if level not in _LOG_LEVELS:
        sys.stderr.write(f"badgetrack: unknown log level {level!r} (one of {', '.join(_LOG_LEVELS)})\n")
        return 2
    configure_logging(level)
    handler: Any = getattr(args, "handler", None) or getattr(args, "func", None)
    if handler is None:
        parser.error(f"{args.command}: nothing to run")
    try:
        result = handler(args, settings) if _takes_settings(handler) else handler(args)
    except KeyboardInterrupt:
        return 130
    except OperationalError as exc:
        # The usual first-run problem (server down, wrong host or password): say so, no traceback.
        sys.stderr.write(f"badgetrack: cannot use the database: {str(exc.orig or exc).strip()}\n")
        return 1
    except UsageError as exc:
        sys.stderr.write(f"badgetrack {args.command}: {exc}\n")
        return 2
    return int(result or 0)


_LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def _takes_settings(handler: Callable[..., Any]) -> bool:
    """``keys_cli`` handlers may take ``(args)`` or ``(args, settings)``: call what they accept."""
    import inspect

    try:
        parameters = inspect.signature(handler).parameters
    except (TypeError, ValueError):
        return True
    return len(parameters) >= 2


if __name__ == "__main__":
    sys.exit(main())
