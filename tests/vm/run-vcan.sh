#!/usr/bin/env bash
# Run a command in a qemu guest whose kernel has SocketCAN, with vcan0 up.
#
#   tests/vm/run-vcan.sh [--timeout S] CMD [ARGS...]
#
# The guest boots the installed Debian kernel (linux-image-amd64) with a tiny
# busybox initramfs that mounts this machine's root file system read-only over
# virtio-9p and chroots into it, so CMD sees the same Python, venv and project.
# CMD runs in the project's root (two levels above this script) with vcan0 up
# and SERVOTUNE_TEST_CAN=vcan0; its output is printed and its exit code is this
# script's. Nothing is downloaded: tests/vm/install-deps.sh installs the packages.
#
# Environment: SERVOTUNE_VM_TIMEOUT_S (watchdog, default 900 s), SERVOTUNE_VM_CACHE
# (kernel + initramfs cache, default ${TMPDIR:-/tmp}/servotune-vm), SERVOTUNE_VM_SMP
# (virtual CPUs, default 2), SERVOTUNE_VM_KEEP (a folder: what CMD left in
# $SERVOTUNE_VM_KEEP_DIR in the guest is copied there). Exit codes besides CMD's:
# 124 watchdog, 125 cannot start.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
timeout_s="${SERVOTUNE_VM_TIMEOUT_S:-900}"
if [ "${1:-}" = "--timeout" ]; then
  timeout_s="$2"
  shift 2
fi
if [ "$#" -eq 0 ]; then
  echo "usage: tests/vm/run-vcan.sh [--timeout S] CMD [ARGS...]" >&2
  exit 2
fi

fail() {
  echo "run-vcan: cannot run: $*" >&2
  exit 125
}

# The modules, in the order they must load (each one's dependencies are put first).
modules=(can can-raw can-bcm can-dev vcan virtio_ring virtio virtio_pci
  netfs fscache 9pnet 9pnet_virtio 9p)

qemu="$(command -v qemu-system-x86_64 || true)"
[ -n "$qemu" ] || fail "qemu-system-x86_64 not found (package qemu-system-x86; tests/vm/install-deps.sh)"
busybox=/bin/busybox
[ -x "$busybox" ] && ! ldd "$busybox" >/dev/null 2>&1 ||
  fail "no static /bin/busybox (package busybox-static; tests/vm/install-deps.sh)"
kernel="$(find /boot -maxdepth 1 -name 'vmlinuz-*' | sort -V | tail -n 1)"
[ -n "$kernel" ] || fail "no kernel in /boot (package linux-image-amd64; tests/vm/install-deps.sh)"
kver="${kernel#/boot/vmlinuz-}"
[ -d "/lib/modules/$kver" ] || fail "no modules for kernel $kver in /lib/modules"
command -v candump >/dev/null || fail "candump not found (package can-utils; tests/vm/install-deps.sh)"
command -v cpio >/dev/null || fail "cpio not found"
ip_cmd="$(command -v ip || true)"
[ -n "$ip_cmd" ] || fail "iproute2's ip not found (the guest creates vcan0 with it)"

# Module files in load order, dependencies first.
declare -A seen=()
ordered=()
add_module() {
  local name="$1" dep deps
  [ -n "${seen[$name]:-}" ] && return 0
  seen[$name]=1
  deps="$(modinfo -k "$kver" -F depends "$name" 2>/dev/null)" ||
    fail "kernel $kver has no module $name"
  for dep in ${deps//,/ }; do add_module "$dep"; done
  ordered+=("$(modinfo -k "$kver" -F filename "$name")")
}
for m in "${modules[@]}"; do add_module "$m"; done

# Kernel + initramfs, built once per kernel and init script.
cache="${SERVOTUNE_VM_CACHE:-${TMPDIR:-/tmp}/servotune-vm}"
key="$(cat "$here/guest-init.sh" "$kernel" "${ordered[@]}" "$busybox" | sha256sum | cut -c1-16)"
image="$cache/$kver-$key"
if [ ! -s "$image/initrd.img" ]; then
  mkdir -p "$cache"
  staging="$(mktemp -d "$cache/build.XXXXXX")"
  trap 'rm -rf "$staging"' EXIT
  mkdir -p "$staging/tree/bin" "$staging/tree/modules" "$staging/tree/host"
  cp "$busybox" "$staging/tree/bin/busybox"
  cp "$here/guest-init.sh" "$staging/tree/init"
  chmod 755 "$staging/tree/init"
  : >"$staging/tree/modules/order"
  for f in "${ordered[@]}"; do
    case "$f" in
    *.ko) cp "$f" "$staging/tree/modules/" ;;
    *.ko.xz) xz -dc "$f" >"$staging/tree/modules/$(basename "$f" .xz)" ;;
    *.ko.zst) zstd -qdc "$f" >"$staging/tree/modules/$(basename "$f" .zst)" ;;
    *) fail "module file of unknown kind: $f" ;;
    esac
    b="$(basename "$f")"
    echo "${b%.ko*}.ko" >>"$staging/tree/modules/order"
  done
  (cd "$staging/tree" && find . | cpio -o -H newc --quiet | gzip -1) >"$staging/initrd.img"
  cp "$kernel" "$staging/vmlinuz"
  mkdir -p "$staging/image"
  mv "$staging/initrd.img" "$staging/vmlinuz" "$staging/image/"
  # Another run may have built it meanwhile: either copy is good.
  mv -T "$staging/image" "$image" 2>/dev/null || true
  rm -rf "$staging"
  trap - EXIT
fi

# The writable share: the command, its environment, and its exit code on the way back.
out="$(mktemp -d "${TMPDIR:-/tmp}/servotune-vm-run.XXXXXX")"
trap 'rm -rf "$out"' EXIT
{
  printf 'export SERVOTUNE_VM_ROOT=%q\n' "$root"
  printf 'export SERVOTUNE_VM_IP=%q\n' "$ip_cmd"
  printf 'export PATH=%q\n' "$PATH"
  for name in VIRTUAL_ENV PYTHONPATH CI LANG; do
    if [ -n "${!name:-}" ]; then printf 'export %s=%q\n' "$name" "${!name}"; fi
  done
  # The caller's own SERVOTUNE_* settings (not the VM's, not the test channel).
  while IFS= read -r name; do
    case "$name" in SERVOTUNE_VM_* | SERVOTUNE_TEST_CAN) continue ;; esac
    printf 'export %s=%q\n' "$name" "${!name}"
  done < <(compgen -e | grep '^SERVOTUNE_' || true)
} >"$out/env.sh"
printf '%q ' "$@" >"$out/cmd"
cp "$here/guest-run.sh" "$out/guest-run.sh"

smp="${SERVOTUNE_VM_SMP:-2}"
start_s=$SECONDS
set +e
# No hardware virtualisation here: TCG; numpy's wheels need -cpu max. No network device.
timeout -k 10 "$timeout_s" "$qemu" \
  -accel tcg,thread=multi -cpu max -smp "$smp" -m 2G \
  -nodefaults -no-user-config -display none -no-reboot -serial stdio \
  -kernel "$image/vmlinuz" -initrd "$image/initrd.img" \
  -append "console=ttyS0 quiet loglevel=3 panic=-1 rdinit=/init" \
  -fsdev "local,id=hostroot,path=/,security_model=none,readonly=on,multidevs=remap" \
  -device "virtio-9p-pci,fsdev=hostroot,mount_tag=hostroot" \
  -fsdev "local,id=vmout,path=$out,security_model=none,multidevs=remap" \
  -device "virtio-9p-pci,fsdev=vmout,mount_tag=vmout" \
  </dev/null | sed -u -e 's/\r$//' -e '/^\[ *[0-9.]*\] reboot: Power down$/d'
qemu_rc=${PIPESTATUS[0]}
set -e
elapsed_s=$((SECONDS - start_s))
if [ "$qemu_rc" -eq 124 ] || [ "$qemu_rc" -eq 137 ]; then
  echo "run-vcan: timed out after ${timeout_s} s: the VM was killed" >&2
  exit 124
fi
if [ "$qemu_rc" -ne 0 ]; then
  echo "run-vcan: qemu failed (exit $qemu_rc) after ${elapsed_s} s" >&2
  exit 125
fi
if [ ! -s "$out/rc" ]; then
  reason="$(cat "$out/error" 2>/dev/null || echo "the guest stopped before the command finished")"
  echo "run-vcan: cannot run: $reason" >&2
  exit 125
fi
if [ -n "${SERVOTUNE_VM_KEEP:-}" ] && [ -d "$out/keep" ]; then
  mkdir -p "$SERVOTUNE_VM_KEEP" && cp -r "$out/keep/." "$SERVOTUNE_VM_KEEP/"
fi
rc="$(cat "$out/rc")"
echo "run-vcan: exit $rc after ${elapsed_s} s in the VM" >&2
exit "$rc"
