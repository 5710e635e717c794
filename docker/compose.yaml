# CalibBEV deployed: API + Celery worker(s) + PostgreSQL + Redis.
#
#   export CALIBBEV_API_KEYS='[{"name": "ops", "key": "<a long random secret>", "scopes": ["admin"]}]'
#   docker compose -f docker/compose.yaml up --build            # CPU worker
#   docker compose -f docker/compose.yaml --profile gpu up      # plus a CUDA worker (NVIDIA container toolkit)
#
# The API and the workers share the data volume (uploads and artifacts). On several hosts, mount a shared file
# system at /data instead. The images were not built in the project's CI (it has no Docker engine); the tests
# check this file's consistency and run the Dockerfiles' pip steps in a local venv (docker/build_steps.sh).
name: calibbev

x-calibbev-env: &calibbev-env
  CALIBBEV_DATA_DIR: /data
  CALIBBEV_DATABASE_URL: postgresql+psycopg://calibbev:${POSTGRES_PASSWORD:-calibbev}@postgres:5432/calibbev
  CALIBBEV_QUEUE: celery
  CALIBBEV_REDIS_URL: redis://redis:6379/0
  CALIBBEV_CELERY_QUEUE: calibbev
  CALIBBEV_API_KEYS: ${CALIBBEV_API_KEYS:?set CALIBBEV_API_KEYS to a JSON list of {name, key or sha256, scopes}}
  CALIBBEV_LEASE_SECONDS: "60"
  CALIBBEV_JOB_TIMEOUT_SECONDS: "3600"
  CALIBBEV_CELERY_VISIBILITY_TIMEOUT_SECONDS: "7200"

x-worker: &worker
  image: calibbev:cpu
  entrypoint: ["celery", "-A", "service.worker", "worker", "--pool", "solo", "--concurrency", "1",
               "-Q", "calibbev", "--loglevel", "INFO"]
  volumes:
    - calibbev-data:/data
  depends_on:
    api:
      condition: service_healthy
    postgres:
      condition: service_healthy
    redis:
      condition: service_healthy
  healthcheck:
    test: ["CMD-SHELL", "celery -A service.worker inspect ping --timeout 5 -d celery@$$HOSTNAME || exit 1"]
    interval: 30s
    timeout: 10s
    start_period: 60s
    retries: 3
  restart: unless-stopped

services:
  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
    image: calibbev:cpu
    environment:
      <<: *calibbev-env
    ports:
      - "8000:8000"
    volumes:
      - calibbev-data:/data
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 15s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped

  worker:
    <<: *worker
    environment:
      <<: *calibbev-env
      CALIBBEV_DEVICE: cpu

  worker-gpu:
    <<: *worker
    profiles: ["gpu"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    image: calibbev:cuda
    environment:
      <<: *calibbev-env
      CALIBBEV_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: calibbev
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-calibbev}
      POSTGRES_DB: calibbev
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U calibbev -d calibbev"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

volumes:
  calibbev-data:
  postgres-data:
  redis-data:
