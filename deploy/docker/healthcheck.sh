#!/bin/sh
# Container HEALTHCHECK: grpc.health.v1.Health/Check for service "" on the server's own gRPC port.
# The port follows EVADRIVE_ADDR (default 0.0.0.0:50051); with EVADRIVE_TLS_CERT set the probe
# speaks TLS without verifying (it talks to its own container). The health service stays open
# when EVADRIVE_AUTH_TOKEN is set, so no token is needed.
set -eu
addr="${EVADRIVE_ADDR:-0.0.0.0:50051}"
port="${addr##*:}"
set -- "-addr=127.0.0.1:${port}" -connect-timeout=2s -rpc-timeout=2s
if [ -n "${EVADRIVE_TLS_CERT:-}" ]; then
  set -- "$@" -tls -tls-no-verify
fi
exec "${GRPC_HEALTH_PROBE:-grpc_health_probe}" "$@"
