#!/bin/sh
# The base image where no registry image can be pulled: Debian bookworm with Python 3, straight from the Debian
# archive (debootstrap), imported into the local Docker.
#
#   deploy/container/build-base.sh [IMAGE]      (default cellguard-base:bookworm; kept when it exists)
#
# Needs root, debootstrap and a running dockerd; takes about a minute.
set -eu
image=${1:-cellguard-base:bookworm}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
if docker image inspect "$image" >/dev/null 2>&1; then
    echo "$image is there"
    exit 0
fi
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates bookworm "$root" "$mirror" >"$root.log" 2>&1 \
    || { tail -20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
rm -f "$root.log"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | docker import -c 'ENV LANG=C.UTF-8' - "$image" >/dev/null
echo "$image built"
