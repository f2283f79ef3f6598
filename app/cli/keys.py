"""``badgetrack keys create|list|revoke``: API keys from the command line (registered by app.cli.main).

The secret of a created key is printed once, on its own line (stdout), so that scripts can
capture it: ``TOKEN=$(badgetrack keys create --role manager --name dash --quiet)``. Pending
migrations are applied first, like ``serve`` does, so the command works on a fresh database.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, TextIO

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.access.keys import ROLES, InvalidKeyRequest, create_key, list_keys, revoke_key, shown_prefix
from app.db.models import ApiKey, Facility
from app.settings import Settings


def register(subparsers: Any) -> None:
    """Add ``keys`` with its ``create``, ``list``, ``revoke`` sub-commands to ``subparsers``."""
    keys = subparsers.add_parser("keys", help="create, list or revoke API keys")
    commands = keys.add_subparsers(dest="keys_command", metavar="ACTION", required=True)

    create = commands.add_parser("create", help="create a key and print its secret (shown once)")
    create.add_argument("--role", required=True, choices=ROLES)
    create.add_argument(
        "--facility", metavar="NAME", help="facility name (default: the default facility; not for operator)"
    )
    create.add_argument(
        "--all-facilities", action="store_true",
        help="ingest only: a deployment key, delivering to every facility by application mapping",
    )
    create.add_argument("--name", required=True, help="what the key is for, e.g. 'dashboard'")
    create.add_argument("--quiet", action="store_true", help="print only the secret")
    create.set_defaults(handler=_cmd_create)

    listing = commands.add_parser("list", help="list keys (never their secrets)")
    listing.add_argument("--facility", metavar="NAME", help="only this facility's keys")
    listing.add_argument("--operators", action="store_true",
                         help="only keys of no facility (operator keys, deployment ingest keys)")
    listing.set_defaults(handler=_cmd_list)

    revoke = commands.add_parser("revoke", help="revoke a key by id")
    revoke.add_argument("key_id", type=int, metavar="ID")
    revoke.set_defaults(handler=_cmd_revoke)


def _session(settings: Settings) -> Session:
    from app.db.engine import make_engine, make_session_factory
    from app.db.migrate import upgrade

    upgrade(settings.database_url)
    return make_session_factory(make_engine(settings.database_url))()


def _facility(session: Session, name: str | None, settings: Settings) -> Facility | None:
    if name is None:
        from app.pipeline.facilities import ensure_default_facility

        return ensure_default_facility(session, settings)
    return session.scalars(select(Facility).where(Facility.name == name)).first()


def _fail(message: str, err: TextIO) -> int:
    err.write(f"badgetrack keys: {message}\n")
    return 2


def _cmd_create(
    args: argparse.Namespace, settings: Settings, out: TextIO = sys.stdout, err: TextIO = sys.stderr
) -> int:
    with _session(settings) as session:
        facility_id: int | None = None
        if args.all_facilities and (args.role != "ingest" or args.facility is not None):
            return _fail("--all-facilities is for ingest keys, without --facility", err)
        if args.role == "operator":
            if args.facility is not None:
                return _fail("operator keys belong to no facility (drop --facility)", err)
        elif not args.all_facilities:
            facility = _facility(session, args.facility, settings)
            if facility is None:
                return _fail(f"no facility named {args.facility!r}", err)
            facility_id = facility.id
        try:
            created = create_key(session, role=args.role, facility_id=facility_id, name=args.name)
        except InvalidKeyRequest as error:
            return _fail(str(error), err)
        session.commit()
        if args.quiet:
            out.write(created.token + "\n")
        else:
            where = f"facility {args.facility or settings.default_facility_name}" if facility_id else "all facilities"
            out.write(f"created key {created.key.id} ({args.role}, {where}, name {args.name!r})\n")
            out.write("secret (shown once, store it now):\n")
            out.write(created.token + "\n")
    return 0


def _cmd_list(
    args: argparse.Namespace, settings: Settings, out: TextIO = sys.stdout, err: TextIO = sys.stderr
) -> int:
    with _session(settings) as session:
        names = dict(session.execute(select(Facility.id, Facility.name)).all())
        if args.facility is not None:
            facility = _facility(session, args.facility, settings)
            if facility is None:
                return _fail(f"no facility named {args.facility!r}", err)
            keys = list_keys(session, facility.id)
        elif args.operators:
            keys = list_keys(session, None)
        else:
            keys = list_keys(session, all_facilities=True)
        out.write(f"{'ID':>5}  {'ROLE':<8}  {'FACILITY':<20}  {'PREFIX':<12}  {'STATE':<8}  {'LAST USED':<20}  NAME\n")
        for key in keys:
            facility_name = names.get(key.facility_id, "-") if key.facility_id is not None else "*"
            state = "revoked" if key.revoked_at is not None else "active"
            last_used = key.last_used_at.strftime("%Y-%m-%dT%H:%M:%SZ") if key.last_used_at else "never"
            out.write(
                f"{key.id:>5}  {key.role:<8}  {facility_name:<20}  {shown_prefix(key) or '-':<12}  {state:<8}  "
                f"{last_used:<20}  {key.name}\n"
            )
    return 0


def _cmd_revoke(
    args: argparse.Namespace, settings: Settings, out: TextIO = sys.stdout, err: TextIO = sys.stderr
) -> int:
    with _session(settings) as session:
        key = session.get(ApiKey, args.key_id)
        if key is None:
            return _fail(f"no key with id {args.key_id}", err)
        revoke_key(key)
        session.commit()
        out.write(f"revoked key {key.id} ({key.role}, {key.name!r})\n")
    return 0
