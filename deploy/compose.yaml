# jointangles scaled out: nginx in front of two API replicas that share PostgreSQL (sessions, keys,
# audit) and Redis (live streams, tickets); docs/scaling.md says what lives where.
#
#   python3 -c 'import secrets; print(secrets.token_hex(32))' > deploy/audit-subject.key  # once
#   POSTGRES_PASSWORD=... JOINTANGLES_PUBLIC_URL=https://clinic.example \
#       docker compose -f deploy/compose.yaml up -d --build
#   docker compose -f deploy/compose.yaml run --rm api-1 keys create --role admin --name ops
#
# nginx listens on the host's loopback (127.0.0.1:8080, plain HTTP): put TLS in front of it as for
# one server (deploy/nginx-jointangles.conf, with proxy_pass http://127.0.0.1:8080). Any replica
# serves any request (no sticky sessions): a viewer on api-2 watches a patient ingesting on api-1
# through Redis. The replicas run `--source none` (no server camera): patients' browsers run
# MediaPipe and send landmarks (/ws/ingest); a clinic's server camera stays a single service on
# the machine it is plugged into (the top-level Dockerfile, deploy/README.md).
#
# More replicas: copy api-2 (another name and JOINTANGLES_INSTANCE) and add it to the upstream in
# deploy/nginx-scaled.conf. Validate: docker compose -f deploy/compose.yaml config

name: jointangles

x-api: &api
  build:
    context: ..
    dockerfile: Dockerfile
  image: jointangles:latest
  init: true
  command: ["serve", "--source", "none"]
  restart: unless-stopped
  depends_on:
    postgres:
      condition: service_healthy
    redis:
      condition: service_healthy
  secrets: [audit_subject_key]
  healthcheck:
    test: ["CMD", "/app/.venv/bin/python", "-c", "import json, sys, urllib.request; body = json.load(urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)); sys.exit(0 if body['status'] == 'ok' else 1)"]
    interval: 10s
    timeout: 5s
    start_period: 60s
    retries: 3

x-api-env: &api-env
  JOINTANGLES_PUBLIC_URL: ${JOINTANGLES_PUBLIC_URL:?set JOINTANGLES_PUBLIC_URL, the address browsers use}
  JOINTANGLES_DATABASE: postgresql://jointangles:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/jointangles
  JOINTANGLES_REDIS: redis://redis:6379/0
  JOINTANGLES_REDIS_PREFIX: "jointangles:"
  # Every replica of one database needs the same audit subject key (a replica with another one
  # refuses to start, docs/store.md); it stays outside the database, as a compose secret. Keep a
  # copy with the database's backups: without it old audit rows no longer match a subject query.
  JOINTANGLES_SUBJECT_KEY_FILE: /run/secrets/audit_subject_key

services:
  api-1:
    <<: *api
    environment:
      <<: *api-env
      JOINTANGLES_INSTANCE: api-1  # its name in the stream registry (and its shared-memory names)
    volumes:
      - api-1-data:/data  # exports and the first-start key file; sessions are in PostgreSQL

  api-2:
    <<: *api
    environment:
      <<: *api-env
      JOINTANGLES_INSTANCE: api-2
    volumes:
      - api-2-data:/data

  nginx:
    image: nginx:1.27-alpine
    restart: unless-stopped
    ports:
      - "127.0.0.1:8080:80"
    volumes:
      - ./nginx-scaled.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on:
      api-1:
        condition: service_healthy
      api-2:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1/health"]
      interval: 10s
      timeout: 5s
      retries: 3

  postgres:
    image: postgres:15-alpine
    restart: unless-stopped
    environment:
      POSTGRES_DB: jointangles
      POSTGRES_USER: jointangles
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "jointangles", "-d", "jointangles"]
      interval: 5s
      timeout: 5s
      retries: 10

  redis:
    image: redis:7-alpine
    restart: unless-stopped
    # Nothing in Redis outlives a restart by design (tickets, registry entries, frames in
    # flight: docs/scaling.md), so no persistence.
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

secrets:
  audit_subject_key:
    file: ./audit-subject.key  # 64 hex digits, made once (see the top of this file); never committed

volumes:
  api-1-data:
  api-2-data:
  postgres-data:
