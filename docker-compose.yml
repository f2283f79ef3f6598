# A production-shaped deployment: PostgreSQL, Redis (live-stream fan-out), Mosquitto (MQTT
# integrations), the API server and the MQTT ingester. Secrets come from the environment or an
# .env file next to this file (BADGETRACK_INGEST_TOKEN, BADGETRACK_ADMIN_TOKEN,
# BADGETRACK_OPERATOR_TOKEN, BADGETRACK_ORIGIN, POSTGRES_PASSWORD).
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: badgetrack
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: badgetrack
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U badgetrack -d badgetrack"]
      interval: 5s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 20

  mosquitto:
    image: eclipse-mosquitto:2
    command: ["mosquitto", "-c", "/mosquitto/config/badgetrack.conf"]
    ports:
      - "1883:1883"
    volumes:
      - ./deploy/mosquitto.conf:/mosquitto/config/badgetrack.conf:ro
      - mosquitto-data:/mosquitto/data  # persistent sessions and queued QoS-1 messages survive a restart
    healthcheck:
      test: ["CMD", "mosquitto_sub", "-t", "$$SYS/broker/uptime", "-C", "1", "-W", "3"]
      interval: 5s
      retries: 20

  api:
    build: .
    # Two worker processes (multi-process metrics: every scrape of /metrics covers both); after
    # SIGTERM each answers /readyz 503 for BADGETRACK_SHUTDOWN_DRAIN_S (set it to your load
    # balancer's health-check interval) while serving goes on, then closes. The parent kills a
    # worker still running after that drain + 25 s: keep stop_grace_period above it.
    command: ["badgetrack", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
    stop_grace_period: 30s
    environment: &badgetrack-env
      DATABASE_URL: postgresql+psycopg://badgetrack:${POSTGRES_PASSWORD}@postgres/badgetrack
      BADGETRACK_REDIS_URL: redis://redis:6379/0
      BADGETRACK_MQTT_URL: mqtt://mosquitto:1883
      BADGETRACK_INGEST_TOKEN: ${BADGETRACK_INGEST_TOKEN:-}
      BADGETRACK_ADMIN_TOKEN: ${BADGETRACK_ADMIN_TOKEN:-}
      BADGETRACK_OPERATOR_TOKEN: ${BADGETRACK_OPERATOR_TOKEN:-}
      BADGETRACK_ORIGIN: ${BADGETRACK_ORIGIN:-}
      BADGETRACK_METRICS_TOKEN: ${BADGETRACK_METRICS_TOKEN:-}
    ports:
      - "8000:8000"
    healthcheck:  # ready: database reachable at the head revision (serve migrates first), jobs alive
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 30
    depends_on:
      postgres: {condition: service_healthy}
      redis: {condition: service_healthy}
      mosquitto: {condition: service_healthy}

  mqtt-ingest:
    build: .
    command: ["badgetrack", "mqtt", "--metrics-port", "9102", "--metrics-host", "0.0.0.0"]
    stop_grace_period: 30s
    environment: *badgetrack-env
    healthcheck:  # the metrics port answers once the ingester runs
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9102/metrics', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 10
    depends_on:  # after api: one process applies the migrations, not two at once
      api: {condition: service_healthy}
      mosquitto: {condition: service_healthy}
volumes:
  pgdata:
  mosquitto-data:
