"""API keys: generation, hashing, lookup, bootstrap from the environment, revocation.

A key's secret is ``bt_<prefix>_<secret>``: ``prefix`` (8 hex digits) is stored in clear so that
people can tell keys apart in listings and logs; ``secret`` carries 256 bits from ``secrets``.
Only ``sha256(whole token)`` is stored. A fast hash is right here (unlike for passwords): the
token has 256 bits of entropy, so brute force on a leaked hash is hopeless, and a per-request
KDF would cost milliseconds on every API call. Lookup is by hash (unique index), then the stored
and computed hashes are compared with :func:`hmac.compare_digest`.

Bootstrap tokens (``BADGETRACK_OPERATOR_TOKEN`` etc.) are arbitrary strings chosen by the
operator; they are stored the same way, under a reserved name per role (``bootstrap:<role>``),
so that changing the environment variable revokes the previous bootstrap key of that role. Their
``prefix`` is empty: a chosen secret has no public part (a short one would be shown whole).

Facilities: operator keys have none; so has a *deployment* ingest key (the bootstrap
``BADGETRACK_INGEST_TOKEN``, or one an operator makes without a facility), which is the
deployment's network-server integration and delivers to any facility by the application
mapping. Every other key, an ingest key made by a facility's admin included, has one facility.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import ApiKey, Facility

log = logging.getLogger(__name__)

ROLES: tuple[str, ...] = ("operator", "admin", "manager", "ingest")
BOOTSTRAP_NAME_PREFIX = "bootstrap:"
_PREFIX_HEX_DIGITS = 8
_SECRET_BYTES = 32


class InvalidKeyRequest(ValueError):
    """A key cannot be created as asked (bad role, facility missing or not allowed)."""


def hash_token(token: str) -> str:
    """Hex sha256 of the whole token as presented in ``Authorization: Bearer``."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def display_prefix(token: str) -> str:
    """The part of a generated token that may be shown: ``bt_<prefix>``."""
    return token[: 3 + _PREFIX_HEX_DIGITS]


def shown_prefix(key: ApiKey) -> str | None:
    """What listings show of a key's secret: the prefix of a generated key, nothing of a bootstrap
    secret (rows stored before bootstrap prefixes were emptied still hold its first characters)."""
    if key.name.startswith(BOOTSTRAP_NAME_PREFIX) or not key.prefix.startswith("bt_"):
        return None
    return key.prefix


def generate_token() -> str:
    prefix = secrets.token_hex(_PREFIX_HEX_DIGITS // 2)
    return f"bt_{prefix}_{secrets.token_urlsafe(_SECRET_BYTES)}"


@dataclass(frozen=True, slots=True)
class CreatedKey:
    """A freshly created key; ``token`` is the only time the secret exists in clear."""

    key: ApiKey
    token: str


def _now() -> datetime:
    return datetime.now(UTC)


def find_active_key(session: Session, token: str) -> ApiKey | None:
    """The non-revoked key whose secret is ``token``, else None (constant-time final compare)."""
    if not token:
        return None
    digest = hash_token(token)
    key = session.scalars(select(ApiKey).where(ApiKey.secret_hash == digest)).first()
    if key is None or not hmac.compare_digest(key.secret_hash, digest):
        return None
    if key.revoked_at is not None:
        return None
    return key


def create_key(session: Session, *, role: str, facility_id: int | None, name: str) -> CreatedKey:
    """Create a key (not committed). Operators have no facility; an ingest key without one is a
    deployment ingest key (only operators may make it: the callers check); other roles have one."""
    if role not in ROLES:
        raise InvalidKeyRequest(f"unknown role {role!r}; one of {', '.join(ROLES)}")
    if role == "operator" and facility_id is not None:
        raise InvalidKeyRequest("operator keys belong to no facility")
    if facility_id is None and role not in ("operator", "ingest"):
        raise InvalidKeyRequest(f"a {role} key needs a facility")
    if facility_id is not None:
        if session.get(Facility, facility_id) is None:
            raise InvalidKeyRequest(f"facility {facility_id} does not exist")
    if name.startswith(BOOTSTRAP_NAME_PREFIX):
        raise InvalidKeyRequest(f"key names starting with {BOOTSTRAP_NAME_PREFIX!r} are reserved")
    token = generate_token()
    key = ApiKey(
        facility_id=facility_id,
        role=role,
        name=name,
        prefix=display_prefix(token),
        secret_hash=hash_token(token),
        created_at=_now(),
    )
    session.add(key)
    session.flush()
    log.info("api key created", extra={"key_id": key.id, "role": role, "facility_id": facility_id})
    return CreatedKey(key=key, token=token)


def revoke_key(key: ApiKey) -> ApiKey:
    """Mark ``key`` revoked (idempotent; not committed). Revoked keys stay listed for the audit."""
    if key.revoked_at is None:
        key.revoked_at = _now()
        log.info("api key revoked", extra={"key_id": key.id, "role": key.role})
    return key


def list_keys(session: Session, facility_id: int | None = None, *, all_facilities: bool = False) -> list[ApiKey]:
    """Keys of one facility (``facility_id``), or of every facility and operators (``all_facilities``)."""
    query = select(ApiKey).order_by(ApiKey.id)
    if not all_facilities:
        query = query.where(ApiKey.facility_id == facility_id)
    return list(session.scalars(query))


def ensure_bootstrap_key(session: Session, *, role: str, token: str, facility_id: int | None) -> ApiKey:
    """Make the key whose secret is ``token`` exist, active, with ``role`` (idempotent; not committed).

    Other ``bootstrap:<role>`` keys (an earlier value of the variable) are revoked, so that rotating
    the environment variable and restarting retires the old secret.
    """
    if role not in ROLES:
        raise InvalidKeyRequest(f"unknown role {role!r}")
    name = f"{BOOTSTRAP_NAME_PREFIX}{role}"
    digest = hash_token(token)
    key = session.scalars(select(ApiKey).where(ApiKey.secret_hash == digest)).first()
    if key is None:
        key = ApiKey(
            facility_id=facility_id,
            role=role,
            name=name,
            prefix="",
            secret_hash=digest,
            created_at=_now(),
        )
        session.add(key)
        log.info("bootstrap key created", extra={"role": role, "facility_id": facility_id})
    else:
        # The environment is authoritative for its own secret: same role, facility, active.
        key.role = role
        key.facility_id = facility_id
        key.name = name
        key.prefix = ""
        key.revoked_at = None
    session.flush()
    stale = session.scalars(
        select(ApiKey).where(ApiKey.name == name, ApiKey.id != key.id, ApiKey.revoked_at.is_(None))
    )
    for old in stale:
        revoke_key(old)
    return key
