#!/bin/sh
# The image's HEALTHCHECK: GET /healthz on the address the server listens on — the `--listen` of
# the container's command (PID 1's arguments) if it has one, else TOUCHWALKER_LISTEN — with
# every-interface addresses probed on loopback, and https when the server terminates TLS itself
# (TOUCHWALKER_TLS_CERT). A `listen` set only in a --config file is not followed.
set -euf

listen=${TOUCHWALKER_LISTEN:-127.0.0.1:8620}
if [ -r /proc/1/cmdline ]; then
  # One argument a line; `--listen ADDR` and `--listen=ADDR` both count.
  args=$(tr '\0' '\n' </proc/1/cmdline)
  previous=
  for arg in $args; do
    [ "$previous" != --listen ] || listen=$arg
    case "$arg" in --listen=*) listen=${arg#--listen=} ;; esac
    previous=$arg
  done
fi

port=${listen##*:}
host=${listen%:*}
case "$host" in
  0.0.0.0 | "") host=127.0.0.1 ;;
  "[::]") host="[::1]" ;;
esac
scheme=http
[ -z "${TOUCHWALKER_TLS_CERT:-}" ] || scheme=https
# -k: a server with its own certificate is probed by address, not by its certificate's name.
exec curl -fsS -k --max-time 2 -o /dev/null "$scheme://$host:$port/healthz"
