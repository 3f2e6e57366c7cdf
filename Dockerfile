# Kinemetric: one image for the API, the job worker and the one-shot migration.
#   docker build -t kinemetric .
#   docker run -p 8000:8000 -v kinemetric-data:/data kinemetric      # single container, SQLite
# With docker-compose.yml the same image runs against Postgres, with API and workers scaled apart.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    KINEMETRIC_DATA_DIR=/data \
    DATABASE_URL=sqlite:////data/kinemetric.db

RUN groupadd --system --gid 10001 kinemetric \
    && useradd --system --uid 10001 --gid kinemetric --home-dir /app --shell /usr/sbin/nologin kinemetric

WORKDIR /app

# Dependencies first, so that a code change does not reinstall them.
COPY pyproject.toml README.md constraints.txt ./
RUN mkdir -p kinemetric service worker \
    && touch kinemetric/__init__.py service/__init__.py worker/__init__.py \
    && pip install -c constraints.txt . \
    && pip uninstall -y kinemetric

# The code, installed in place: migrations/ and alembic.ini stay beside the packages, where
# service.core.db.migrate and `alembic upgrade head` look for them.
COPY alembic.ini ./
COPY migrations ./migrations
COPY kinemetric ./kinemetric
COPY service ./service
COPY worker ./worker
RUN pip install --no-deps -e . \
    && mkdir -p /data && chown kinemetric:kinemetric /data

USER kinemetric
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD python -c "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2); sys.exit(0)"

CMD ["kinemetric", "serve", "--host", "0.0.0.0", "--port", "8000"]
