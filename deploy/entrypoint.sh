#!/bin/sh
# Entrypoint of every container: secrets live in files (the fleet-secrets volume, docs/security.md);
# a service that wants one in its environment names the file, and this exports it, then runs the command.
set -e
if [ -n "${FLEET_API_TOKEN_FILE:-}" ] && [ -z "${FLEET_API_TOKEN:-}" ]; then
    FLEET_API_TOKEN="$(cat "$FLEET_API_TOKEN_FILE")"
    export FLEET_API_TOKEN
fi
exec "$@"
