#!/usr/bin/env bash
# Builds the fairgne runtime image without any container registry: the path for this
# project's machines and CI, and for air-gapped users.
#
#   deploy/offline-image.sh              # then: docker compose -f deploy/docker-compose.yml up
#
# 1. `cargo build --release --locked --bins` of the four binaries on this host (reuses
#    target/, so it is a no-op when they are fresh);
# 2. a base image from Debian's packages, not from a registry: a minimal root filesystem
#    made with `debootstrap --variant=minbase` (plus curl, for the healthchecks), cached as
#    a tarball under target/docker-cache/ and turned into an image with `docker import`,
#    tagged by the tarball's hash (so an unchanged tarball is imported once);
# 3. `docker build -f deploy/Dockerfile.runtime --build-arg RUNTIME_IMAGE=<that base>` on
#    a small context holding only the binaries and deploy/image/;
# 4. a smoke test inside the image, with no network: every binary links (ldd), and
#    --version runs.
#
# Idempotent: re-running reuses the cached tarball, the imported base and Docker's layer
# cache. Environment:
#   FAIRGNE_IMAGE          image to produce                [fairgne:latest]
#   FAIRGNE_DEBIAN_SUITE   Debian release of the base      [the host's, else bookworm]
#   FAIRGNE_DEBIAN_MIRROR  where debootstrap gets packages [the host's own apt source]
#                          (air-gapped: a local mirror, e.g. file:///srv/debian)
#   FAIRGNE_ROOTFS_TAR     use this root filesystem tarball instead of running debootstrap
#                          (air-gapped: make it once elsewhere with this script and copy
#                          target/docker-cache/debian-*.tar over)
#   FAIRGNE_CACHE_DIR      cache folder                    [target/docker-cache]
#   FAIRGNE_SKIP_CARGO=1   take target/release as it is (CI that has just built)
# The binaries link glibc dynamically: the base must be the host's Debian release or newer;
# step 4 fails loudly otherwise.
set -euo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

image=${FAIRGNE_IMAGE:-fairgne:latest}
# The default is the mirror this host's apt already uses (deb822 `URIs:` or a
# sources.list `deb` line), so the image comes from the same place as the host's packages.
host_mirror() {
  local f
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -r "$f" ] && awk '/^URIs:/ {print $2; exit}' "$f" && return 0
  done
  if [ -r /etc/apt/sources.list ]; then
    awk '$1 == "deb" {print ($2 ~ /^\[/ ? $3 : $2); exit}' /etc/apt/sources.list
  fi
  return 0
}
mirror=${FAIRGNE_DEBIAN_MIRROR:-$(host_mirror | awk 'NR == 1')}
# Empty: debootstrap's own default mirror.
mirror_arg=()
[ -n "$mirror" ] && mirror_arg=("$mirror")
cache=${FAIRGNE_CACHE_DIR:-$repo/target/docker-cache}
bins=(fairgne-dual-coordinator fairgne-learner fairgne-actor fairgne)
# Packages beyond minbase: curl is the healthchecks' HTTP/2 client.
include=curl

log() { printf '[offline-image %4ss] %s\n' "$SECONDS" "$*"; }
die() {
  printf 'offline-image: error: %s\n' "$*" >&2
  exit 1
}

if [[ -n ${FAIRGNE_DEBIAN_SUITE:-} ]]; then
  suite=$FAIRGNE_DEBIAN_SUITE
elif [[ -r /etc/os-release ]] && grep -q '^ID=debian' /etc/os-release; then
  # shellcheck disable=SC1091 # the host's file, read at run time
  suite=$(. /etc/os-release && echo "${VERSION_CODENAME:-bookworm}")
else
  suite=bookworm
fi

command -v docker >/dev/null || die "docker is not on PATH"
docker info >/dev/null 2>&1 || die "no Docker engine answers (docker info failed)"

# 1. binaries -----------------------------------------------------------------------------
if [[ ${FAIRGNE_SKIP_CARGO:-0} == 1 ]]; then
  log "FAIRGNE_SKIP_CARGO=1: using target/release as it is"
else
  pkgs=()
  # Each binary's package is its own name, but for the learner's (fairgne-learner-service).
  for b in "${bins[@]}"; do
    [[ $b == fairgne-learner ]] && pkgs+=(-p fairgne-learner-service) || pkgs+=(-p "$b")
  done
  log "cargo build --release --locked --bins ${pkgs[*]}"
  cargo build --release --locked --bins "${pkgs[@]}"
fi
for b in "${bins[@]}"; do
  [[ -x target/release/$b ]] || die "target/release/$b is missing"
done

# 2. base image ---------------------------------------------------------------------------
mkdir -p "$cache"
if [[ -n ${FAIRGNE_ROOTFS_TAR:-} ]]; then
  tarball=$FAIRGNE_ROOTFS_TAR
  [[ -r $tarball ]] || die "FAIRGNE_ROOTFS_TAR=$tarball is not readable"
  log "root filesystem: $tarball (given)"
else
  tarball=$cache/debian-$suite-minbase-${include//,/-}.tar
  if [[ -s $tarball ]]; then
    log "root filesystem: $tarball (cached)"
  else
    [[ $(id -u) == 0 ]] || die "debootstrap needs root: run as root, or set FAIRGNE_ROOTFS_TAR"
    if ! command -v debootstrap >/dev/null; then
      log "installing debootstrap (apt-get)"
      apt-get install -y --no-install-recommends debootstrap >/dev/null ||
        { apt-get update >/dev/null && apt-get install -y --no-install-recommends debootstrap >/dev/null; }
    fi
    rootfs=$cache/rootfs-$suite.tmp
    # A failed earlier run may have left the chroot's /proc mounted; never rm through it.
    if mountpoint -q "$rootfs/proc" 2>/dev/null; then umount "$rootfs/proc"; fi
    rm -rf "$rootfs"
    log "debootstrap --variant=minbase --include=$include $suite from ${mirror:-the default mirror of debootstrap}"
    debootstrap --variant=minbase --include="$include" "$suite" "$rootfs" "${mirror_arg[@]}" \
      >"$cache/debootstrap-$suite.log" 2>&1 ||
      die "debootstrap failed; see $cache/debootstrap-$suite.log"
    # What a container never needs: package caches and lists, docs, man pages, locales.
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
      "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
      "$rootfs"/usr/share/locale/* "$rootfs"/var/log/*.log "$rootfs"/var/log/apt/*
    log "packing $tarball"
    # /dev, /proc and /sys are provided by the container runtime; numeric owners so the
    # image does not depend on this host's user names.
    tar --numeric-owner --exclude=./dev/* --exclude=./proc/* --exclude=./sys/* \
      -C "$rootfs" -cf "$tarball.tmp" .
    mv "$tarball.tmp" "$tarball"
    rm -rf "$rootfs"
  fi
fi
sum=$(sha256sum "$tarball" | cut -c1-12)
base=fairgne-base:$suite-$sum
if docker image inspect "$base" >/dev/null 2>&1; then
  log "base image $base (present)"
else
  log "docker import $tarball -> $base"
  # An imported image has no config at all: give it the usual PATH.
  docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["/bin/bash"]' \
    --message "debootstrap --variant=minbase --include=$include $suite" \
    "$tarball" "$base" >/dev/null
fi

# 3. runtime image ------------------------------------------------------------------------
ctx=$cache/context
rm -rf "$ctx"
mkdir -p "$ctx/bin" "$ctx/image"
for b in "${bins[@]}"; do
  # Hard links when possible: the binaries are tens of MB and the context is re-made each run.
  ln -f "target/release/$b" "$ctx/bin/$b" 2>/dev/null || cp "target/release/$b" "$ctx/bin/$b"
done
cp deploy/image/* "$ctx/image/"
revision=$(git -C "$repo" describe --always --dirty 2>/dev/null || echo unknown)
log "docker build -f deploy/Dockerfile.runtime --build-arg RUNTIME_IMAGE=$base -t $image"
previous=$(docker image inspect --format '{{.Id}}' "$image" 2>/dev/null || true)
docker build -f deploy/Dockerfile.runtime \
  --build-arg "RUNTIME_IMAGE=$base" \
  --label "org.opencontainers.image.revision=$revision" \
  --label "org.opencontainers.image.base.name=$base" \
  -t "$image" "$ctx"
# Re-runs would otherwise pile up the untagged images they replace.
if [[ -n $previous && $previous != "$(docker image inspect --format '{{.Id}}' "$image")" ]] &&
  [[ $(docker image inspect --format '{{len .RepoTags}}' "$previous" 2>/dev/null) == 0 ]]; then
  docker image rm "$previous" >/dev/null 2>&1 || log "kept the replaced image $previous (in use)"
fi

# 4. smoke test ---------------------------------------------------------------------------
# Host-built binaries against the image's glibc: ldd names a missing library or symbol
# version ("not found"), which is how a base older than the host fails.
for b in "${bins[@]}"; do
  out=$(docker run --rm --network none "$image" ldd "/usr/local/bin/$b" 2>&1) ||
    die "ldd $b failed inside $image: $out"
  if grep -q 'not found' <<<"$out"; then
    die "$b does not link inside $image (base older than the build host?): $out"
  fi
done
log "in the image: all ${#bins[@]} binaries link"
# stdout only: iceoryx2 warns on stderr that it runs without a config file.
for b in "${bins[@]}"; do
  out=$(docker run --rm --network none "$image" "$b" --version 2>"$cache/smoke.err") ||
    die "$b --version failed inside $image: $out $(cat "$cache/smoke.err")"
  log "in the image: $out"
done
size=$(docker image inspect --format '{{.Size}}' "$image")
log "done: $image ($((size / 1000000)) MB, base $base, revision $revision)"
