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

  mosquitto:
    image: eclipse-mosquitto:2
    command: ["mosquitto", "-c", "/mosquitto-no-auth.conf"]
    ports:
      - "1883:1883"

  api:
    build: .
    environment: &badgetrack-env
      DATABASE_URL: postgresql+psycopg://badgetrack:${POSTGRES_PASSWORD}@postgres/badgetrack
      BADGETRACK_REDIS_URL: redis://redis:6379/0
      BADGETRACK_MQTT_URL: mqtt://mosquitto:1883
      BADGETRACK_INGEST_TOKEN: ${BADGETRACK_INGEST_TOKEN:-}
      BADGETRACK_ADMIN_TOKEN: ${BADGETRACK_ADMIN_TOKEN:-}
      BADGETRACK_OPERATOR_TOKEN: ${BADGETRACK_OPERATOR_TOKEN:-}
      BADGETRACK_ORIGIN: ${BADGETRACK_ORIGIN:-}
    ports:
      - "8000:8000"
    healthcheck:  # serve applies pending migrations before it answers
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/openapi.json')"]
      interval: 5s
      retries: 30
    depends_on:
      postgres: {condition: service_healthy}
      redis: {condition: service_started}

  mqtt-ingest:
    build: .
    command: ["badgetrack", "mqtt"]
    environment: *badgetrack-env
    depends_on:  # after api: one process applies the migrations, not two at once
      api: {condition: service_healthy}
      mosquitto: {condition: service_started}

volumes:
  pgdata:
