"""Apply the Alembic migrations programmatically (``badgetrack migrate``, ``serve``, ``demo``, tests).

The script directory is found relative to the package (``<repo>/migrations``), so no
``alembic.ini`` is needed at runtime; the root ``alembic.ini`` only serves the ``alembic`` CLI.
"""

from __future__ import annotations

import logging
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine

import app
from app.db.engine import make_engine

log = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(app.__file__).resolve().parents[1] / "migrations"


def alembic_config() -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    return config


def upgrade(database_url: str, revision: str = "head") -> None:
    """Bring the database at ``database_url`` to ``revision`` (default: the newest schema)."""
    engine = make_engine(database_url)
    try:
        upgrade_engine(engine, revision)
    finally:
        engine.dispose()


def upgrade_engine(engine: Engine, revision: str = "head") -> None:
    config = alembic_config()
    with engine.connect() as connection:
        # Handing the connection over (instead of the URL) avoids configparser's %-interpolation of
        # passwords and lets callers reuse their engine.
        config.attributes["connection"] = connection
        command.upgrade(config, revision)
        connection.commit()
    log.info("database migrated", extra={"revision": revision, "url": engine.url.render_as_string()})


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def head_revision() -> str | None:
    return ScriptDirectory.from_config(alembic_config()).get_current_head()
