"""Property-based fuzzing of the live API from its own OpenAPI document (schemathesis).

Every operation gets a bounded number of generated requests (valid per the schema), sent with
an operator key and with a facility admin's key; schemathesis' checks must find no 5xx, no
undocumented status code, no wrong content type and no response violating its schema. A fresh
deployment (one seeded badge) so that generated writes cannot disturb the other tests.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from tests.api.conftest import (
    ADMIN_TOKEN,
    OPERATOR_TOKEN,
    ORIGIN_A,
    make_settings,
    simulated_messages,
)
from tests.conftest import BACKENDS, backend_database
from tests.live_server import live_server

# Bounded for the suite (~5 s per backend); BADGETRACK_FUZZ_EXAMPLES=200 for a deeper run.
MAX_EXAMPLES = int(os.environ.get("BADGETRACK_FUZZ_EXAMPLES", "15"))
# schemathesis' own default is 10 s per request: a generated week-long track of the seeded badge
# took longer once on a loaded machine. The checks are about what the server answers, not how fast.
REQUEST_TIMEOUT_S = 60
# "Schema-valid request rejected": a request can be valid per OpenAPI and still be a bad
# request by rules a JSON schema cannot state (end after start, at most 7 days, a badge that
# exists). Those get a documented 4xx with a message, which is what this API promises.
EXCLUDED_CHECKS = [positive_data_acceptance]
# Fixed path parameters where a generated value could delete what the run itself needs.
FIXED = {("DELETE", "/api/v1/keys/{key_id}"): {"key_id": 999999},
         ("DELETE", "/api/v1/facilities/{facility_id}"): {"facility_id": 999999},
         ("DELETE", "/api/v1/badges/{dev_eui}"): {"dev_eui": "ffffffffffffff01"}}


# Operations run a second time on the seeded badge, so that responses with real data (not only
# 404s for random DevEUIs) are validated against their schemas too.
SEEDED_BADGE = "e0000000000000e1"
ON_SEEDED_BADGE = [("GET", "/api/v1/badges/{dev_eui}"), ("GET", "/api/v1/badges/{dev_eui}/track"),
                   ("PUT", "/api/v1/badges/{dev_eui}")]


@pytest.fixture(scope="module", params=BACKENDS)
def fuzz_target(request: pytest.FixtureRequest) -> Iterator[str]:
    from app.api.app import create_app
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="bt-fuzz-") as tmp:
        with backend_database(request.param, Path(tmp)) as database_url:
            upgrade(database_url)
            app = create_app(make_settings(database_url))
            with live_server(app) as base_url:
                start_s = int(datetime.now(UTC).timestamp()) - 3600
                for message in simulated_messages(SEEDED_BADGE, "app-a", ORIGIN_A, seed=41,
                                                  start_time_s=start_s, duration_s=300.0):
                    app.state.pipeline.ingest(message)
                yield base_url


def _run_operation(operation: Any, base_url: str, token: str, fixed: dict[str, Any] | None = None) -> None:
    fixed = fixed or FIXED.get((operation.method.upper(), operation.path))
    strategy = operation.as_strategy(path_parameters=fixed) if fixed else operation.as_strategy()

    @settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(case=strategy)
    def check(case: Any) -> None:
        case.call_and_validate(
            base_url=base_url, headers={"Authorization": f"Bearer {token}"}, excluded_checks=EXCLUDED_CHECKS,
            timeout=REQUEST_TIMEOUT_S,
        )

    check()


def test_no_server_errors_or_schema_violations(fuzz_target: str) -> None:
    schema = schemathesis.openapi.from_url(f"{fuzz_target}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15
    failures = []
    for token in (OPERATOR_TOKEN, ADMIN_TOKEN):
        for operation in operations:
            try:
                _run_operation(operation, fuzz_target, token)
            except (Exception, BaseExceptionGroup) as error:  # collect all, report together  # noqa: BLE001
                failures.append(f"{operation.method.upper()} {operation.path}: {str(error)[:1500]}")
        for operation in operations:
            if (operation.method.upper(), operation.path) not in ON_SEEDED_BADGE:
                continue
            try:
                _run_operation(operation, fuzz_target, token, fixed={"dev_eui": SEEDED_BADGE})
            except (Exception, BaseExceptionGroup) as error:  # noqa: BLE001
                failures.append(f"{operation.method.upper()} {operation.path} (seeded): {str(error)[:1500]}")
    assert not failures, "\n\n".join(failures)

