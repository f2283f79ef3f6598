"""The one typed settings object, read from the environment (and a ``.env`` file if present).

Names are those of ``shared/CONTRACT.md``; everything else is prefixed ``BADGETRACK_``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


def _comma_separated(value: object) -> object:
    """A variable's ``a, b,c`` as a tuple of its non-empty items; other values as they are."""
    if isinstance(value, str):
        return tuple(part.strip() for part in value.split(",") if part.strip())
    return value


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_file=".env", env_file_encoding="utf-8", extra="ignore")

    database_url: str = Field(default="sqlite:///./badgetrack.db", alias="DATABASE_URL")
    operator_token: str | None = Field(default=None, alias="BADGETRACK_OPERATOR_TOKEN")
    admin_token: str | None = Field(default=None, alias="BADGETRACK_ADMIN_TOKEN")
    ingest_token: str | None = Field(default=None, alias="BADGETRACK_INGEST_TOKEN")
    # "lat,lon" of the default facility's local-frame origin; None = first fix seen.
    origin: Annotated[tuple[float, float] | None, NoDecode] = Field(default=None, alias="BADGETRACK_ORIGIN")
    # "app-id=facility-name,app-id2=facility-name2": network-server application -> facility.
    applications: Annotated[dict[str, str], NoDecode] = Field(default_factory=dict, alias="BADGETRACK_APPLICATIONS")
    default_facility_name: str = Field(default="default", alias="BADGETRACK_DEFAULT_FACILITY")
    # Late uplinks older than this (badge time, behind the newest processed) are archived but not
    # replayed into the track.
    replay_window_s: float = Field(default=6 * 3600.0, alias="BADGETRACK_REPLAY_WINDOW_S")
    # An uplink whose last badge time (segments, fix) lies more than this after its reception is
    # archived as a decode error (a wrong badge clock or a forged payload), never processed.
    uplink_future_tolerance_s: float = Field(default=300.0, ge=0.0, le=86400.0,
                                             alias="BADGETRACK_UPLINK_FUTURE_TOLERANCE_S")
    retention_days: int = Field(default=90, alias="BADGETRACK_RETENTION_DAYS")
    # How often the retention job purges expired data; 0 disables it.
    retention_interval_s: float = Field(default=3600.0, alias="BADGETRACK_RETENTION_INTERVAL_S")
    # Alerts: low battery below this percentage, re-armed once back at or above
    # threshold + hysteresis; the offline checker runs every interval (0 disables it); the
    # geofence hysteresis margin is each point's 95 % radius clipped to [min, max] metres; alert
    # downlinks (protocol command 0x04) go to wearers when enabled.
    low_battery_pct: int = Field(default=20, ge=0, le=100, alias="BADGETRACK_LOW_BATTERY_PCT")
    low_battery_hysteresis_pct: int = Field(default=5, ge=0, le=100, alias="BADGETRACK_LOW_BATTERY_HYSTERESIS_PCT")
    offline_check_interval_s: float = Field(default=30.0, ge=0, alias="BADGETRACK_OFFLINE_CHECK_INTERVAL_S")
    # How often a running evacuation's board is recomputed, recorded and streamed (app/evacuations/watch.py).
    muster_interval_s: float = Field(default=2.0, ge=0, alias="BADGETRACK_MUSTER_INTERVAL_S")
    geofence_margin_min_m: float = Field(default=2.0, ge=0, alias="BADGETRACK_GEOFENCE_MARGIN_MIN_M")
    geofence_margin_max_m: float = Field(default=25.0, ge=0, alias="BADGETRACK_GEOFENCE_MARGIN_MAX_M")
    alert_downlinks: bool = Field(default=True, alias="BADGETRACK_ALERT_DOWNLINKS")
    # GNSS on demand: a badge whose 95 % radius exceeds its facility's
    # accuracy_target_m is asked for a fix (command 0x02), at most once per interval.
    fix_on_demand: bool = Field(default=True, alias="BADGETRACK_FIX_ON_DEMAND")
    fix_request_interval_s: float = Field(default=120.0, ge=0, alias="BADGETRACK_FIX_REQUEST_INTERVAL_S")
    # How GNSS on demand asks: "fix_on_demand" (the rule above, one 0x02 per fix) or "interval" (the
    # predicted-interval policy of fusion.gnss_policy: the badge's interval set with 0x01 within the
    # facility's daily_downlink_budget); the interval a badge runs before its first 0x01.
    gnss_policy: Literal["fix_on_demand", "interval"] = Field(default="fix_on_demand", alias="BADGETRACK_GNSS_POLICY")
    gnss_default_interval_s: float = Field(default=240.0, gt=0, le=65535, alias="BADGETRACK_GNSS_DEFAULT_INTERVAL_S")
    # Request bodies (app/api/body_guard.py): larger ones get 413, declared or streamed. A geofence
    # of 2000 positions is ~80 KiB; a TTS uplink with a dozen gateways ~10 KiB.
    max_body_bytes: int = Field(default=1024 * 1024, ge=1024, alias="BADGETRACK_MAX_BODY_BYTES")
    max_ingest_body_bytes: int = Field(default=256 * 1024, ge=1024, alias="BADGETRACK_MAX_INGEST_BODY_BYTES")
    log_level: str = Field(default="INFO", alias="BADGETRACK_LOG_LEVEL")
    # API keys resolved once are trusted for this long per process (app/access/key_cache.py): a
    # revoked key stops working within it. 0 looks every request's key up in the database.
    key_cache_ttl_s: float = Field(default=10.0, ge=0.0, alias="BADGETRACK_KEY_CACHE_TTL_S")
    # Group commit (app/pipeline/group_commit.py): concurrent uplinks (webhook requests, MQTT
    # messages) are gathered for up to this many milliseconds, or until the batch holds
    # ``group_commit_max`` of them, and stored in ONE transaction; each caller is answered after
    # the commit that holds its uplink. A batch size of 1 turns it off (one transaction per uplink).
    group_commit_ms: float = Field(default=2.0, ge=0.0, le=1000.0, alias="BADGETRACK_GROUP_COMMIT_MS")
    group_commit_max: int = Field(default=64, ge=1, le=1000, alias="BADGETRACK_GROUP_COMMIT_MAX")
    # While messages keep arriving about as fast as the recent arrival rate says (each within 1.5
    # mean gaps of the previous one), a batch keeps gathering beyond ``group_commit_ms`` for up to
    # this many milliseconds from its first message: at moderate rates (a few hundred per second)
    # a batch then holds several uplinks instead of one, and pays its transaction's fixed cost
    # once for them. Only when at least 2 arrivals are expected within it; <= group_commit_ms: off.
    group_commit_max_wait_ms: float = Field(default=8.0, ge=0.0, le=1000.0,
                                            alias="BADGETRACK_GROUP_COMMIT_MAX_WAIT_MS")
    # Batches stored at once per process (PostgreSQL; SQLite has one writer and uses 1): while one
    # batch waits for the database, the next is gathered and sent. Two overlap the database's work
    # with ours; more only split the same arrivals into smaller batches, each paying a
    # transaction's fixed cost (docs/storage.md, "Group commit").
    group_commit_workers: int = Field(default=2, ge=1, le=64, alias="BADGETRACK_GROUP_COMMIT_WORKERS")
    # Redis pub/sub fan-out of the live stream between processes (`badgetrack mqtt`
    # and every `serve` worker); None = in-process only. The channel separates deployments that
    # share one Redis.
    redis_url: str | None = Field(default=None, alias="BADGETRACK_REDIS_URL")
    redis_channel: str = Field(default="badgetrack:live", alias="BADGETRACK_REDIS_CHANNEL")
    # Broker of `badgetrack mqtt` (when --url is not given) and of ChirpStack downlinks.
    mqtt_url: str | None = Field(default=None, alias="BADGETRACK_MQTT_URL")
    mqtt_username: str | None = Field(default=None, alias="BADGETRACK_MQTT_USERNAME")
    mqtt_password: str | None = Field(default=None, alias="BADGETRACK_MQTT_PASSWORD")
    # Several `badgetrack mqtt` processes (each with its own --client-id) with the same group share
    # one subscription ($share/<group>/...): each message goes to one of them.
    mqtt_share_group: str | None = Field(default=None, pattern=r"^[^/+#$][^/+#]*$", alias="BADGETRACK_MQTT_SHARE_GROUP")

    # Outgoing alert webhooks: how often the delivery worker looks for new alerts
    # (0 disables the worker in this process), the per-request timeout, the backoff cap after
    # failures, how long a gap in alert ids (a transaction still open, or rolled back) holds
    # delivery back, and the non-public networks webhook URLs may reach (comma-separated CIDRs;
    # empty = public addresses only, the webhooks' SSRF guard).
    webhook_poll_interval_s: float = Field(default=1.0, ge=0.0, alias="BADGETRACK_WEBHOOK_POLL_INTERVAL_S")
    webhook_timeout_s: float = Field(default=10.0, gt=0.0, le=120.0, alias="BADGETRACK_WEBHOOK_TIMEOUT_S")
    webhook_max_backoff_s: float = Field(default=3600.0, gt=0.0, alias="BADGETRACK_WEBHOOK_MAX_BACKOFF_S")
    webhook_gap_grace_s: float = Field(default=15.0, ge=0.0, alias="BADGETRACK_WEBHOOK_GAP_GRACE_S")
    webhook_allow_networks: Annotated[tuple[str, ...], NoDecode] = Field(
        default=(), alias="BADGETRACK_WEBHOOK_ALLOW_NETWORKS"
    )
    # Downlinks to The Things Stack (app/notify/push_policy.py): the host names of the clusters whose
    # X-Downlink-Push URLs are followed (comma-separated, e.g. eu1.cloud.thethings.network); empty =
    # any host that passes the webhook address rules above. Those rules apply in both cases.
    tts_hosts: Annotated[tuple[str, ...], NoDecode] = Field(default=(), alias="BADGETRACK_TTS_HOSTS")

    @field_validator("tts_hosts", mode="before")
    @classmethod
    def _parse_hosts(cls, value: object) -> object:
        value = _comma_separated(value)
        if isinstance(value, (list, tuple)):
            hosts = tuple(str(item).strip().lower().rstrip(".") for item in value)
            for host in hosts:
                if not host or any(char in host for char in "/:@ ?#"):
                    raise ValueError(f"BADGETRACK_TTS_HOSTS: {host!r} is not a host name (no scheme, port or path)")
            return hosts
        return value

    # Operations (docs/operations.md): GET /metrics needs this bearer token when set (open
    # otherwise); an ingest webhook still running after the deadline makes the server check the
    # database and answer 503 with Retry-After if the check has waited the probe time for it and
    # nothing else of the process got an answer meanwhile (a stalled database, not a busy server),
    # so that no network server waits into its own timeout (app/api/outage.py).
    metrics_token: str | None = Field(default=None, alias="BADGETRACK_METRICS_TOKEN")
    ingest_deadline_s: float = Field(default=0.4, gt=0.0, le=60.0, alias="BADGETRACK_INGEST_DEADLINE_S")
    ingest_probe_s: float = Field(default=0.4, gt=0.0, le=60.0, alias="BADGETRACK_INGEST_PROBE_S")
    # After SIGTERM, `serve` (each worker) answers /readyz 503 and keeps serving this long before it closes its
    # listener (a load balancer stops sending meanwhile: no connection is reset in the backlog).
    shutdown_drain_s: float = Field(default=0.0, ge=0.0, le=300.0, alias="BADGETRACK_SHUTDOWN_DRAIN_S")

    @field_validator("webhook_allow_networks", mode="before")
    @classmethod
    def _parse_networks(cls, value: object) -> object:
        import ipaddress

        value = _comma_separated(value)
        if isinstance(value, (list, tuple)):
            for item in value:
                try:
                    ipaddress.ip_network(str(item), strict=False)
                except ValueError:
                    raise ValueError(f"BADGETRACK_WEBHOOK_ALLOW_NETWORKS: {item!r} is not a CIDR") from None
            return tuple(str(item) for item in value)
        return value

    @field_validator("origin", mode="before")
    @classmethod
    def _parse_origin(cls, value: object) -> object:
        if isinstance(value, str):
            if not value.strip():
                return None
            parts = value.split(",")
            if len(parts) != 2:
                raise ValueError("BADGETRACK_ORIGIN must be 'lat,lon'")
            lat, lon = (float(part) for part in parts)
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise ValueError("BADGETRACK_ORIGIN out of range")
            return (lat, lon)
        return value

    @field_validator("applications", mode="before")
    @classmethod
    def _parse_applications(cls, value: object) -> object:
        if isinstance(value, str):
            mapping: dict[str, str] = {}
            for item in filter(None, (part.strip() for part in value.split(","))):
                application_id, sep, facility = item.partition("=")
                if not sep or not application_id.strip() or not facility.strip():
                    raise ValueError("BADGETRACK_APPLICATIONS must be 'app-id=facility,...'")
                mapping[application_id.strip()] = facility.strip()
            return mapping
        return value


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
