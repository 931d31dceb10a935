# syntax=docker/dockerfile:1
# The FITE service's image: the API by default; the workers are the same image with another command,
# one per queue of api/core/queue.py (api/serve.py worker_args; docker-compose.yml runs them all):
#   python -m celery -A worker.main worker -Q train --pool solo -n train@%h --loglevel INFO --without-gossip --without-mingle --without-heartbeat
#   python -m celery -A worker.main worker -Q animate --pool solo -n animate@%h --loglevel INFO --without-gossip --without-mingle --without-heartbeat
#   python -m celery -A worker.main worker -Q pose --pool solo -n pose@%h --loglevel INFO --without-gossip --without-mingle --without-heartbeat
# The install steps are the Makefile's own targets: `make install` in
# the build stage (CPU torch from PyTorch's CPU index, no dev extras, npm for the viewer's bundle),
# `make system-deps` without the build tools in the runtime stage (OSMesa, libGL, libOpenGL), so the
# runtime image has neither npm nor Chromium. tests/deploy/ checks this file against the Makefile.

# ---------------------------------------------------------------- build: the venv and the viewer bundle
FROM python:3.11-slim-bookworm AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends make \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY . .
# pip's and npm's caches are BuildKit cache mounts: a rebuild after a code change downloads nothing
RUN --mount=type=cache,target=/root/.cache/pip --mount=type=cache,target=/root/.npm \
    make install SYSTEM_LIBS= SYSTEM_BINS=npm:npm TORCH_INDEX=https://download.pytorch.org/whl/cpu INSTALL_EXTRAS= \
 && find . -path ./.venv -prune -o -name node_modules -type d -prune -exec rm -rf {} + \
 && .venv/bin/python -m compileall -q api worker fite_core

# ---------------------------------------------------------------- runtime: no compilers, no npm, not root
FROM python:3.11-slim-bookworm AS runtime
WORKDIR /app
COPY Makefile /tmp/fite-system-deps/Makefile
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends make \
 && make -C /tmp/fite-system-deps system-deps SYSTEM_BINS= \
 && apt-get purge -y -qq make \
 && rm -rf /var/lib/apt/lists/* /tmp/fite-system-deps
RUN useradd --create-home --home-dir /home/fite --uid 10001 --user-group fite \
 && mkdir -p /data \
 && chown fite:fite /data
COPY --from=build /app /app
ENV PATH=/app/.venv/bin:$PATH \
    PYOPENGL_PLATFORM=osmesa \
    FITE_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/home/fite/.cache/numba \
    PYTHONUNBUFFERED=1
USER fite
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
CMD ["python", "-m", "uvicorn", "--factory", "api.http.app:app_from_env", "--host", "0.0.0.0", "--port", "8000", "--log-level", "warning", "--no-access-log", "--workers", "2"]
