#!/usr/bin/env bash
# Wait until every container of the compose project is healthy; print how long it took.
# usage: docker/wait-healthy.sh COMPOSE_COMMAND...   (e.g. `docker-compose` or `docker compose -p x`)
# env:   TIMEOUT_S (default 120)
set -euo pipefail
timeout_s="${TIMEOUT_S:-120}"
t0=$(date +%s)
while :; do
  ids=$("$@" ps -q)
  [ -n "$ids" ] || { echo "!! no containers in this compose project" >&2; exit 1; }
  # shellcheck disable=SC2086
  states=$(docker inspect -f '{{.Name}} {{if .State.Health}}{{.State.Health.Status}}{{else}}{{.State.Status}}{{end}}' $ids)
  if ! grep -qv ' healthy$' <<<"$states"; then
    echo "== all healthy after $(( $(date +%s) - t0 )) s:"; sed 's|^/|   |' <<<"$states"; exit 0
  fi
  if [ $(( $(date +%s) - t0 )) -ge "$timeout_s" ]; then
    echo "!! not healthy after ${timeout_s} s:" >&2; sed 's|^/|   |' <<<"$states" >&2; exit 1
  fi
  sleep 1
done
