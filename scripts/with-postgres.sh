#!/usr/bin/env bash
# Runs a command beside a throwaway PostgreSQL server: initdb in a temporary directory, started
# on a free loopback port (Unix socket in the same directory), with
#   TOUCHWALKER_TEST_POSTGRES=postgres://touchwalker@127.0.0.1:<port>/postgres
# exported for the command; stopped and removed when the command ends, whatever its outcome.
# The recording tests that use PostgreSQL run only where this variable is set.
#
#   bash scripts/with-postgres.sh cargo test --release -p touchwalker-server --test record
#
# Needs Debian's postgresql package (scripts/setup.sh installs it). As root, the server runs as
# the `postgres` user (initdb refuses root).
set -euo pipefail

PG_BIN=${PG_BIN:-$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1)}
if [ -z "$PG_BIN" ] || [ ! -x "$PG_BIN/initdb" ]; then
  echo "with-postgres.sh: no PostgreSQL server found under /usr/lib/postgresql (apt-get install postgresql)" >&2
  exit 1
fi

dir=$(mktemp -d /tmp/touchwalker-pg.XXXXXX)
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')

as_pg=()
if [ "$(id -u)" -eq 0 ]; then
  id postgres >/dev/null 2>&1 || useradd --system --home-dir /var/lib/postgresql --shell /bin/bash postgres
  chown postgres "$dir"
  as_pg=(runuser -u postgres --)
fi

stop() {
  status=$?
  "${as_pg[@]}" "$PG_BIN/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null 2>&1 || true
  rm -rf "$dir"
  exit $status
}
trap stop EXIT INT TERM

"${as_pg[@]}" "$PG_BIN/initdb" -D "$dir/data" -U touchwalker --auth=trust -E UTF8 --no-sync >"$dir/initdb.log" 2>&1 \
  || { cat "$dir/initdb.log" >&2; exit 1; }
"${as_pg[@]}" "$PG_BIN/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 30 \
  -o "-c listen_addresses=127.0.0.1 -p $port -k $dir -c max_connections=200 -c shared_buffers=128MB" start >/dev/null \
  || { cat "$dir/server.log" >&2; exit 1; }

export TOUCHWALKER_TEST_POSTGRES="postgres://touchwalker@127.0.0.1:$port/postgres"
echo "with-postgres.sh: PostgreSQL $("$PG_BIN/postgres" --version | awk '{print $3}') on 127.0.0.1:$port (data in $dir)" >&2
"$@"
