# The moenerf stack: API, Celery workers, Redis (broker + results), MLflow tracking server
# (PostgreSQL backend store + artifact volume), PostgreSQL (jobs + MLflow).
#
#   cp .env.example .env        # set POSTGRES_PASSWORD and MOENERF_API_TOKENS
#   docker compose up -d --build
#   docker compose up -d --scale worker=3      # more workers (any machine that reaches the
#                                              # same Redis, PostgreSQL and MLflow will do)
#
# docs/service.md describes every variable.
name: moenerf

x-service-env: &service-env
  MOENERF_DATABASE_URL: postgresql+psycopg://${POSTGRES_USER:-moenerf}:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/moenerf
  MOENERF_BROKER_URL: redis://redis:6379/0
  MOENERF_RESULT_BACKEND: redis://redis:6379/1
  MOENERF_MLFLOW_TRACKING_URI: http://mlflow:5000
  MOENERF_MLFLOW_UI_URL: ${MOENERF_MLFLOW_UI_URL:-http://localhost:5000}
  MOENERF_API_TOKENS: ${MOENERF_API_TOKENS:?set MOENERF_API_TOKENS in .env}
  MOENERF_STATE_DIR: /data/state
  MOENERF_WORKDIR: /data/work
  MOENERF_DATA_ROOT: /datasets
  MOENERF_CONF_DIR: /app/conf
  MOENERF_EMBEDDED_WORKER: "false"
  MOENERF_VISIBILITY_TIMEOUT: ${MOENERF_VISIBILITY_TIMEOUT:-172800}
  MOENERF_STAGE_MAX_ATTEMPTS: ${MOENERF_STAGE_MAX_ATTEMPTS:-3}

services:
  postgres:
    image: postgres:16.4-bookworm
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-moenerf}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
      POSTGRES_DB: moenerf
    volumes:
      - pgdata:/var/lib/postgresql/data
      - ./docker/postgres-init:/docker-entrypoint-initdb.d:ro
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d moenerf"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7.4.1-bookworm
    # append-only file: queued jobs survive a Redis restart
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  mlflow:
    build:
      context: .
      dockerfile: docker/Dockerfile.mlflow
    image: moenerf-mlflow:0.1.0
    environment:
      MLFLOW_BACKEND_STORE_URI: postgresql+psycopg://${POSTGRES_USER:-moenerf}:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/mlflow
      MLFLOW_ARTIFACTS_DESTINATION: /mlartifacts
      # clients call http://mlflow:5000; without this the server answers "Invalid Host header"
      MLFLOW_SERVER_ALLOWED_HOSTS: mlflow,mlflow:5000,localhost,localhost:*,127.0.0.1,127.0.0.1:*
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
    volumes:
      - mlartifacts:/mlartifacts
    ports:
      - "${MLFLOW_PORT:-5000}:5000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=4).status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 60s
    restart: unless-stopped

  api:
    build:
      context: .
      dockerfile: docker/Dockerfile.api
    image: moenerf-api:0.1.0
    environment:
      <<: *service-env
    ports:
      - "${API_PORT:-8000}:8000"
    volumes:
      - state:/data/state
      - ${DATASETS_DIR:-./datasets}:/datasets:ro
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
      mlflow:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 30s
    restart: unless-stopped

  worker:
    build:
      context: .
      dockerfile: docker/Dockerfile.worker
    image: moenerf-worker:0.1.0
    environment:
      <<: *service-env
      MOENERF_WORKER_MAX_TASKS_PER_CHILD: "1"
      # unset (empty): one stage per core of the container, the cores shared among them
      MOENERF_WORKER_CONCURRENCY: ${MOENERF_WORKER_CONCURRENCY:-}
      MOENERF_TORCH_THREADS: ${MOENERF_TORCH_THREADS:-}
      MOENERF_ALEXNET_WEIGHTS: /models/alexnet-owt-7be5be79.pth
    volumes:
      - work:/data/work
      - ${DATASETS_DIR:-./datasets}:/datasets:ro
      - ${MODELS_DIR:-./models}:/models:ro
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
      mlflow:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "celery -A service.worker inspect ping -d celery@$$(hostname) --timeout 10"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s
    # a stage that does not finish in the grace period is killed and resumes from its
    # checkpoint on another worker
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  pgdata:
  redisdata:
  mlartifacts:
  state:
  work:
