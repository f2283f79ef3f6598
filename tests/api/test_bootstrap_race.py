"""Two ``serve --workers N`` processes bootstrapping one fresh SQLite database at once (the default
facility, the bootstrap keys): the second waits for the first's writer lock instead of failing
its startup with "database is locked" (seen as a worker that could not start)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from app.api.app import bootstrap, create_app
from app.db.engine import make_engine, make_session_factory, writer_engine
from app.db.migrate import upgrade
from app.pipeline.facilities import ensure_default_facility
from tests.e2e.conftest import make_settings


def test_a_bootstrap_waits_for_another_process_bootstrapping_the_same_sqlite_database(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'race.db'}"
    upgrade(url)
    settings = make_settings(url)
    app = create_app(settings)
    other = make_engine(url)  # the other worker's
    failures: list[BaseException] = []

    def second_worker() -> None:
        try:
            bootstrap(app)
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            failures.append(exc)

    try:
        with make_session_factory(writer_engine(other))() as session:
            first = ensure_default_facility(session, settings)  # written, not yet committed
            thread = threading.Thread(target=second_worker)
            thread.start()
            time.sleep(0.5)  # the second one reads meanwhile, and would then try to write
            session.commit()
        thread.join(timeout=60)
        assert not thread.is_alive()
        assert failures == []
        assert app.state.default_facility_id == first.id
    finally:
        other.dispose()
        app.state.engine.dispose()
