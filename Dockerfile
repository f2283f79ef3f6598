# badgetrack service image: `badgetrack serve` by default; `badgetrack mqtt` from the same image.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    # numba's cache of the compiled filter kernels: filled when the image is built (below), so a
    # new container loads them in about 0.5 s instead of compiling them for 20-40 s at start-up
    # (fusion/warmup.py); owned by the app user, so a host CPU unlike the build's can add its own.
    NUMBA_CACHE_DIR=/srv/badgetrack/numba-cache

WORKDIR /srv/badgetrack
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY fusion ./fusion
COPY ingest ./ingest
COPY migrations ./migrations
# Editable install: migrations/ is found next to the app package, as in a checkout.
RUN pip install --no-cache-dir -e . && useradd --system badgetrack \
    && python -c "from fusion.warmup import warm_up; warm_up()" \
    && chown -R badgetrack "$NUMBA_CACHE_DIR"
USER badgetrack

EXPOSE 8000
CMD ["badgetrack", "serve", "--host", "0.0.0.0", "--port", "8000"]
