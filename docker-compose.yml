# Kinemetric on Postgres: migrations once, API replicas, job workers, shared data volume.
#
#   POSTGRES_PASSWORD=... KINEMETRIC_ADMIN_TOKEN=... docker-compose up -d --scale api=2 --scale worker=2
#
# Set POSTGRES_PASSWORD: without it the database password is "kinemetric". The database port is
# not published outside the compose network, but a real deployment should still set its own.
#
# The API answers on host ports 8000-8003 (one per replica; put a load balancer in front for one
# address). Uploaded files and model files live in the `kinemetric-data` volume, shared by every
# API replica and worker; the database in `postgres-data`. Without KINEMETRIC_ADMIN_TOKEN the
# first API replica generates one into the data volume (/data/admin_token, mode 0600).
version: "3.8"

x-kinemetric: &kinemetric
  image: kinemetric:latest
  build: .
  restart: unless-stopped
  environment: &kinemetric-env
    DATABASE_URL: postgresql+psycopg://kinemetric:${POSTGRES_PASSWORD:-kinemetric}@db:5432/kinemetric
    KINEMETRIC_DATA_DIR: /data
    KINEMETRIC_ENV: prod
    KINEMETRIC_ADMIN_TOKEN: ${KINEMETRIC_ADMIN_TOKEN:-}
    KINEMETRIC_API_KEYS: ${KINEMETRIC_API_KEYS:-}
    KINEMETRIC_MAX_UPLOAD_BYTES: ${KINEMETRIC_MAX_UPLOAD_BYTES:-67108864}
    KINEMETRIC_EMBEDDED_WORKER: "0"
  volumes:
    - kinemetric-data:/data

services:
  db:
    image: postgres:16-alpine
    restart: unless-stopped
    environment:
      POSTGRES_DB: kinemetric
      POSTGRES_USER: kinemetric
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-kinemetric}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U kinemetric -d kinemetric"]
      interval: 5s
      timeout: 3s
      retries: 20

  # One-shot: bring the schema to the newest migration, then exit 0. API and workers wait for it.
  migrate:
    <<: *kinemetric
    restart: "no"
    command: ["alembic", "upgrade", "head"]
    depends_on:
      db:
        condition: service_healthy

  api:
    <<: *kinemetric
    command: ["kinemetric", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${KINEMETRIC_PORTS:-8000-8003}:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"
      interval: 15s
      timeout: 3s
      start_period: 20s
      retries: 3

  worker:
    <<: *kinemetric
    command: ["kinemetric", "worker"]
    stop_grace_period: 60s
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      disable: true

volumes:
  kinemetric-data:
  postgres-data:
