# The FITE service on one Docker host: the API, a training worker, an animation worker, a pose worker, Redis (broker,
# append-only persistence), PostgreSQL (metadata) and SeaweedFS (an S3-compatible artefact store).
#   cp .env.example .env   # then put real secrets in .env (never commit it)
#   docker compose up -d --build
#   docker compose run --rm api fite --help          # the command line inside the image
# More workers: `docker compose up -d --scale worker-train=3`. Workers on other machines run the same
# image with the same environment; they need Redis, PostgreSQL and the S3 store reachable (none of
# them publishes a port here: publish them in a docker-compose.override.yml, behind a firewall).
# tests/deploy/ checks this file against api/core/settings.py, api/serve.py, api/core/queue.py and the Dockerfile.
name: fite

# The settings of every FITE process (api/core/settings.py; the API and the workers read the same ones).
x-fite-env: &fite-env
  FITE_DATA_DIR: /data
  DATABASE_URL: postgresql://fite:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/fite
  REDIS_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}@redis:6379/0
  FITE_STORE: s3
  FITE_S3_BUCKET: ${FITE_S3_BUCKET:-fite-artefacts}
  FITE_S3_ENDPOINT_URL: http://s3:8333
  FITE_S3_REGION: us-east-1
  AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY in .env}
  AWS_SECRET_ACCESS_KEY: ${S3_SECRET_KEY:?set S3_SECRET_KEY in .env}
  FITE_AUTH_MODE: keys
  FITE_WEBHOOK_SECRET: ${FITE_WEBHOOK_SECRET:?set FITE_WEBHOOK_SECRET in .env}
  # webhooks call public addresses only; these hosts too, whatever they resolve to (comma-separated)
  FITE_WEBHOOK_ALLOW_HOSTS: ${FITE_WEBHOOK_ALLOW_HOSTS:-}
  # Host header names the API answers (empty: any, as keys mode needs a key anyway)
  FITE_TRUSTED_HOSTS: ${FITE_TRUSTED_HOSTS:-}
  # longer than the longest job's time limit (FITE_TIME_LIMIT_AVATAR_S, 8 h): Redis must not hand a
  # task that is still running to a second worker
  FITE_VISIBILITY_TIMEOUT_S: "30600"

# One image for the API, the workers and the one-shot jobs (built from the Dockerfile).
x-fite-image: &fite-image
  image: fite:${FITE_IMAGE_TAG:-0.1.0}
  build:
    context: .
  environment: *fite-env

# What a long-running FITE process waits for: the schema migrated, the bucket there, Redis up.
x-fite-depends: &fite-depends
  db-init:
    condition: service_completed_successfully
  s3-init:
    condition: service_completed_successfully
  redis:
    condition: service_healthy
  postgres:
    condition: service_healthy
  s3:
    condition: service_healthy

# A worker is healthy while its broker answers (the worker is the container's main process, so the
# container stops when it dies). Not `celery inspect ping`: the solo pool cannot answer it while a
# job runs, and training jobs run for hours.
x-worker-healthcheck: &worker-healthcheck
  test:
    - CMD
    - python
    - -c
    - "import os, redis; redis.Redis.from_url(os.environ['REDIS_URL'], socket_timeout=4).ping()"
  interval: 30s
  timeout: 10s
  retries: 3
  start_period: 30s

services:
  api:
    <<: *fite-image
    command: ["python", "-m", "uvicorn", "--factory", "api.http.app:app_from_env", "--host", "0.0.0.0", "--port", "8000", "--log-level", "warning", "--no-access-log", "--workers", "2"]
    environment:
      <<: *fite-env
      # prometheus-client's multiprocess mode: the API's processes sum their /metrics through files in
      # this folder, a tmpfs so that it is empty at every start (api/http/metrics.py)
      PROMETHEUS_MULTIPROC_DIR: /run/fite-metrics
    tmpfs:
      - /run/fite-metrics
    ports:
      - "${FITE_PORT:-8000}:8000"
    volumes:
      - api-data:/data
    depends_on: *fite-depends
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 30s
    restart: unless-stopped

  worker-train:
    <<: *fite-image
    command: ["python", "-m", "celery", "-A", "worker.main", "worker", "-Q", "train", "--pool", "solo", "-n", "train@%h", "--loglevel", "INFO", "--without-gossip", "--without-mingle", "--without-heartbeat"]
    volumes:
      - train-data:/data
    depends_on: *fite-depends
    healthcheck: *worker-healthcheck
    # stopped cold, as `fite serve` stops its workers: the job in flight goes back to the queue and
    # resumes from its last checkpoint (a warm stop would wait for the end of a training run)
    stop_signal: SIGQUIT
    stop_grace_period: 30s
    restart: unless-stopped

  worker-animate:
    <<: *fite-image
    command: ["python", "-m", "celery", "-A", "worker.main", "worker", "-Q", "animate", "--pool", "solo", "-n", "animate@%h", "--loglevel", "INFO", "--without-gossip", "--without-mingle", "--without-heartbeat"]
    volumes:
      - animate-data:/data
    depends_on: *fite-depends
    healthcheck: *worker-healthcheck
    stop_signal: SIGQUIT
    stop_grace_period: 30s
    restart: unless-stopped

  # posing on demand (POST /v1/avatars/{id}/pose): short tasks with a deadline; the API admits a request
  # only while a pose worker has room (FITE_POSE_SLOTS_PER_WORKER), else answers 503 with Retry-After
  worker-pose:
    <<: *fite-image
    command: ["python", "-m", "celery", "-A", "worker.main", "worker", "-Q", "pose", "--pool", "solo", "-n", "pose@%h", "--loglevel", "INFO", "--without-gossip", "--without-mingle", "--without-heartbeat"]
    volumes:
      - pose-data:/data
    depends_on: *fite-depends
    healthcheck: *worker-healthcheck
    stop_signal: SIGQUIT  # a posing task in flight is dropped; its request answers 503 at its deadline
    stop_grace_period: 30s
    restart: unless-stopped

  # One-shot, at every `docker compose up`: brings the database to the newest schema (Alembic), then
  # sends again the tasks of the jobs an earlier run left queued or running, as `fite serve` does at
  # start-up (a delivery of a job that a live worker runs, or that has finished, is ignored).
  db-init:
    <<: *fite-image
    command:
      - python
      - -c
      - |
        from api.core.db.migrate import upgrade
        from api.http.jobs import requeue_orphans
        from api.core.services import Services
        from api.core.settings import get_settings
        settings = get_settings()
        upgrade(settings.sqlalchemy_url)
        services = Services.from_settings(settings)
        try:
            print("re-queued", requeue_orphans(services), "unfinished job(s)")
        finally:
            services.close()
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
    restart: "no"

  # One-shot: creates the artefact bucket when the store does not have it yet (any S3-compatible API).
  s3-init:
    <<: *fite-image
    command:
      - python
      - -c
      - |
        import boto3
        from botocore.exceptions import ClientError
        from api.core.settings import get_settings
        s = get_settings()
        s3 = boto3.client("s3", endpoint_url=s.s3_endpoint_url, region_name=s.s3_region)
        try:
            s3.head_bucket(Bucket=s.s3_bucket)
        except ClientError:
            s3.create_bucket(Bucket=s.s3_bucket)
        print("bucket", s.s3_bucket, "ready")
    depends_on:
      s3:
        condition: service_healthy
    restart: "no"

  redis:
    image: redis:7.4-bookworm
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--requirepass", "${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}"]
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$REDIS_PASSWORD\" redis-cli ping | grep -q PONG"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 10s
    restart: unless-stopped

  postgres:
    image: postgres:17-bookworm
    environment:
      POSTGRES_USER: fite
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
      POSTGRES_DB: fite
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "fite", "-d", "fite"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s
    restart: unless-stopped

  # SeaweedFS, whose image runs its single-process mode (`weed mini`) by default: the S3 API on port
  # 8333, data in /data; it creates S3_BUCKET and the identity AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY
  # at start-up (s3-init creates the bucket too, for any other store). MinIO's images left Docker Hub
  # in 2026. Any S3-compatible store works: point FITE_S3_ENDPOINT_URL and the credentials at it.
  s3:
    image: chrislusf/seaweedfs:4.47
    environment:
      AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY in .env}
      AWS_SECRET_ACCESS_KEY: ${S3_SECRET_KEY:?set S3_SECRET_KEY in .env}
      S3_BUCKET: ${FITE_S3_BUCKET:-fite-artefacts}
    volumes:
      - s3-data:/data
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:8333/healthz || exit 1"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s
    restart: unless-stopped

volumes:
  api-data:
  train-data:
  animate-data:
  pose-data:
  redis-data:
  postgres-data:
  s3-data:
