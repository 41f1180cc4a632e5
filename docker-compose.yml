# A fapl deployment: PostgreSQL, the labelling service (`fapl serve`), the web UI
# (`fapl web`) and a trainer worker (`fapl worker`).
#
#   docker compose up -d --build        # db + server on :8000 + web UI on :8001
#   docker compose exec server fapl raters add admin --role admin    # prints a one-time token
#   docker compose exec server fapl raters add worker --role operator   # the worker's token
#   FAPL_WORKER_TOKEN=<that token> docker compose --profile trainer up -d trainer
#   docker compose logs -f server
#
# The server migrates the database on start (`fapl serve` runs `fapl db upgrade` first).
# Secrets: set FAPL_DB_PASSWORD and FAPL_WORKER_TOKEN in the environment or an .env file
# beside this file. More workers: `docker compose --profile trainer up -d --scale trainer=3`
# (they share the runs volume, so one can resume a job another's death left behind).
# docs/deploy.md describes every variable, health checks, backups and scaling out;
# docs/server.md the settings and the API.

name: fapl

x-fapl-image: &fapl-image
  image: fapl:local
  build:
    context: .
    # Inline, so the deployment is this one file; CPU-only torch keeps the image small.
    dockerfile_inline: |
      FROM python:3.11-slim
      WORKDIR /src
      COPY pyproject.toml README.md ./
      COPY fapl fapl
      COPY envsim envsim
      COPY trainer trainer
      COPY server server
      COPY web web
      RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu .
      RUN useradd --create-home fapl && mkdir -p /data/store /data/runs \
          && chown fapl /data/store /data/runs
      USER fapl

x-fapl-env: &fapl-env
  FAPL_DB_URL: postgresql+psycopg://fapl:${FAPL_DB_PASSWORD:-fapl}@db:5432/fapl
  # The shared volume below; or a bucket, s3://BUCKET/PREFIX, with s3fs added to the image
  # (pip install 's3fs>=2024.12') and AWS_* credentials: docs/deploy.md#the-segment-store.
  FAPL_STORE_DIR: /data/store

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: fapl
      POSTGRES_PASSWORD: ${FAPL_DB_PASSWORD:-fapl}
      POSTGRES_DB: fapl
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U fapl -d fapl"]
      interval: 5s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  server:
    <<: *fapl-image
    command: ["fapl", "serve", "--host", "0.0.0.0", "--api-port", "8000"]
    environment:
      <<: *fapl-env
      FAPL_LEASE_SECONDS: "600"
      FAPL_GOLD_RATE: "0.1"
      # Keeps rater pseudonyms stable across exports (>= 16 characters; empty: a new one each)
      FAPL_PSEUDONYM_SALT: ${FAPL_PSEUDONYM_SALT:-}
    volumes:
      - store:/data/store
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      # Ready = the service reaches its database (/healthz: the process merely answers).
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

  # The browser UI: raters label, operators launch and watch jobs, admins export. A client
  # of the server's API only (each person signs in with their own token).
  ui:
    <<: *fapl-image
    command: ["fapl", "web", "--api", "http://server:8000", "--host", "0.0.0.0", "--port", "8001"]
    ports:
      - "127.0.0.1:8001:8001"
    depends_on:
      server:
        condition: service_healthy
    healthcheck:
      # The UI's page answers (viser's HTTP server; the scene itself comes over its websocket)
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

  # A trainer worker: claims queued jobs through the API (an operator token, never the
  # database), trains each under a lease renewed by heartbeats, and resumes a job whose
  # worker died from its checkpoint in the shared runs volume. Start it explicitly:
  #   FAPL_WORKER_TOKEN=... docker compose --profile trainer up -d trainer
  trainer:
    <<: *fapl-image
    profiles: ["trainer"]
    command: ["fapl", "worker", "--url", "http://server:8000", "--runs-dir", "/data/runs"]
    environment:
      FAPL_TOKEN: ${FAPL_WORKER_TOKEN:?set FAPL_WORKER_TOKEN to an operator token}
      # FAPL / APL jobs labelled by the service's raters publish their pairs here
      FAPL_STORE_DIR: /data/store
    volumes:
      - store:/data/store
      - runs:/data/runs
    depends_on:
      server:
        condition: service_healthy
    restart: unless-stopped

volumes:
  pgdata:
  store:
  runs:
