# jointangles: the web service (python -m service) in a container.
#
#   docker build --platform linux/amd64 -t jointangles .
#   docker run --rm -v jointangles-data:/data jointangles keys create --data-dir /data --role admin --name ops
#   docker run -d --name jointangles --init -p 127.0.0.1:8000:8000 -v jointangles-data:/data \
#       --shm-size=64m -e JOINTANGLES_PUBLIC_URL=https://kiosk.example.org jointangles
#
# JOINTANGLES_PUBLIC_URL is required (the service binds 0.0.0.0 here): the address browsers use,
# behind the TLS proxy (deploy/nginx-jointangles.conf). Only its Host header and Origin are
# served, besides loopback's (http://127.0.0.1:8000 through the published port, the healthcheck);
# any other Host answers 400, so a rebound DNS name reaches nothing.
#
# The first command prints an admin key once (keep it). Without it, the first start on an empty
# /data makes one and prints it in the container's log. More keys: `docker exec jointangles
# python -m service keys create --role clinician --name "Dr A"`.
#
# A camera: add `--device /dev/video0 -e JOINTANGLES_SOURCE=/dev/video0`. The user is in the
# image's `video` group (gid 44, as on Debian and Ubuntu hosts); where the host's device has
# another group, add `--group-add "$(stat -c %g /dev/video0)"`. Without a camera the default
# source `auto` falls back to the bundled demo clip. `--init` reaps what the service spawns.
#
# Shared memory: the capture worker hands rotations to the service through a ring in /dev/shm
# (docs/capture_worker.md; about 0.5 MB for the default 64 slots, plus a few semaphores). Docker's
# and Podman's default of 64 MB is ample; give it explicitly (`--shm-size=64m`, or a memory-backed
# emptyDir on /dev/shm in Kubernetes) wherever the default is smaller or IPC is private/none.
#
# x86-64 only (the ring's seqlock relies on its store ordering), hence --platform linux/amd64.

# The pages' browser libraries (MediaPipe Pose web, uPlot, msgpack, Swagger UI for /docs) from the
# npm lockfile, with its integrity hashes; only the installed files are copied into the image
# below. --ignore-scripts: none is needed (swagger-ui-dist's @scarf/scarf would phone home).
FROM node:20-bookworm-slim AS web
WORKDIR /web
COPY service/server/ui/package.json service/server/ui/package-lock.json ./
RUN npm ci --ignore-scripts --no-audit --no-fund --loglevel=error && touch node_modules/.installed

FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1

# A dedicated user (fixed uid for bind-mounted data dirs), in the `video` group for a camera.
RUN groupadd --system --gid 10001 jointangles \
    && useradd --system --uid 10001 --gid jointangles --groups video --create-home \
       --home-dir /home/jointangles --shell /usr/sbin/nologin jointangles

WORKDIR /app

# Only what the install and the service use (.dockerignore lists the same): no tests, benchmarks,
# docs, venv or data from the build machine.
COPY pyproject.toml constraints.txt README.md ./
COPY scripts/setup scripts/setup
COPY core core
COPY calibrations calibrations
COPY service service
COPY examples/squat_soma.npz examples/walk_soma.npz examples/

# The same install as README and CI: scripts/setup makes /app/.venv with the pinned versions
# (MediaPipe with --no-deps). Owned by root, so the service cannot change its own code. The wheels
# bundle their native libraries; the slim base's libc, libstdc++ and zlib are all they need.
# It also copies MediaPipe's lite and heavy pose models from the web stage's @mediapipe/pose into
# the installed mediapipe package (the wheel bundles only the full model), so that
# JOINTANGLES_ESTIMATOR=mediapipe:lite or mediapipe:heavy run offline too.
COPY --from=web /web/node_modules service/server/ui/node_modules
RUN PIP_NO_CACHE_DIR=1 scripts/setup \
    && mkdir /data && chown jointangles:jointangles /data

ENV PATH=/app/.venv/bin:$PATH \
    MPLCONFIGDIR=/tmp/matplotlib \
    JOINTANGLES_DATA_DIR=/data \
    JOINTANGLES_HOST=0.0.0.0 \
    JOINTANGLES_PORT=8000
# JOINTANGLES_HOST=0.0.0.0: inside a container, "all interfaces" means the container's own network
# namespace, and only what `docker run -p` publishes is reachable from outside (publish it on the
# host's loopback, -p 127.0.0.1:8000:8000, behind a TLS proxy: deploy/README.md). Outside
# containers the service's default stays 127.0.0.1. --no-auth is refused on 0.0.0.0, so create an
# API key (above); 0.0.0.0 also needs JOINTANGLES_PUBLIC_URL (above): the service will not start
# without it. Other names or origins the pages are reached under go in JOINTANGLES_ALLOWED_ORIGINS.

# The database and exports (a bind-mounted host directory must be writable by uid 10001).
VOLUME ["/data"]
EXPOSE 8000

# Numeric, so that Kubernetes (runAsNonRoot) can tell it is not root; no ":gid", because with an
# explicit group the runtime drops the supplementary groups (video) from /etc/group.
USER 10001

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["/app/.venv/bin/python", "-c", "import json, os, sys, urllib.request; port = os.environ.get('JOINTANGLES_PORT', '8000'); body = json.load(urllib.request.urlopen(f'http://127.0.0.1:{port}/health', timeout=4)); sys.exit(0 if body['status'] == 'ok' else 1)"]

# `docker run IMAGE` serves; `docker run IMAGE keys create ...`, `... --check-config` and the other
# commands of `python -m service` work the same way.
ENTRYPOINT ["/app/.venv/bin/python", "-m", "service"]
CMD ["serve"]
