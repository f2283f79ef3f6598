# badgetrack service image: `badgetrack serve` by default; `badgetrack mqtt` from the same image.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    # numba caches compiled kernels here (the image's filesystem is read-only for the app user)
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /srv/badgetrack
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY fusion ./fusion
COPY ingest ./ingest
COPY migrations ./migrations
# Editable install: migrations/ is found next to the app package, as in a checkout.
RUN pip install --no-cache-dir -e . && useradd --system badgetrack
USER badgetrack

EXPOSE 8000
CMD ["badgetrack", "serve", "--host", "0.0.0.0", "--port", "8000"]
