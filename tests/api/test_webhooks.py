"""Outgoing alert webhooks: ``/api/v1/subscriptions`` over a real server, deliveries to a real
HTTP receiver on loopback, alerts inserted as rows of the ``alerts`` table (which is how the
alert engine hands them over: the worker reads the table, never the engine).

Each backend gets a deployment of its own (fast poll, loopback in the webhook allow-list, short
gap grace); the SSRF tests run a second app on the same database without the allow-list.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from app.api.app import create_app
from app.db.models import Alert, Badge, Subscription
from app.notify.webhooks.horizon import Horizon
from app.notify.webhooks.worker import WebhookWorker
from tests.api.conftest import ADMIN_TOKEN, OPERATOR_TOKEN, create_key, make_settings, two_facilities
from tests.conftest import BACKENDS, backend_database
from tests.http_recorder import Recorder, recording_server
from tests.live_server import live_server

SUBS = "/api/v1/subscriptions"
SECRET = "s3cret-for-webhook-tests-0123456789"
WAIT_S = 15.0

# ----------------------------------------------------------------------------- receiver


@pytest.fixture
def receiver() -> Iterator[Recorder]:
    """A webhook receiver on loopback (``statuses[path]``: the codes it answers in turn)."""
    with recording_server(error_body=b"receiver says no") as recorder:
        yield recorder


def wait_for(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.05)


# ----------------------------------------------------------------------------- deployment


@dataclass
class Hooks:
    base_url: str
    app: Any
    database_url: str
    facility_a: int
    facility_b: int
    badge_a: int
    badge_b: int
    tokens: dict[str, str]

    def client(self, who: str) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, headers={"Authorization": f"Bearer {self.tokens[who]}"},
                            timeout=30.0)

    def insert_alert(self, type_: str, *, facility: str = "a", details: dict[str, Any] | None = None) -> int:
        """An alert row, committed, as the alert engine's ingest transaction would leave it."""
        facility_id, badge_id = (self.facility_a, self.badge_a) if facility == "a" else (self.facility_b, self.badge_b)
        now = datetime.now(UTC)
        with self.app.state.session_factory() as session:
            alert = Alert(facility_id=facility_id, badge_id=badge_id, type=type_, geofence_id=None,
                          time=now - timedelta(seconds=2), created_at=now, details=details)
            session.add(alert)
            session.commit()
            return alert.id

    def subscription_row(self, subscription_id: int) -> Subscription:
        with self.app.state.session_factory() as session:
            row = session.get(Subscription, subscription_id)
            assert row is not None
            session.expunge(row)
            return row


def _badge(session: Any, dev_eui: str, facility_id: int) -> int:
    badge = Badge(dev_eui=dev_eui, facility_id=facility_id, first_seen_at=datetime.now(UTC))
    session.add(badge)
    session.flush()
    return badge.id


@pytest.fixture(scope="module", params=BACKENDS)
def hooks(request: pytest.FixtureRequest) -> Iterator[Hooks]:
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="bt-hooks-") as tmp:
        with backend_database(request.param, Path(tmp)) as database_url:
            upgrade(database_url)
            settings = make_settings(
                database_url, BADGETRACK_WEBHOOK_ALLOW_NETWORKS="127.0.0.0/8",
                BADGETRACK_WEBHOOK_POLL_INTERVAL_S=0.05, BADGETRACK_WEBHOOK_GAP_GRACE_S=0.5,
                BADGETRACK_WEBHOOK_MAX_BACKOFF_S=0.5, BADGETRACK_WEBHOOK_TIMEOUT_S=3,
            )
            app = create_app(settings)
            with live_server(app) as base_url:
                operator = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"})
                admin_a = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
                facility_a, facility_b = two_facilities(operator, app, "hooks-b")
                tokens = {"operator": OPERATOR_TOKEN, "admin_a": ADMIN_TOKEN}
                tokens["manager_a"] = create_key(admin_a, "manager", "hooks-manager")[1]
                tokens["admin_b"] = create_key(operator, "admin", "hooks-admin-b", facility_b)[1]
                operator.close()
                admin_a.close()
                with app.state.session_factory() as session:
                    badge_a = _badge(session, "a0000000000000f1", facility_a)
                    badge_b = _badge(session, "b0000000000000f1", facility_b)
                    session.commit()
                yield Hooks(base_url, app, database_url, facility_a, facility_b, badge_a, badge_b, tokens)


