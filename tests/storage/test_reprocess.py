"""Reprocessing from the raw archive reproduces the stored tracks, applies config changes, and
puts too-late uplinks in their place."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from sqlalchemy import select

from app.db.models import Uplink
from app.pipeline.reprocess import UnknownBadgeError, reprocess
from fusion.config import FilterConfig
from tests.storage.helpers import badge_row, ingest_all, later, messages, pipeline_for, stored_chunks, walk

A, B = "1100000000000001", "1100000000000002"


def test_reprocess_reproduces_and_applies_a_config_change(database_url: str) -> None:
    sims = {A: walk(60, 600.0), B: walk(61, 400.0)}
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        for dev, sim in sims.items():
            ingest_all(pipeline, messages(sim, dev))
        stored = {dev: stored_chunks(factory, dev) for dev in sims}
        state = {dev: badge_row(factory, dev).filter_state for dev in sims}
        calls: list[tuple[int, int]] = []
        report = reprocess(factory, progress=lambda done, total: calls.append((done, total)))
        assert calls == [(0, 2), (1, 2), (2, 2)]
        assert report.badges == 2 and report.uplinks == sum(len(s.uplinks) for s in sims.values())
        for dev in sims:
            assert stored_chunks(factory, dev) == stored[dev]
            assert badge_row(factory, dev).filter_state == state[dev]

        # A tuning change, applied from a point in time on, for one badge only.
        since_s = sims[A].uplinks[100].end_s
        thesis = FilterConfig(apply_fix_at_own_time=False, step_position_sigma_m=0.08)
        report = reprocess(factory, badge=A.upper(), since=datetime.fromtimestamp(since_s, tz=UTC),
                           config=thesis)
        assert report.badges == 1 and 0 < report.uplinks < len(sims[A].uplinks)
        changed = stored_chunks(factory, A)
        assert len(changed) == len(stored[A])
        before = [row for row in stored[A] if row[1].timestamp() <= since_s]
        assert changed[:len(before)] == before  # the past is untouched
        assert changed[len(before):] != stored[A][len(before):]
        assert stored_chunks(factory, B) == stored[B]
        assert badge_row(factory, A).filter_state != state[A]
        # Going back to the defaults from scratch restores the original track exactly, and the
        # filter state with the noise learnt for the badge (docs/fusion.md): learnt again, from
        # the prior.
        reprocess(factory, badge=A)
        assert stored_chunks(factory, A) == stored[A]
        assert badge_row(factory, A).filter_state == state[A]
        with pytest.raises(UnknownBadgeError):
            reprocess(factory, badge="ffffffffffffffff")


def test_reprocess_includes_uplinks_that_were_too_late(database_url: str) -> None:
    sim = walk(62, 1200.0)
    reference = messages(sim, A)
    items = messages(sim, B)
    with pipeline_for(database_url, BADGETRACK_REPLAY_WINDOW_S=300.0) as (pipeline, factory, _engine):
        ingest_all(pipeline, reference)
        ingest_all(pipeline, items[:120] + items[121:])
        assert pipeline.ingest(later(items[120], 1500.0)).status == "late"
        assert stored_chunks(factory, B) != stored_chunks(factory, A)
        report = reprocess(factory, badge=B)
        assert report.late_included == 1
        assert stored_chunks(factory, B) == stored_chunks(factory, A)
        with factory() as session:
            assert set(session.scalars(select(Uplink.status))) == {"processed"}
