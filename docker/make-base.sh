#!/usr/bin/env bash
# Provide the Docker base image: pulled where a registry answers, else built locally (our machines have none).
#
# A Debian bookworm minbase root (its python3 is 3.11) made by debootstrap and loaded with `docker import`,
# tagged under the name that docker/Dockerfile's ARG BASE_IMAGE defaults to: the same Dockerfile then
# builds from the public image elsewhere and from this one here. Needs root, debootstrap and a Debian mirror.
#
# usage: docker/make-base.sh [TAG]      (TAG defaults to python:3.11-slim-bookworm)
set -euo pipefail

tag="${1:-python:3.11-slim-bookworm}"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
# Python, plus the runtime libraries that the pinned wheels link against but don't bundle (Pinocchio: libgomp,
# Boost: libquadmath; pyrealsense2, in the bridge image: libusb-1.0 and libudev). docker/Dockerfile installs the
# same on the public image, where they are missing too.
packages="python3,python3-venv,python3-pip,libgomp1,libquadmath0,libusb-1.0-0,libudev1"

if docker image inspect "$tag" >/dev/null 2>&1; then
  echo "== base image $tag exists: skip (docker rmi $tag to rebuild)"
  exit 0
fi
# Where a registry is reachable, the public image is the base; only build one when it cannot be pulled.
if timeout 120 docker pull -q "$tag" >/dev/null 2>&1; then
  echo "== pulled $tag"
  exit 0
fi
echo "== $tag cannot be pulled (no registry): building it locally"
command -v debootstrap >/dev/null || { echo "!! debootstrap not found (apt-get install debootstrap)" >&2; exit 1; }
[ "$(id -u)" = 0 ] || { echo "!! debootstrap needs root" >&2; exit 1; }

root="$(mktemp -d /var/tmp/cobotguard-base.XXXXXX)"
trap 'umount -R "$root/proc" "$root/sys" 2>/dev/null || true; rm -rf "$root"' EXIT

echo "== debootstrap bookworm minbase into $root from $mirror"
t0=$(date +%s)
debootstrap --variant=minbase --include="$packages" bookworm "$root" "$mirror" >/dev/null
echo "== debootstrap took $(( $(date +%s) - t0 )) s"

# Slim the root: the package caches, lists, docs and locales are dead weight in a runtime base.
chroot "$root" apt-get clean
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/log/*.log \
       "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/usr/share/locale/*

# Same runtime defaults as the public python image, so the Dockerfile needs no branch per base.
tar -C "$root" --numeric-owner -c . | docker import \
  --change 'ENV LANG=C.UTF-8' \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["python3"]' \
  - "$tag" >/dev/null
echo "== imported $tag: $(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}')"