def create(client: httpx.Client, url: str, **fields: Any) -> dict[str, Any]:
    response = client.post(SUBS, json={"url": url, "secret": SECRET, **fields})
    assert response.status_code == 201, response.text
    return response.json()


# ----------------------------------------------------------------------------- validation and CRUD


BAD_BODIES: list[tuple[str, dict[str, Any], str]] = [
    ("ftp scheme", {"url": "ftp://hooks.example.com/x"}, "http"),
    ("no host", {"url": "http:///path"}, "host"),
    ("not a url", {"url": "hooks dot example"}, "url"),
    ("credentials", {"url": "https://user:pw@hooks.example.com/"}, "credentials"),
    ("too long", {"url": "https://hooks.example.com/" + "a" * 2100}, "2048"),
    ("private ip", {"url": "http://10.1.2.3/hook"}, "public"),
    ("metadata ip", {"url": "http://169.254.169.254/latest"}, "public"),
    ("mapped v6", {"url": "http://[::ffff:192.168.1.1]/"}, "public"),
    ("octal ipv4", {"url": "http://0177.0.0.1/"}, "dotted-decimal"),
    ("short ipv4", {"url": "http://127.1:8080/"}, "dotted-decimal"),
    ("integer ipv4", {"url": "http://2130706433/"}, "dotted-decimal"),
    ("hex ipv4", {"url": "http://0x7f.0.0.1/"}, "dotted-decimal"),
    ("arabic-indic digits", {"url": "http://\u0661\u0662\u0667.\u0660.\u0660.\u0661/"}, "host"),
    ("fullwidth digits", {"url": "http://\uff11\uff12\uff17.\uff10.\uff10.\uff11/"}, "host"),
    ("nat64 of private", {"url": "http://[64:ff9b::a00:1]/"}, "public"),
    ("6to4 of private", {"url": "http://[2002:c0a8:101::1]/"}, "public"),
    ("ipv4-compatible v6", {"url": "http://[::a00:1]/"}, "public"),
    ("empty types", {"types": []}, "at least 1"),
    ("unknown type", {"types": ["panic", "fire"]}, "panic"),
    ("short secret", {"secret": "short"}, "16"),
    ("long secret", {"secret": "x" * 257}, "256"),
    ("control char secret", {"secret": "abcdefghijklmnop\x00"}, "control"),
    ("extra field", {"colour": "red"}, "extra"),
    ("missing secret", {"secret": None}, "secret"),
]


def test_bad_bodies_are_422_with_a_reason(hooks: Hooks) -> None:
    with hooks.client("admin_a") as client:
        for label, change, reason in BAD_BODIES:
            body: dict[str, Any] = {"url": "https://hooks.example.com/badgetrack", "secret": SECRET, **change}
            body = {k: v for k, v in body.items() if v is not None}
            response = client.post(SUBS, json=body)
            assert response.status_code == 422, (label, response.status_code, response.text)
            assert reason in response.text, (label, response.text)
        created = create(client, "https://hooks.example.com/ok")
        for label, change, reason in BAD_BODIES:
            if label in ("missing secret", "extra field"):
                continue
            response = client.put(f"{SUBS}/{created['id']}", json=change)
            assert response.status_code == 422, ("put", label, response.text)
            assert reason in response.text, ("put", label, response.text)
        for nulled in ("url", "secret", "active"):
            response = client.put(f"{SUBS}/{created['id']}", json={nulled: None})
            assert response.status_code == 422 and "null" in response.text, nulled
        assert client.get(f"{SUBS}/0").status_code == 422
        assert client.delete(f"{SUBS}/{created['id']}").status_code == 204


def test_crud_round_trip_never_returns_the_secret(hooks: Hooks) -> None:
    with hooks.client("admin_a") as client:
        created = create(client, "https://hooks.example.com/a", types=["panic", "panic", "offline"])
        assert SECRET not in json.dumps(created) and "secret" not in created
        assert created["types"] == ["panic", "offline"] and created["active"] is True
        assert created["facility_id"] == hooks.facility_a and created["failures"] == 0
        sid = created["id"]
        assert client.get(f"{SUBS}/{sid}").json() == created
        assert sid in [s["id"] for s in client.get(SUBS).json()]
        updated = client.put(f"{SUBS}/{sid}", json={"url": "https://hooks.example.com/b", "types": None,
                                                      "active": False, "secret": "another-secret-of-16+"})
        assert updated.status_code == 200, updated.text
        body = updated.json()
        assert (body["url"], body["types"], body["active"]) == ("https://hooks.example.com/b", None, False)
        assert body["updated_at"] is not None and "another-secret" not in updated.text
        assert hooks.subscription_row(sid).secret == "another-secret-of-16+"
        assert client.delete(f"{SUBS}/{sid}").status_code == 204
        assert client.get(f"{SUBS}/{sid}").status_code == 404
        assert client.delete(f"{SUBS}/{sid}").status_code == 404


def test_roles_and_facility_isolation(hooks: Hooks) -> None:
    with hooks.client("admin_b") as admin_b, hooks.client("admin_a") as admin_a, \
            hooks.client("operator") as operator, hooks.client("manager_a") as manager:
        own_b = create(admin_b, "https://hooks.example.com/b")
        assert own_b["facility_id"] == hooks.facility_b
        own_a = create(admin_a, "https://hooks.example.com/a")
        for method, kwargs in (("GET", {}), ("PUT", {"json": {"active": False}}), ("DELETE", {})):
            response = admin_a.request(method, f"{SUBS}/{own_b['id']}", **kwargs)
            assert response.status_code == 404, (method, response.status_code)
        assert own_b["id"] not in [s["id"] for s in admin_a.get(SUBS).json()]
        assert admin_a.get(SUBS, params={"facility": hooks.facility_b}).status_code == 404
        response = admin_a.post(SUBS, json={"url": "https://hooks.example.com/x", "secret": SECRET,
                                            "facility_id": hooks.facility_b})
        assert response.status_code == 404
        assert manager.get(SUBS).status_code == 403
        assert manager.post(SUBS, json={"url": "https://hooks.example.com/x", "secret": SECRET}).status_code == 403
        # Operators: every facility, but they must say which one a subscription belongs to.
        response = operator.post(SUBS, json={"url": "https://hooks.example.com/x", "secret": SECRET})
        assert response.status_code == 422 and "facility_id" in response.text
        assert operator.post(SUBS, json={"url": "https://hooks.example.com/x", "secret": SECRET,
                                         "facility_id": 999999}).status_code == 404
        by_operator = create(operator, "https://hooks.example.com/op", facility_id=hooks.facility_b)
        listed = {s["id"] for s in operator.get(SUBS).json()}
        assert {own_a["id"], own_b["id"], by_operator["id"]} <= listed
        only_b = {s["facility_id"] for s in operator.get(SUBS, params={"facility": hooks.facility_b}).json()}
        assert only_b == {hooks.facility_b}
        for sid in (own_b["id"], by_operator["id"]):
            assert operator.delete(f"{SUBS}/{sid}").status_code == 204
        assert admin_a.delete(f"{SUBS}/{own_a['id']}").status_code == 204


# ----------------------------------------------------------------------------- delivery


def test_deliveries_are_signed_filtered_ordered_and_only_new(hooks: Hooks, receiver: Recorder) -> None:
    before = hooks.insert_alert("panic")  # exists before the subscription: never delivered
    with hooks.client("admin_a") as client:
        sub = create(client, receiver.url("/filtered"), types=["panic", "geofence_enter"])
        assert sub["cursor"] >= before
        everything = create(client, receiver.url("/all"))
        ids = [hooks.insert_alert(t, details={"n": n})
               for n, t in enumerate(["panic", "low_battery", "geofence_enter", "offline", "panic"])]
        hooks.insert_alert("panic", facility="b")  # another facility: never delivered here
        wait_for(lambda: len(receiver.on("/filtered")) == 3 and len(receiver.on("/all")) == 5)
        time.sleep(0.5)  # nothing more may come
        got = receiver.on("/filtered")
        assert [r.json()["id"] for r in got] == [ids[0], ids[2], ids[4]]
        assert [r.json()["id"] for r in receiver.on("/all")] == ids
        first = got[0]
        # The receiver verifies the signature over the raw bytes it received, as docs/api.md says.
        expected = "sha256=" + hmac.new(SECRET.encode(), first.body, hashlib.sha256).hexdigest()
        assert hmac.compare_digest(first.headers["x-badgetrack-signature"], expected)
        assert first.headers["content-type"] == "application/json"
        assert first.headers["x-badgetrack-alert-id"] == str(ids[0])
        assert first.headers["x-badgetrack-subscription-id"] == str(sub["id"])
        assert abs(int(first.headers["x-badgetrack-timestamp"]) - time.time()) < 60
        body = first.json()
        assert set(body) == {"id", "type", "badge", "facility_id", "geofence", "time", "created_at", "details",
                             "acknowledged_at", "acknowledged_by"}
        assert body["acknowledged_at"] is None and body["acknowledged_by"] is None  # delivered as raised
        assert (body["type"], body["badge"], body["geofence"], body["details"]) == (
            "panic", "a0000000000000f1", None, {"n": 0})
        assert body["facility_id"] == hooks.facility_a
        assert body["time"].endswith("Z") and body["created_at"].endswith("Z")
        # The skipped types moved the cursor too.
        wait_for(lambda: client.get(f"{SUBS}/{sub['id']}").json()["cursor"] == ids[4])
        state = client.get(f"{SUBS}/{sub['id']}").json()
        assert state["failures"] == 0 and state["last_success_at"] is not None
        # A wrong secret does not verify.
        wrong = "sha256=" + hmac.new(b"not-the-secret", first.body, hashlib.sha256).hexdigest()
        assert not hmac.compare_digest(first.headers["x-badgetrack-signature"], wrong)
        for s in (sub, everything):
            assert client.delete(f"{SUBS}/{s['id']}").status_code == 204


def test_retry_after_500_then_success_without_duplicates(hooks: Hooks, receiver: Recorder) -> None:
    receiver.statuses["/flaky"] = [500, 503, 200]
    with hooks.client("admin_a") as client:
        sub = create(client, receiver.url("/flaky"), types=["panic"])
        first = hooks.insert_alert("panic")
        wait_for(lambda: client.get(f"{SUBS}/{sub['id']}").json()["failures"] >= 1)
        failing = client.get(f"{SUBS}/{sub['id']}").json()
        assert "HTTP 50" in failing["last_error"] and "receiver says no" in failing["last_error"]
        assert failing["cursor"] < first
        second = hooks.insert_alert("panic")
        wait_for(lambda: len(receiver.on("/flaky")) == 4)  # 500, 503, 200 for the first, 200 for the second
        time.sleep(0.5)
        ids = [r.json()["id"] for r in receiver.on("/flaky")]
        assert ids == [first, first, first, second]
        state = client.get(f"{SUBS}/{sub['id']}").json()
        assert (state["failures"], state["last_error"], state["next_attempt_at"], state["cursor"]) == (
            0, None, None, second)
        assert client.delete(f"{SUBS}/{sub['id']}").status_code == 204


def test_a_failing_subscription_does_not_block_another(hooks: Hooks, receiver: Recorder) -> None:
    receiver.statuses["/down"] = [500]
    with hooks.client("admin_a") as client:
        down = create(client, receiver.url("/down"))
        # Nothing listens on this port: connection refused, every time.
        dead = create(client, "http://127.0.0.1:9/hook")
        up = create(client, receiver.url("/up"))
        ids = [hooks.insert_alert("panic") for _ in range(3)]
        wait_for(lambda: [r.json()["id"] for r in receiver.on("/up")] == ids)
        wait_for(lambda: client.get(f"{SUBS}/{dead['id']}").json()["failures"] >= 2)
        dead_state = client.get(f"{SUBS}/{dead['id']}").json()
        assert "ConnectError" in dead_state["last_error"] and dead_state["cursor"] < ids[0]
        assert {r.json()["id"] for r in receiver.on("/down")} == {ids[0]}  # retried, order kept
        # Deactivated: no more attempts; the failure backoff is cleared.
        response = client.put(f"{SUBS}/{down['id']}", json={"active": False})
        assert response.json()["failures"] == 0 and response.json()["active"] is False
        time.sleep(0.3)
        count = len(receiver.on("/down"))
        time.sleep(1.0)
        assert len(receiver.on("/down")) == count
        for s in (down, dead, up):
            assert client.delete(f"{SUBS}/{s['id']}").status_code == 204


def test_ssrf_private_urls_refused_without_allow_list(hooks: Hooks, receiver: Recorder) -> None:
    strict = create_app(make_settings(hooks.database_url, BADGETRACK_WEBHOOK_POLL_INTERVAL_S=0))
    with live_server(strict) as base_url:
        with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}) as client:
            for url in (receiver.url("/ssrf"), f"http://localhost:{receiver.port}/", "http://[::1]/",
                        "http://192.168.0.10/", "http://100.64.0.1/", "http://0.0.0.0/"):
                response = client.post(SUBS, json={"url": url, "secret": SECRET})
                assert response.status_code == 422, (url, response.text)
                assert "BADGETRACK_WEBHOOK_ALLOW_NETWORKS" in response.text or "allow" in response.text
    # A hostname checked only at connection time (DNS may change after creation): a row whose URL
    # resolves to loopback, delivered by a worker without the allow-list, is refused, never sent.
    with hooks.app.state.session_factory() as session:
        from app.notify.webhooks.store import current_max_alert_id

        row = Subscription(facility_id=hooks.facility_a, url=f"http://localhost:{receiver.port}/ssrf",
                           secret=SECRET, types=None, active=True, cursor=current_max_alert_id(session),
                           failures=0, created_at=datetime.now(UTC))
        session.add(row)
        session.commit()
        sid = row.id
    # The deployment's own worker allows loopback: deactivate it there by pausing... instead the
    # row is delivered by a strict worker first (the deployment's worker is stopped for this).
    main_worker: WebhookWorker = hooks.app.state.webhook_worker
    main_worker.stop()
    strict_worker = WebhookWorker(hooks.app.state.session_factory, strict.state.settings, poll_interval_s=0.05)
    try:
        strict_worker.start()
        hooks.insert_alert("panic")
        wait_for(lambda: hooks.subscription_row(sid).failures >= 1)
        assert "non-public address" in (hooks.subscription_row(sid).last_error or "")
        assert receiver.on("/ssrf") == []
    finally:
        strict_worker.stop()
        with hooks.app.state.session_factory() as session:
            session.delete(session.get(Subscription, sid))
            session.commit()
        main_worker.start()


def test_two_workers_deliver_each_alert_once(hooks: Hooks, receiver: Recorder) -> None:
    """Two serve processes on one database: leases keep a subscription with one worker at a time."""
    second = WebhookWorker(hooks.app.state.session_factory, hooks.app.state.settings, poll_interval_s=0.01)
    second.start()
    try:
        with hooks.client("admin_a") as client:
            subs = [create(client, receiver.url(f"/pair{n}")) for n in range(3)]
            ids = [hooks.insert_alert("panic") for _ in range(10)]
            for n in range(3):
                wait_for(lambda n=n: len(receiver.on(f"/pair{n}")) >= 10)
            time.sleep(0.5)
            for n in range(3):
                assert [r.json()["id"] for r in receiver.on(f"/pair{n}")] == ids
            for s in subs:
                assert client.delete(f"{SUBS}/{s['id']}").status_code == 204
    finally:
        second.stop()


# ----------------------------------------------------------------------------- horizon


def test_horizon_waits_for_a_gap_then_passes_it(hooks: Hooks) -> None:
    """An id taken by a transaction still open must not be overtaken; a rolled-back one is passed
    after the grace. Ids are inserted explicitly to make the gap (both backends)."""
    clock = [1000.0]
    horizon = Horizon(grace_s=5.0, clock=lambda: clock[0])
    factory = hooks.app.state.session_factory
    with factory() as session:
        base = horizon.advance(session)
    now = datetime.now(UTC)

    def put(alert_id: int) -> None:
        with factory() as session:
            session.add(Alert(id=alert_id, facility_id=hooks.facility_b, badge_id=hooks.badge_b, type="panic",
                              time=now, created_at=now, details=None))
            session.commit()

    # The app's own worker also scans; keep its subscriptions out of facility B's way: it has none.
    put(base + 1000)
    put(base + 1002)
    with factory() as session:
        assert horizon.advance(session) == base  # ids base+1 .. base+999 missing: wait
    horizon.value = base + 1000
    with factory() as session:
        assert horizon.advance(session) == base + 1000  # base+1001 missing
        clock[0] += 4.0
        assert horizon.advance(session) == base + 1000
    put(base + 1001)  # the open transaction commits: the run continues at once
    with factory() as session:
        assert horizon.advance(session) == base + 1002
    put(base + 1005)
    with factory() as session:
        assert horizon.advance(session) == base + 1002  # gap first seen now
        clock[0] += 4.9
        assert horizon.advance(session) == base + 1002
        clock[0] += 0.2  # rolled back for good: passed once the grace is over
        assert horizon.advance(session) == base + 1005
    with factory() as session:
        for alert in session.scalars(select(Alert).where(Alert.id > base + 999)):
            session.delete(alert)
        session.commit()


# ----------------------------------------------------------------------------- with the real engine


def test_a_panic_raised_by_the_ingest_reaches_the_webhook_as_get_alerts_lists_it(
    hooks: Hooks, receiver: Recorder
) -> None:
    """The whole path: uplink with the panic flag -> pipeline -> alert engine (alerts row in the
    ingest transaction) -> worker -> receiver; the body equals the ``GET /alerts`` item."""
    from fusion.uplink import Fix, Segment, Uplink
    from ingest.codec import encode_uplink
    from ingest.messages import NetworkUplink
    from tests.api.conftest import ORIGIN_A

    with hooks.client("admin_a") as client:
        sub = create(client, receiver.url("/engine"), types=["panic"])
        t0 = int(time.time()) - 120
        fix = Fix(offset_s=1.0, lat=ORIGIN_A[0], lon=ORIGIN_A[1], alt_m=10, hacc_m=3.0, course_deg=None, cacc_deg=None)
        for f_cnt, panic in enumerate((False, True)):
            uplink = Uplink(t0=t0 + 30 * f_cnt, segments=(Segment(10, 15.0, 6.0, 0.0),), fix=fix, panic=panic)
            outcome = hooks.app.state.pipeline.ingest(NetworkUplink(
                network="ttn", dev_eui="a0000000000000e9", application_id="app-a", f_cnt=f_cnt, f_port=1,
                payload=encode_uplink(uplink), received_at=datetime.fromtimestamp(uplink.end_s + 1.5, UTC),
                raw={"test": "webhook"},
            ))
            assert outcome.status == "processed", (outcome.status, outcome.error)
        wait_for(lambda: len(receiver.on("/engine")) == 1)
        delivered = receiver.on("/engine")[0].json()
        listed = client.get("/api/v1/alerts", params={"badge": "a0000000000000e9", "type": "panic"}).json()["items"]
        assert [delivered] == listed
        assert delivered["type"] == "panic" and delivered["badge"] == "a0000000000000e9"
        assert client.delete(f"{SUBS}/{sub['id']}").status_code == 204


def test_embedded_ipv4_is_judged_as_the_ipv4_it_embeds() -> None:
    """NAT64 (64:ff9b::/96, RFC 6052) and 6to4 (2002::/16, RFC 3056) addresses reach the IPv4
    address inside them: private inside is refused, public inside allowed, unless allow-listed."""
    import ipaddress

    from app.notify.webhooks.urlpolicy import UrlPolicy, parse_networks

    strict = UrlPolicy()
    for refused in ("64:ff9b::a00:1", "64:ff9b::7f00:1", "64:ff9b::a9fe:a9fe", "64:ff9b:1::c0a8:101",
                    "2002:a00:1::1", "2002:7f00:1::", "2002:c0a8:101:1::5", "::ffff:10.0.0.1", "::7f00:1"):
        assert not strict.address_allowed(ipaddress.ip_address(refused)), refused
    for allowed in ("64:ff9b::808:808", "2002:808:808::1", "2606:4700::1111", "8.8.8.8"):
        assert strict.address_allowed(ipaddress.ip_address(allowed)), allowed
    on_premises = UrlPolicy(parse_networks(["10.0.0.0/8"]))
    assert on_premises.address_allowed(ipaddress.ip_address("64:ff9b::a00:1"))
    assert on_premises.address_allowed(ipaddress.ip_address("2002:a00:1::1"))
    assert not on_premises.address_allowed(ipaddress.ip_address("64:ff9b::7f00:1"))


def test_a_stored_url_the_client_cannot_parse_fails_its_delivery_without_crashing(hooks: Hooks) -> None:
    """A row written before creation refused such URLs (or by hand): each attempt is a recorded
    failure with the reason, the subscription backs off like any other failure."""
    with hooks.app.state.session_factory() as session:
        from app.notify.webhooks.store import current_max_alert_id

        row = Subscription(facility_id=hooks.facility_a, url="http://0177.0.0.1:9/octal", secret=SECRET,
                           types=None, active=True, cursor=current_max_alert_id(session), failures=0,
                           created_at=datetime.now(UTC))
        session.add(row)
        session.commit()
        sid = row.id
    try:
        hooks.insert_alert("panic")
        wait_for(lambda: hooks.subscription_row(sid).failures >= 1)
        assert "0177.0.0.1" in (hooks.subscription_row(sid).last_error or "")
    finally:
        with hooks.app.state.session_factory() as session:
            session.delete(session.get(Subscription, sid))
            session.commit()
