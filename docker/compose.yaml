# TouchWalker scaled out on one Docker (or podman) host: three server instances behind nginx (TLS,
# WebSocket routing), PostgreSQL for the recordings and for live sessions' motion states, so a
# session survives the loss or the rolling upgrade of its instance (docs/deploy.md).
#
#   openssl ... (docker/certs/README.md)       # the proxy's certificate, once
#   export TOUCHWALKER_STUDY_TOKEN=lab-7f3a9c21 TOUCHWALKER_ADMIN_TOKEN=$(openssl rand -hex 16)
#   docker compose -f docker/compose.yaml up -d --build
#   # tablets: https://<this host>/?token=lab-7f3a9c21&participant=P07
#
# Every container has a fixed address on the network `touchwalker` (172.30.86.0/24): nginx names
# the instances by address (docker/nginx/nginx.conf), so it needs no DNS resolver and starts while
# an instance is down, and the instances trust that subnet as their proxy. To use another subnet,
# change it here (the subnet, every ipv4_address, TOUCHWALKER_TRUSTED_PROXIES) and in nginx.conf.
name: touchwalker

x-server: &server
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: runtime
  image: ${TOUCHWALKER_IMAGE:-touchwalker-server:latest}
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
    # Every connection comes from nginx on the network below: its X-Forwarded-For names the
    # client, whom the per-address and failed-token limits then count.
    TOUCHWALKER_TRUSTED_PROXIES: 172.30.86.0/24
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
    networks:
      touchwalker:
        ipv4_address: 172.30.86.11
  server-2:
    <<: *server
    environment:
      <<: *server-env
      TOUCHWALKER_INSTANCE: server-2
    networks:
      touchwalker:
        ipv4_address: 172.30.86.12
  server-3:
    <<: *server
    environment:
      <<: *server-env
      TOUCHWALKER_INSTANCE: server-3
    networks:
      touchwalker:
        ipv4_address: 172.30.86.13

  postgres:
    # Where no image can be pulled, docker/test.sh builds a stand-in from Debian's packages
    # (docker/standins/postgres) and names it here.
    image: ${TOUCHWALKER_POSTGRES_IMAGE:-postgres:16-bookworm}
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
    networks:
      touchwalker:
        ipv4_address: 172.30.86.5

  proxy:
    image: ${TOUCHWALKER_NGINX_IMAGE:-nginx:1.28-alpine}
    restart: unless-stopped
    depends_on:
      - server-1
      - server-2
      - server-3
    # [address:]port on the host, e.g. 127.0.0.1:8443 to publish on loopback only.
    ports:
      - "${TOUCHWALKER_HTTPS_PORT:-443}:443"
      - "${TOUCHWALKER_HTTP_PORT:-80}:80"
    volumes:
      - ./nginx/nginx.conf:/etc/nginx/nginx.conf:ro
      - ./nginx/touchwalker-locations.conf:/etc/nginx/touchwalker-locations.conf:ro
      - ${TOUCHWALKER_CERTS:-./certs}:/etc/nginx/certs:ro
    networks:
      touchwalker:
        ipv4_address: 172.30.86.2

networks:
  touchwalker:
    ipam:
      config:
        - subnet: 172.30.86.0/24

volumes:
  recordings:
