# A stand-in for the `postgres` image docker/compose.yaml names, built from Debian's own package
# (PostgreSQL 15 in bookworm) where no image can be pulled: the same environment (POSTGRES_USER,
# POSTGRES_PASSWORD, POSTGRES_DB), data directory and pg_isready. docker/test.sh builds it.
FROM debian:bookworm-slim
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends postgresql \
    && rm -rf /var/lib/apt/lists/* \
    && pg_lsclusters -h | while read -r version cluster _; do pg_dropcluster --stop "$version" "$cluster"; done \
    && mkdir -p /var/lib/postgresql/data /var/run/postgresql \
    && chown -R postgres:postgres /var/lib/postgresql /var/run/postgresql
COPY entrypoint.sh /usr/local/bin/postgres-entrypoint
ENV PGDATA=/var/lib/postgresql/data
VOLUME ["/var/lib/postgresql/data"]
EXPOSE 5432
# SIGINT: PostgreSQL's fast shutdown (as the official image).
STOPSIGNAL SIGINT
ENTRYPOINT ["postgres-entrypoint"]
