#!/usr/bin/env bash
# Run the engine's golden bit-exactness suite on emulated aarch64 (`make test-aarch64`).
#
# Builds once, cached under .cache/aarch64/, a Debian arm64 root (debootstrap from the Debian mirror this
# machine's apt uses) run by qemu-user through binfmt_misc, with a venv of the engine's pins as aarch64
# wheels (tools/aarch64/requirements.txt). Each run copies src/, tests/ and the reference material
# (HBVPR_MODELS, HBVPR_GOLDEN, HBVPR_DATA; default ../shared) into the root and runs the golden suite once
# per build in HBVPR_AARCH64_BUILDS (default: NUMBA_CPU_NAME=cortex-a72 and numba's default build, which
# under qemu is generic armv8-a), side by side, each with its own numba cache kept in the root. Prints pytest's
# summary line per build; exits non-zero when a build fails. Safe to re-run (a lock, stamps, unmounts on
# exit). Needs root (debootstrap, chroot, mounts). Emulated wall time is NEVER a speed figure.
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
CACHE=${HBVPR_AARCH64_CACHE:-$REPO/.cache/aarch64}
ROOT=$CACHE/root
SUITE=${HBVPR_AARCH64_SUITE:-bookworm}
BUILDS=${HBVPR_AARCH64_BUILDS:-cortex-a72 generic}
TESTS=${HBVPR_AARCH64_TESTS:-tests/engine/test_engine_lce_golden.py}
SHARED=$(cd "$REPO/.." && pwd)/shared
MODELS=${HBVPR_MODELS:-$SHARED/models}
GOLDEN=${HBVPR_GOLDEN:-$SHARED/golden}
DATA=${HBVPR_DATA:-$SHARED/data}
REQS=$REPO/tools/aarch64/requirements.txt
VENV=/opt/hbvpr-venv

log() { echo "[aarch64] $*" >&2; }
die() { echo "[aarch64] error: $*" >&2; exit 2; }

unmount_stale() {
  # mounts left under the cache by a killed run (deepest first); `make clean` calls this before rm -rf
  local m
  for m in $(awk -v p="$CACHE/" 'index($2, p) == 1 {print $2}' /proc/mounts | sort -r); do
    umount -l "$m" || die "cannot unmount $m"
  done
}

host_tools() {
  if command -v qemu-aarch64-static >/dev/null && command -v debootstrap >/dev/null \
      && command -v update-binfmts >/dev/null; then return; fi
  log "installing qemu-user-static, debootstrap, binfmt-support (apt-get)"
  apt-get update -q >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q qemu-user-static debootstrap binfmt-support >/dev/null
}

binfmt() {
  # chroot runs arm64 binaries only through binfmt_misc (qemu registered with the F flag: no copy in ROOT)
  local dir=/proc/sys/fs/binfmt_misc
  [ -e "$dir/register" ] || mount -t binfmt_misc binfmt_misc "$dir" 2>/dev/null || true
  [ -e "$dir/register" ] && update-binfmts --enable qemu-aarch64 2>/dev/null || true
  grep -qs '^enabled' "$dir/qemu-aarch64" \
    || die "binfmt_misc is not available (cannot mount $dir or register qemu-aarch64); without it only \
'qemu-aarch64-static -L ROOT BINARY' runs arm64 code, which cannot run debootstrap's second stage or pip"
}

mirror() {
  # the first Debian archive this machine's apt uses (deb822 .sources or one-line .list)
  local url
  url=$(grep -hsE '^(URIs:|deb )' /etc/apt/sources.list /etc/apt/sources.list.d/*.sources \
          /etc/apt/sources.list.d/*.list | grep -E 'debian/?$|debian ' | grep -v security \
        | sed -E 's/^URIs:[[:space:]]*//; s/^deb (\[[^]]*\] )?//; s/[[:space:]].*$//' | head -n1)
  echo "${url:-http://deb.debian.org/debian}"
}

mounted_under() { awk -v p="$1" 'index($2, p) == 1 {print $2}' /proc/mounts; }

bootstrap() {
  [ -e "$ROOT/.hbvpr-debootstrap-done" ] && return
  local partial=$CACHE/root.partial url
  [ -z "$(mounted_under "$partial")" ] || die "something is mounted under $partial; unmount it first"
  rm -rf --one-file-system "$partial"
  url=$(mirror)
  log "debootstrap arm64 $SUITE from $url (about 4-6 minutes)"
  debootstrap --arch=arm64 --variant=minbase --include=python3,python3-venv,ca-certificates \
    "$SUITE" "$partial" "$url" >"$CACHE/debootstrap.log" 2>&1 \
    || { tail -n 20 "$CACHE/debootstrap.log" >&2; die "debootstrap failed (log: $CACHE/debootstrap.log)"; }
  [ -z "$(mounted_under "$ROOT")" ] || die "something is mounted under $ROOT; unmount it first"
  rm -rf --one-file-system "$ROOT"
  mv "$partial" "$ROOT"
  touch "$ROOT/.hbvpr-debootstrap-done"
}

MOUNTED=()
unmount_all() {
  local i
  for ((i = ${#MOUNTED[@]} - 1; i >= 0; i--)); do umount -l "${MOUNTED[$i]}" 2>/dev/null || true; done
  MOUNTED=()
}
mount_all() {
  local d
  for d in proc sys dev; do
    mountpoint -q "$ROOT/$d" && continue
    case $d in
      proc) mount -t proc proc "$ROOT/proc" ;;
      sys) mount -t sysfs sysfs "$ROOT/sys" ;;
      dev) mount --bind /dev "$ROOT/dev" ;;
    esac
    MOUNTED+=("$ROOT/$d")
  done
}
trap unmount_all EXIT

in_root() {
  chroot "$ROOT" /usr/bin/env -i HOME=/root LANG=C.UTF-8 DEBIAN_FRONTEND=noninteractive \
    PATH=$VENV/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt SSL_CERT_FILE=/etc/ssl/certs/ca-certificates.crt \
    PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_DEFAULT_TIMEOUT=180 "$@"
}

venv() {
  local stamp key
  key=$(sha256sum "$REQS" | cut -c1-16)
  stamp=$ROOT$VENV/.installed-$key
  [ -e "$stamp" ] && return
  # the host's CA bundle: it has certificates (a proxy's) that Debian's bundle in ROOT lacks
  cp /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ssl/certs/ca-certificates.crt"
  cp /etc/resolv.conf "$ROOT/etc/resolv.conf" 2>/dev/null || true
  cp "$REQS" "$ROOT/tmp/hbvpr-requirements.txt"
  log "venv + aarch64 wheels (pip runs emulated: several minutes)"
  rm -rf "$ROOT$VENV"
  in_root python3 -m venv "$VENV"
  in_root "$VENV/bin/pip" install -q --only-binary=:all: -r /tmp/hbvpr-requirements.txt
  touch "$stamp"
}

copy_tree() {
  # a fresh copy each run (no bind mount: nothing of the host is writable from the emulated side)
  rm -rf --one-file-system "$ROOT/work"
  mkdir -p "$ROOT/work/hbvpr" "$ROOT/work/shared"
  cp -a "$REPO/src" "$REPO/tests" "$REPO/pyproject.toml" "$ROOT/work/hbvpr/"
  cp -a "$MODELS" "$ROOT/work/shared/models"
  cp -a "$GOLDEN" "$ROOT/work/shared/golden"
  mkdir -p "$ROOT/work/shared/data"
  [ -d "$DATA/nordland_sample" ] && cp -a "$DATA/nordland_sample" "$ROOT/work/shared/data/"
  find "$ROOT/work/hbvpr" -name __pycache__ -prune -exec rm -rf {} +
}

run_build() {
  local build=$1 cpu=() start rc summary log=$CACHE/pytest-$1.log
  [ "$build" = generic ] || cpu=(NUMBA_CPU_NAME="$build")
  start=$(date +%s)
  log "golden suite, build '$build' (numba cache kept in the root; first run compiles everything)"
  set +e
  in_root /usr/bin/env "${cpu[@]}" CI=true PYTHONPATH=/work/hbvpr/src \
    NUMBA_CACHE_DIR=/var/cache/hbvpr/numba-"$build" HBVPR_CACHE=/var/cache/hbvpr/cache \
    HBVPR_MODELS=/work/shared/models HBVPR_GOLDEN=/work/shared/golden HBVPR_DATA=/work/shared/data \
    sh -c "cd /work/hbvpr && exec python -m pytest -p no:cacheprovider -o addopts= -q -rs $TESTS" >"$log" 2>&1
  rc=$?
  set -e
  summary=$(grep -E '[0-9]+ (passed|failed|error|errors|skipped)|no tests ran' "$log" | tail -n1 || true)
  if [ "$rc" = 0 ] && ! grep -q passed <<<"$summary"; then rc=1; fi
  [ "$rc" = 0 ] || tail -n 60 "$log" >&2
  echo "aarch64 (emulated, $build): ${summary:-no summary, see $log} [rc $rc;" \
       "emulated wall time $(( $(date +%s) - start )) s: qemu time, not a speed figure]"
  return "$rc"
}

main() {
  [ "$(id -u)" = 0 ] || die "needs root (debootstrap, chroot and mounts)"
  mkdir -p "$CACHE"
  exec 9>"$CACHE/lock"
  flock -n 9 || die "another make test-aarch64 holds $CACHE/lock"
  unmount_stale
  [ "${1:-}" = unmount ] && exit 0
  for d in "$MODELS/lce" "$GOLDEN"; do [ -d "$d" ] || die "reference material not found: $d"; done
  host_tools
  binfmt
  bootstrap
  mount_all
  venv
  copy_tree
  in_root python3 -c 'import platform; assert platform.machine() == "aarch64", platform.machine()'
  # the builds run side by side (each is mostly one thread: numba compiling, then a mostly serial suite)
  local failed=0 build pids=()
  for build in $BUILDS; do run_build "$build" >"$CACHE/summary-$build.txt" & pids+=($!); done
  for pid in "${pids[@]}"; do wait "$pid" || failed=1; done
  for build in $BUILDS; do cat "$CACHE/summary-$build.txt"; done
  return "$failed"
}

main "$@"; exit $?  # the whole file is parsed before anything runs: editing it during a run cannot change that run
