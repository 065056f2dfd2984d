#!/usr/bin/env bash
# Writes an nginx config for the session-affine proxy: render_nginx.sh LISTEN PREFIX HOST:PORT...
#   LISTEN   where nginx listens for gRPC clients (host:port)
#   PREFIX   an existing directory for nginx's pid, logs and temp files
#   HOST:PORT every depth_server replica
# Prints the config on stdout; run it with: nginx -p PREFIX -e PREFIX/error.log -c FILE -g 'daemon off;'
set -euo pipefail
if [ $# -lt 3 ]; then
  echo "usage: $0 LISTEN PREFIX HOST:PORT [HOST:PORT...]" >&2
  exit 2
fi
listen=$1 prefix=$2
shift 2
servers=""
for r in "$@"; do
  # Down after one refused connection, retried after 10 s.
  servers+="    server $r max_fails=1 fail_timeout=10s;"$'\n'
done
template="$(dirname "$0")/nginx.conf.template"
while IFS= read -r line; do
  case "$line" in
    @SERVERS@) printf '%s' "$servers" ;;
    *) line=${line//@PREFIX@/$prefix}; printf '%s\n' "${line//@LISTEN@/$listen}" ;;
  esac
done < "$template"
