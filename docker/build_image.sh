#!/usr/bin/env bash
# Build docker/Dockerfile for real on a machine without a container engine or registry access, and run
# the image on the embedded default: /healthz, an import of the shipped base (assets/), an act.
#
# buildah (Debian's package) builds and runs it with chroot isolation and the host's network. The base
# image (python:3.11-slim-bookworm) cannot be pulled here, so a Debian bookworm root made by
# debootstrap, with Python 3.11, stands in for it through the Dockerfile's PYTHON_IMAGE argument. The
# CPU torch wheel comes from this machine's wheel directory (pip's find-links), mounted into the build
# and named by TORCH_WHEELS; the machine's resolver configuration and CA bundle are mounted too, so pip
# and apt reach their indexes. Needs root, buildah and debootstrap (apt-get install buildah debootstrap).
#
#   nice -n 10 docker/build_image.sh            # build (minutes), then run the checks
#   docker/build_image.sh --run-only            # the checks on the image built last
#
# Settings (environment): CLARE_IMAGE_WORK (scratch: the debootstrap root and logs; /var/tmp/clare-image),
# WHEELS (the directory holding the torch wheel; pip's find-links), DEBIAN_MIRROR, PORT (the API's, on
# loopback). Prints one "== " line per step and "image checks passed" at the end; docs/deploy.md records
# its last run.
set -euo pipefail
cd "$(dirname "$0")/.."

WORK=${CLARE_IMAGE_WORK:-/var/tmp/clare-image}
WHEELS=${WHEELS:-$(pip config get global.find-links 2>/dev/null || echo /opt/wheels)}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
PORT=${PORT:-18765}
BASE=localhost/clare-python-base:bookworm
IMAGE=localhost/clare:built
export BUILDAH_ISOLATION=chroot

log() { printf '== %s %s\n' "$(date -u +%H:%M:%S)" "$*"; }
mkdir -p "$WORK"

if [ "${1:-}" != "--run-only" ]; then
  if [ ! -x "$WORK/root/usr/bin/python3" ]; then
    log "debootstrap: a Debian bookworm root with Python 3.11 in $WORK/root"
    rm -rf "$WORK/root"
    debootstrap --variant=minbase \
      --include=python3,python3-venv,python-is-python3,ca-certificates \
      bookworm "$WORK/root" "$MIRROR" >"$WORK/debootstrap.log" 2>&1
    # What python:3.11-slim-bookworm gives an image beyond the packages: a UTF-8 locale, apt's sources.
    printf 'deb %s bookworm main\ndeb %s bookworm-updates main\n' "$MIRROR" "$MIRROR" \
      >"$WORK/root/etc/apt/sources.list"
  fi
  log "the base image $BASE from that root"
  tar -C "$WORK/root" -cf "$WORK/root.tar" .
  base=$(buildah from scratch)
  buildah add "$base" "$WORK/root.tar" / >/dev/null
  buildah config --env LANG=C.UTF-8 --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    --cmd python3 "$base"
  buildah commit --quiet --rm "$base" "$BASE" >/dev/null
  rm -f "$WORK/root.tar"

  log "buildah bud docker/Dockerfile (torch from $WHEELS); log in $WORK/build.log"
  buildah bud --isolation chroot --layers=false \
    --build-arg PYTHON_IMAGE="$BASE" \
    --build-arg TORCH_WHEELS=/wheels \
    --volume "$WHEELS":/wheels:ro \
    --volume /etc/resolv.conf:/etc/resolv.conf:ro \
    --volume /etc/ssl/certs/ca-certificates.crt:/etc/ssl/certs/ca-certificates.crt:ro \
    -f docker/Dockerfile -t "$IMAGE" . >"$WORK/build.log" 2>&1 \
    || { tail -40 "$WORK/build.log"; exit 1; }
  log "built: $(buildah images --format '{{.Name}}:{{.Tag}} {{.Size}}' "$IMAGE")"
fi

log "running the image ($IMAGE, chroot isolation, host network) on the embedded default"
ctr=$(buildah from "$IMAGE")
serve=""
cleanup() {
  [ -n "$serve" ] && kill -- "-$serve" 2>/dev/null || true
  buildah rm "$ctr" >/dev/null 2>&1 || true
}
trap cleanup EXIT
# The image's own command line, on a loopback port; its key made the way an operator makes one.
key=$(buildah run "$ctr" -- clare keys create --role admin | tail -1)
setsid buildah run "$ctr" -- clare serve --host 127.0.0.1 --port "$PORT" >"$WORK/serve.log" 2>&1 &
serve=$!
for _ in $(seq 180); do
  curl -fsS "http://127.0.0.1:$PORT/healthz" >/dev/null 2>&1 && break
  sleep 1
done
log "/healthz: $(curl -fsS "http://127.0.0.1:$PORT/healthz")"
# The shipped base and an act, through the image's own client, inside the image.
buildah run --env CLARE_KEY="$key" --env CLARE_URL="http://127.0.0.1:$PORT" "$ctr" -- python - <<'EOF'
import os
from pathlib import Path

from clare_client import ClareClient

base = Path("/app/assets/base-tiny-state")
with ClareClient(os.environ["CLARE_URL"], os.environ["CLARE_KEY"], timeout=120) as client:
    policy = client.import_policy("base", base, description="image check")
    print(f"imported {policy.name!r} (version {policy.current_version}) from {base}")
    answer = client.act("base", [0.0] * 39, task="reach", seed=1)
    print(f"act answered: version {answer.model_version}, actions {answer.actions.shape}")
EOF
log "/readyz: $(curl -sS "http://127.0.0.1:$PORT/readyz")"
log "image checks passed"
