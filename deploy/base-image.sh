#!/bin/sh
# Build the deployment's base image from Debian packages, for a machine whose container engine
# cannot pull one (no registry reachable: behind a firewall, or this project's CI host).
#
#   deploy/base-image.sh [TAG]          (default tag: tvf-base:bookworm; run as root)
#
# debootstrap's minimal bookworm with python3 and its venv module, imported as an image. The image
# is keyed by its tag: an existing one is kept (delete it to rebuild). Needs the Debian mirror only
# (DEBIAN_MIRROR, default http://deb.debian.org/debian); installs debootstrap when it is missing.
set -eu
TAG=${1:-tvf-base:bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
ENGINE=${ENGINE:-docker}

if "$ENGINE" image inspect "$TAG" >/dev/null 2>&1; then
    echo "base-image: $TAG exists"
    exit 0
fi
if ! command -v debootstrap >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap
fi
root=$(mktemp -d /var/tmp/tvf-base.XXXXXX)
trap 'rm -rf "$root"' EXIT
echo "base-image: debootstrap bookworm from $MIRROR into $root"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$root" "$MIRROR"
# an image, not a machine: no package lists or caches, no machine id
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb
: > "$root/etc/machine-id"
tar -C "$root" --numeric-owner -c . | "$ENGINE" import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8' \
    --change 'CMD ["/bin/bash"]' - "$TAG"
echo "base-image: built $TAG ($("$ENGINE" image inspect -f '{{.Size}}' "$TAG") bytes)"
