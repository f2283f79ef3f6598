"""Schemathesis over the ingest webhooks with the ingest key (the API-wide fuzz test uses admin
and operator keys, which the ingest routes refuse with 403 before reading a body)."""

from __future__ import annotations

import os
from typing import Any

import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from tests.e2e.conftest import Server

MAX_EXAMPLES = int(os.environ.get("BADGETRACK_FUZZ_EXAMPLES", "40"))


def test_ingest_webhooks_answer_documented_4xx_never_5xx(server: Server) -> None:
    schema = schemathesis.openapi.from_url(f"{server.base_url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    ingest = [op for op in operations if op.path.startswith("/api/v1/ingest/")]
    assert {op.path for op in ingest} == {"/api/v1/ingest/ttn", "/api/v1/ingest/chirpstack"}
    failures = []
    for operation in ingest:

        @settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(case=operation.as_strategy())
        def check(case: Any) -> None:
            # Random JSON objects are rarely TTS/ChirpStack messages: a 4xx with a reason is the
            # promise for them, so "schema-valid request rejected" is not a failure here.
            case.call_and_validate(
                base_url=server.base_url,
                headers={"Authorization": f"Bearer {server.ingest_token}"},
                excluded_checks=[positive_data_acceptance],
            )

        try:
            check()
        except (Exception, BaseExceptionGroup) as error:  # noqa: BLE001 - report every operation
            failures.append(f"{operation.method.upper()} {operation.path}: {str(error)[:1500]}")
    assert not failures, "\n\n".join(failures)
