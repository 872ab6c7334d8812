# TouchWalker scaled out on one Docker host: three server instances behind nginx (TLS, WebSocket
# routing), PostgreSQL for the recordings and for live sessions' motion states, so a session
# survives the loss or the rolling upgrade of its instance (docs/deploy.md).
#
#   openssl ... (docker/certs/README.md)       # the proxy's certificate, once
#   export TOUCHWALKER_STUDY_TOKEN=lab-7f3a9c21 TOUCHWALKER_ADMIN_TOKEN=$(openssl rand -hex 16)
#   docker compose -f docker/compose.yaml up -d --build
#   # tablets: https://<this host>/?token=lab-7f3a9c21&participant=P07
name: touchwalker

x-server: &server
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: touchwalker-server:latest
  # The image's command, as scripts/run.sh: `touchwalker-server serve`.
  command: ["serve"]
  restart: unless-stopped
  depends_on:
    postgres:
      condition: service_healthy
  environment: &server-env
    TOUCHWALKER_RECORD: postgres://touchwalker:${POSTGRES_PASSWORD:-touchwalker}@postgres:5432/touchwalker
    TOUCHWALKER_CLUSTER: postgres://touchwalker:${POSTGRES_PASSWORD:-touchwalker}@postgres:5432/touchwalker
    TOUCHWALKER_STUDY_TOKEN: ${TOUCHWALKER_STUDY_TOKEN:?set TOUCHWALKER_STUDY_TOKEN (docs/deploy.md)}
    # /metrics and /admin/* are reached on each instance (not through the proxy) with this token.
    TOUCHWALKER_ADMIN_TOKEN: ${TOUCHWALKER_ADMIN_TOKEN:?set TOUCHWALKER_ADMIN_TOKEN (docs/deploy.md)}
    TOUCHWALKER_ALLOWED_HOSTS: ${TOUCHWALKER_PUBLIC_HOST:-localhost}
    # Every connection comes from nginx, on one of Docker's private networks: its X-Forwarded-For
    # names the client, whom the per-address and failed-token limits then count.
    TOUCHWALKER_TRUSTED_PROXIES: ${TOUCHWALKER_TRUSTED_PROXIES:-172.16.0.0/12}
    TOUCHWALKER_MAX_SESSIONS: ${TOUCHWALKER_MAX_SESSIONS:-64}
    TOUCHWALKER_THREADS: ${TOUCHWALKER_THREADS:-2}
    TOUCHWALKER_STATE_SAVE_MS: "500"
  # `docker compose stop`/`restart`/a new image: the instance drains — its sessions are saved and
  # their clients move to the other instances — then exits.
  stop_signal: SIGUSR1
  stop_grace_period: 20s

services:
  server-1:
    <<: *server
    environment:
      <<: *server-env
      TOUCHWALKER_INSTANCE: server-1
  server-2:
    <<: *server
    environment:
      <<: *server-env
      TOUCHWALKER_INSTANCE: server-2
  server-3:
    <<: *server
    environment:
      <<: *server-env
      TOUCHWALKER_INSTANCE: server-3

  postgres:
    image: postgres:16-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: touchwalker
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-touchwalker}
      POSTGRES_DB: touchwalker
    volumes:
      - recordings:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U touchwalker -d touchwalker"]
      interval: 5s
      timeout: 3s
      retries: 10

  proxy:
    image: nginx:1.28-alpine
    restart: unless-stopped
    depends_on:
      - server-1
      - server-2
      - server-3
    ports:
      - "443:443"
      - "80:80"
    volumes:
      - ./nginx/nginx.conf:/etc/nginx/nginx.conf:ro
      - ./nginx/touchwalker-locations.conf:/etc/nginx/touchwalker-locations.conf:ro
      - ./certs:/etc/nginx/certs:ro

volumes:
  recordings:
