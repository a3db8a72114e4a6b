#!/usr/bin/env bash
# The certificates of compose.yaml: a private CA, the coordinator's (CN crystalbox-coordinator,
# SAN DNS:coordinator, the compose service name the workers connect to) and the workers'
# (CN crystalbox-worker), as deploy/bus/router.toml and worker.toml expect them.
#
#   deploy/container/make-compose-certs.sh [OUT_DIR]        (default deploy/container/certs)
#
# The containers run as the image's `crystalbox` user, which does not own these files on
# the host, so the two keys are made readable (0644) inside a directory only you can enter
# (0700): compose mounts each file into its container; ca.key stays here (0600), unmounted.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
out=${1:-$here/certs}
bash "$here/../make-certs.sh" "$out" \
    "coordinator:crystalbox-coordinator:DNS:coordinator,DNS:localhost,IP:127.0.0.1" \
    "worker:crystalbox-worker:DNS:localhost,IP:127.0.0.1"
chmod 0700 "$out"
chmod 0644 "$out/coordinator.key" "$out/worker.key"
echo "compose certificates in $out (keys readable by the containers' user; the directory is yours alone)"
