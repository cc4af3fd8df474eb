#!/usr/bin/env bash
# Install what tests/vm/run-vcan.sh needs, from Debian's packages (as root, or with sudo):
# qemu, a kernel with SocketCAN modules, a static busybox for the initramfs, can-utils.
# Prints one line and exits non-zero when it cannot: 2 when apt itself does not work here
# (no apt-get, no root, the package lists cannot be fetched), 1 when apt works but the
# packages do not install.
set -euo pipefail
packages=(qemu-system-x86 linux-image-amd64 busybox-static can-utils cpio iproute2)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ "${#missing[@]}" -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null; then
  echo "install-deps: cannot install ${missing[*]}: no apt-get on this machine" >&2
  exit 2
fi
sudo=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || {
    echo "install-deps: cannot install ${missing[*]}: not root and no sudo" >&2
    exit 2
  }
  sudo=(sudo)
fi
log="$(mktemp "${TMPDIR:-/tmp}/servotune-vm-apt.XXXXXX")"
if ! "${sudo[@]}" apt-get update -q >"$log" 2>&1; then
  echo "install-deps: cannot install ${missing[*]}: apt-get update failed: $(tail -n 1 "$log")" >&2
  exit 2
fi
if ! DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -q --no-install-recommends \
  "${missing[@]}" >"$log" 2>&1; then
  echo "install-deps: apt-get could not install ${missing[*]}: $(tail -n 1 "$log")" >&2
  exit 1
fi
rm -f "$log"
