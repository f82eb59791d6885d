#!/bin/sh
# Build and run the compose stack where a Docker daemon exists; say clearly that it skipped otherwise.
#   docker/smoke.sh        (from anywhere; exit 0: passed or skipped, 1: failed)
# Passes when both replicas report healthy (their status queryable answers through the router, with
# the health check's credentials) within the start-up time; then it stops the stack.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
if ! command -v docker >/dev/null 2>&1; then
    echo "SKIPPED: no docker command on this machine (nothing was built or run)"
    exit 0
fi
if ! docker info >/dev/null 2>&1; then
    echo "SKIPPED: no Docker daemon reachable (docker info failed; nothing was built or run)"
    exit 0
fi
compose="docker compose -f $here/compose.yaml"
trap '$compose down --remove-orphans >/dev/null 2>&1 || true' EXIT
$compose build
$compose up -d
deadline=$(( $(date +%s) + ${RTA_SMOKE_TIMEOUT:-240} ))
for svc in rta-service-1 rta-service-2; do
    while :; do
        state=$(docker inspect --format '{{.State.Health.Status}}' "$($compose ps -q "$svc")" 2>/dev/null || echo missing)
        [ "$state" = healthy ] && { echo "$svc: healthy"; break; }
        if [ "$(date +%s)" -ge "$deadline" ]; then
            echo "FAILED: $svc is $state"; $compose logs --no-color --tail 50; exit 1
        fi
        sleep 5
    done
done
echo "PASSED: router, two healthy replicas, bridge and vehicle up"
