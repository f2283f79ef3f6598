"""``badgetrack archive export`` / ``import``: the raw archive as NDJSON (``app.tracks.backup``),
with progress on stderr; ``badgetrack reprocess`` afterwards rebuilds the tracks from it."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from contextlib import ExitStack
from datetime import datetime
from typing import Any, Protocol, TextIO

from app.settings import Settings

log = logging.getLogger(__name__)


class Bar(Protocol):
    def update(self, done: int, total: int | None) -> None: ...

    def close(self) -> None: ...


BarFactory = Callable[[TextIO, str], Bar]


def register(commands: Any, bar: BarFactory, parse_time: Callable[[str], datetime]) -> None:
    """The ``archive`` sub-commands; ``bar`` draws the progress, ``parse_time`` reads RFC 3339."""
    archive = commands.add_parser("archive", help="export or import the raw uplink archive (NDJSON backup)")
    actions = archive.add_subparsers(dest="archive_command", metavar="ACTION", required=True)

    export = actions.add_parser("export", help="write facilities, badges and raw uplinks as NDJSON")
    export.add_argument("--facility", help="name of one facility (default: all)")
    export.add_argument("--since", type=parse_time, help="uplinks received at or after this time (RFC 3339)")
    export.add_argument("--until", type=parse_time, help="uplinks received before this time (RFC 3339)")
    export.add_argument("--output", "-o", help="file to write (default: standard output)")
    export.set_defaults(handler=lambda args, settings: _export(args, settings, bar))

    load = actions.add_parser("import", help="store an export in DATABASE_URL (then run badgetrack reprocess)")
    load.add_argument("input", nargs="?", help="export file (default: standard input)")
    load.set_defaults(handler=lambda args, settings: _import(args, settings, bar))


def _export(args: argparse.Namespace, settings: Settings, bar: BarFactory) -> int:
    from app.db.engine import make_engine
    from app.db.migrate import upgrade
    from app.tracks.backup import ArchiveRange, export_archive

    upgrade(settings.database_url)
    engine = make_engine(settings.database_url)
    progress = bar(sys.stderr, "archive export")
    with ExitStack() as stack:
        out = stack.enter_context(open(args.output, "w", encoding="utf-8")) if args.output else sys.stdout
        count = export_archive(engine, out, ArchiveRange(args.facility, args.since, args.until), progress.update)
    progress.close()
    engine.dispose()
    log.info("archive exported", extra={"uplinks": count, "output": args.output or "-"})
    return 0


def _import(args: argparse.Namespace, settings: Settings, bar: BarFactory) -> int:
    from app.db.engine import make_engine
    from app.db.migrate import upgrade
    from app.tracks.backup import ArchiveFormatError, import_archive

    upgrade(settings.database_url)
    engine = make_engine(settings.database_url)
    progress = bar(sys.stderr, "archive import")
    try:
        with ExitStack() as stack:
            source = stack.enter_context(open(args.input, encoding="utf-8")) if args.input else sys.stdin
            report = import_archive(engine, source, progress.update)
    except ArchiveFormatError as error:
        progress.close()
        sys.stderr.write(f"badgetrack archive import: {error}\n")
        return 2
    finally:
        engine.dispose()
    progress.close()
    log.info("archive imported", extra={"facilities": report.facilities, "badges": report.badges,
                                        "uplinks": report.uplinks, "duplicates": report.duplicates})
    return 0
