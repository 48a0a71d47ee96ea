# The production layout on one Docker host: PostgreSQL (registry), Redis (Celery broker and results),
# MinIO (S3-compatible artifact store), a one-shot migration, two API processes behind a reverse proxy
# (nginx, the only published port) and two workers.
# Every setting comes from docker/.env (copy .env.example and change the secrets):
#   cp docker/.env.example docker/.env && docker compose -f docker/compose.yaml up -d --build
# tests/test_deploy_topology.py runs the clare services' commands below as processes, with Debian's
# nginx and docker/nginx.conf in front of the two APIs, and tests/test_deploy_files.py checks this
# file. docs/deploy.md explains the layout and how to scale it.
name: clare

x-clare: &clare
  image: ${CLARE_IMAGE:-clare:latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
  env_file: .env
  environment:
    CLARE_DATABASE_URL: postgresql+psycopg://${POSTGRES_USER}:${POSTGRES_PASSWORD}@postgres:5432/${POSTGRES_DB}
    CLARE_BROKER_URL: redis://redis:6379/0
    CLARE_RESULT_BACKEND: redis://redis:6379/1
    CLARE_ARTIFACT_BACKEND: s3
    CLARE_S3_ENDPOINT_URL: http://minio:9000
    CLARE_S3_BUCKET: ${CLARE_S3_BUCKET}
    AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER}
    AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD}
  restart: unless-stopped
  healthcheck:
    test: ["CMD", "clare", "healthcheck"]
    interval: 15s
    timeout: 10s
    start_period: 60s
    retries: 3

x-after-setup: &after-setup
  migrate:
    condition: service_completed_successfully
  minio-init:
    condition: service_completed_successfully
  redis:
    condition: service_healthy

services:
  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: ${POSTGRES_USER}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD}
      POSTGRES_DB: ${POSTGRES_DB}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U \"$$POSTGRES_USER\" -d \"$$POSTGRES_DB\""]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  redis:
    image: redis:7-alpine
    # Append-only persistence: queued stages survive a restart of Redis.
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD}
    volumes:
      - minio-data:/data
    ports:
      - "${MINIO_CONSOLE_PORT:-9001}:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  # One-shot: the artifact bucket (kept if it exists).
  minio-init:
    image: minio/mc:latest
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD}
      CLARE_S3_BUCKET: ${CLARE_S3_BUCKET}
    entrypoint:
      - /bin/sh
      - -c
      - mc alias set store http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" && mc mb --ignore-existing "store/$$CLARE_S3_BUCKET"
    depends_on:
      minio:
        condition: service_healthy
    restart: "no"

  # One-shot: the registry schema at the image's newest revision, before any API or worker starts.
  migrate:
    <<: *clare
    command: ["clare", "db", "upgrade"]
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"
    healthcheck:
      disable: true
    volumes:
      - migrate-data:/var/lib/clare

  api-1:
    <<: *clare
    command: ["clare", "serve", "--host", "0.0.0.0", "--port", "8000"]
    depends_on: *after-setup
    volumes:
      - api-1-data:/var/lib/clare

  api-2:
    <<: *clare
    command: ["clare", "serve", "--host", "0.0.0.0", "--port", "8000"]
    depends_on: *after-setup
    volumes:
      - api-2-data:/var/lib/clare

  # The reverse proxy (docker/nginx.conf; why nginx: docs/deploy.md): the one published port. It
  # balances api-1 and api-2, bounds headers, bodies, client time and connections, upgrades the act
  # and openpi websockets and logs without secrets. The APIs are reached only through it. TLS: add
  # compose.tls.yaml.
  proxy:
    image: ${CLARE_PROXY_IMAGE:-clare-proxy:latest}
    build:
      context: ..
      dockerfile: docker/Dockerfile.proxy
    ports:
      - "${CLARE_PROXY_PORT:-8000}:8080"
    depends_on:
      api-1:
        condition: service_started
      api-2:
        condition: service_started
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/healthz"]
      interval: 15s
      timeout: 5s
      retries: 3
    restart: unless-stopped

  # The training worker: stages and pre-training, on the GPU when the machine has one
  # (build with a CUDA TORCH_INDEX_URL and add compose.gpu.yaml to give it the GPU).
  worker-1:
    <<: *clare
    command: ["clare", "worker", "--queues", "stages,pretraining", "--device", "auto", "--hostname", "train@%h"]
    depends_on: *after-setup
    volumes:
      - worker-1-data:/var/lib/clare

  # The CPU worker: evaluations (simulator rollouts), and stages when the training worker is busy.
  worker-2:
    <<: *clare
    command: ["clare", "worker", "--queues", "evaluations,stages", "--device", "cpu", "--hostname", "cpu@%h"]
    depends_on: *after-setup
    volumes:
      - worker-2-data:/var/lib/clare

volumes:
  postgres-data:
  redis-data:
  minio-data:
  migrate-data:
  api-1-data:
  api-2-data:
  worker-1-data:
  worker-2-data:
