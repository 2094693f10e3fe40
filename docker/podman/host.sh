#!/usr/bin/env bash
# docker/compose.yaml on a host with no Docker engine, no image registry and no systemd (CI):
# Debian's podman serves the Docker API that Compose v2's own binary talks to.
#
#   docker/podman/host.sh install            # Debian packages (as root; nothing if all there)
#   docker/podman/host.sh base               # localhost/wmr-python:bookworm, from Debian's packages
#   docker/podman/host.sh build [TAG [TARGET]]  # the project image (default localhost/wmr-dob:latest;
#                                            # TARGET simavr: the real-firmware variant, e.g.
#                                            # host.sh build localhost/wmr-dob:simavr simavr)
#   docker/podman/host.sh start DIR [PROJECT]  # API socket DIR/podman.sock + the health-check loop
#   docker/podman/host.sh stop DIR           # stops what `start DIR` started
#   docker/podman/host.sh mirror             # the Debian mirror apt uses here
#
# Then: DOCKER_HOST=unix://DIR/podman.sock docker-compose -f docker/compose.yaml ...
# Every setting and the reason for it: docker/README.md ("Without Docker: podman").
set -euo pipefail

HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
# Our containers.conf (ulimits, runc), unless the caller names another.
export CONTAINERS_CONF="${CONTAINERS_CONF:-$HERE/containers.conf}"
SUITE=bookworm
PYTHON_IMAGE="${WMR_PYTHON_IMAGE:-localhost/wmr-python:$SUITE}"
PACKAGES=(podman runc debootstrap iptables)

die() { echo "host.sh: $*" >&2; exit 1; }

cmd_install() {
  local missing=()
  command -v podman >/dev/null || missing+=(podman)
  command -v runc >/dev/null || missing+=(runc)
  command -v debootstrap >/dev/null || missing+=(debootstrap)
  # netavark (podman's network backend) sets up the bridge and port forwarding with iptables
  command -v iptables >/dev/null || missing+=(iptables)
  [ "${#missing[@]}" -eq 0 ] && return 0
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    die "missing ${missing[*]}: install them (Debian: apt-get install ${PACKAGES[*]}) or run as root"
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
}

# The first `deb` source of $SUITE in apt's configuration (deb822 .sources or one-line lists):
# the base image comes from the mirror this host already trusts, never a hard-coded one.
cmd_mirror() {
  local f uri=""
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    uri=$(awk -v suite="$SUITE" '
      function flush() { if (deb && has && u != "" && !found) { print u; found = 1 } deb = 0; has = 0; u = "" }
      /^[[:space:]]*$/ { flush(); next }
      /^[[:space:]]*#/ { next }
      tolower($1) == "types:" { for (i = 2; i <= NF; i++) if ($i == "deb") deb = 1 }
      tolower($1) == "uris:" { u = $2 }
      tolower($1) == "suites:" { for (i = 2; i <= NF; i++) if ($i == suite) has = 1 }
      tolower($1) == "enabled:" && tolower($2) == "no" { deb = 0 }
      END { flush() }' "$f")
    [ -n "$uri" ] && break
  done
  if [ -z "$uri" ]; then
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
      [ -f "$f" ] || continue
      uri=$(sed -e 's/\[[^]]*\]//' "$f" | awk -v suite="$SUITE" '$1 == "deb" && $3 == suite { print $2; exit }')
      [ -n "$uri" ] && break
    done
  fi
  [ -n "$uri" ] || die "no 'deb ... $SUITE' source in /etc/apt/sources.list{,.d/}: cannot pick a mirror"
  echo "$uri"
}

# A base image with no registry: debootstrap's minimal Debian plus python3 and python3-venv
# (what the Dockerfile's stages use: python3 -m venv, groupadd/useradd), imported into podman.
cmd_base() {
  if podman image exists "$PYTHON_IMAGE"; then
    echo "host.sh: $PYTHON_IMAGE already built (podman rmi it to rebuild)"
    return 0
  fi
  local mirror rootfs
  mirror=$(cmd_mirror)
  rootfs=$(mktemp -d /var/tmp/wmr-rootfs.XXXXXX)
  echo "host.sh: debootstrap --variant=minbase $SUITE from $mirror"
  debootstrap --variant=minbase --include=python3,python3-venv "$SUITE" "$rootfs" "$mirror" \
    >"$rootfs.log" 2>&1 || { tail -20 "$rootfs.log" >&2; die "debootstrap failed (log: $rootfs.log)"; }
  rm -f "$rootfs.log"
  # no package caches or lists in the image; apt inside it is never used
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/log/*.log
  tar --numeric-owner -C "$rootfs" -c . |
    podman import --change 'CMD ["python3"]' --message "debootstrap --variant=minbase $SUITE + python3" - "$PYTHON_IMAGE"
  rm -rf "$rootfs"
}

# The host's pip settings that the build's pip needs too, passed so that nothing of them stays
# in the published image: the CA bundle (a TLS-inspecting proxy re-signs PyPI's certificate) as
# a build secret, the index URLs as build arguments of the throw-away build stage.
# pip_setting ENVVAR KEY: the environment's value, else pip's configuration's (any file), with
# file: URLs left out: they are this host's folders, which the build cannot see.
pip_setting() {
  local v="${!1:-}" u out=()
  [ -n "$v" ] || v=$(python3 -m pip config list 2>/dev/null | sed -n "s/^[a-z_:]*\.$2='\(.*\)'\$/\1/p" | tail -n 1)
  for u in $v; do
    case "$u" in file:*|/*) ;; *) out+=("$u") ;; esac
  done
  echo "${out[*]}"
}

cmd_build() {
  local tag="${1:-localhost/wmr-dob:latest}" target="${2:-}" args=() ca index extra
  [ -z "$target" ] || args+=(--target "$target")
  podman image exists "$PYTHON_IMAGE" || die "$PYTHON_IMAGE is missing: run '$0 base' first"
  ca="${PIP_CERT:-$(python3 -m pip config list 2>/dev/null | sed -n "s/^[a-z_:]*\.cert='\(.*\)'\$/\1/p" | tail -n 1)}"
  [ -n "$ca" ] || ca="${REQUESTS_CA_BUNDLE:-${SSL_CERT_FILE:-}}"
  [ -n "$ca" ] || [ ! -f /etc/ssl/certs/ca-certificates.crt ] || ca=/etc/ssl/certs/ca-certificates.crt
  [ -z "$ca" ] || [ -f "$ca" ] || die "pip's CA bundle $ca does not exist"
  [ -z "$ca" ] || args+=(--secret "id=pip_cert,src=$ca" --build-arg PIP_CERT=/run/secrets/pip_cert)
  index=$(pip_setting PIP_INDEX_URL index-url)
  extra=$(pip_setting PIP_EXTRA_INDEX_URL extra-index-url)
  [ -z "$index" ] || args+=(--build-arg "PIP_INDEX_URL=$index")
  [ -z "$extra" ] || args+=(--build-arg "PIP_EXTRA_INDEX_URL=$extra")
  # podman's own builder: Compose's default one would pull a BuildKit image from a registry.
  # Layers are cached in podman's store, so a rebuild after a code change redoes only the
  # project's own layer (the Dockerfile installs the dependencies first).
  podman build --layers --format docker --build-arg "PYTHON_IMAGE=$PYTHON_IMAGE" "${args[@]}" \
    -t "$tag" -f "$ROOT/Dockerfile" "$ROOT"
}

cmd_start() {
  local dir="${1:?usage: host.sh start DIR [PROJECT]}" project="${2:-}"
  mkdir -p "$dir"
  [ ! -e "$dir/service.pid" ] || die "$dir already has a service (host.sh stop $dir first)"
  # The Docker-compatible API on a socket of our own (no systemd socket activation here);
  # --time 0: it stays until stopped, however long a build or a test pauses.
  podman system service --time 0 "unix://$dir/podman.sock" >"$dir/service.log" 2>&1 &
  echo $! >"$dir/service.pid"
  local i
  for i in $(seq 1 100); do
    [ -S "$dir/podman.sock" ] && break
    kill -0 "$(cat "$dir/service.pid")" 2>/dev/null || { cat "$dir/service.log" >&2; die "podman system service exited"; }
    sleep 0.1
  done
  [ -S "$dir/podman.sock" ] || die "no socket $dir/podman.sock after 10 s"
  # Podman schedules health checks with systemd timers; without systemd nothing runs them, and
  # every container stays "starting" forever. This loop runs them: every 10 s, every 2 s during
  # a container's 30 s start period, one check per container at a time (healthcheck-loop.sh).
  nohup bash "$HERE/healthcheck-loop.sh" "$project" >"$dir/health.log" 2>&1 &
  echo $! >"$dir/health.pid"
  # cgroup v1 with podman's cgroupfs manager: every container sits under one cgroup,
  # libpod_parent, whose CPU weight (cpu.shares 1024) is that of a single process of the root
  # cgroup. On a busy host the 7 containers together then get one process's share of the CPU
  # (the camera fell from 30 to 6 frames/s with 20 runnable processes around), where the same
  # stack's 8 processes outside containers get 8 shares. Give the parent the weight of the 8
  # processes it holds, for as long as this service runs (stop restores it).
  local shares=/sys/fs/cgroup/cpu/libpod_parent/cpu.shares
  if [ -w /sys/fs/cgroup/cpu ] && [ -f /sys/fs/cgroup/cpu/cpu.shares ]; then
    mkdir -p /sys/fs/cgroup/cpu/libpod_parent 2>/dev/null || true
    if [ -w "$shares" ]; then
      cat "$shares" >"$dir/cpu.shares.orig"
      echo "${WMR_CONTAINERS_CPU_SHARES:-8192}" >"$shares" || rm -f "$dir/cpu.shares.orig"
    fi
  fi
  echo "unix://$dir/podman.sock"
}

cmd_stop() {
  local dir="${1:?usage: host.sh stop DIR}" f pid
  for f in health service; do
    [ -f "$dir/$f.pid" ] || continue
    pid=$(cat "$dir/$f.pid")
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$pid" 2>/dev/null || true
    rm -f "$dir/$f.pid"
  done
  rm -f "$dir/podman.sock"
  if [ -f "$dir/cpu.shares.orig" ]; then
    cat "$dir/cpu.shares.orig" >/sys/fs/cgroup/cpu/libpod_parent/cpu.shares 2>/dev/null || true
    rm -f "$dir/cpu.shares.orig"
  fi
}

case "${1:-}" in
  install|mirror|base|build|start|stop) c="$1"; shift; "cmd_$c" "$@" ;;
  *) sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2 ;;
esac
