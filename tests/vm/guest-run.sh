#!/usr/bin/env bash
# Inside the VM, chrooted into the host's (read-only) root: bring vcan0 up and run
# the command run-vcan.sh was given, in the project's root; write its exit code.
set -u
share=/tmp/vm-out
# shellcheck disable=SC1091
. "$share/env.sh"
fail() {
  echo "$*" >"$share/error"
  echo "run-vcan guest: $*"
  exit 125
}
# busybox's ip cannot create vcan; the host's iproute2 can.
"$SERVOTUNE_VM_IP" link add dev vcan0 type vcan || fail "cannot create vcan0"
"$SERVOTUNE_VM_IP" link set vcan0 up || fail "cannot bring vcan0 up"
mkdir -p /tmp/home
mkdir -p "$share/keep"
export HOME=/tmp/home TMPDIR=/tmp SERVOTUNE_TEST_CAN=vcan0 SERVOTUNE_VM_KEEP_DIR="$share/keep"
# The project and the venv are read-only here: python writes nothing beside them.
export PYTHONDONTWRITEBYTECODE=1 MPLCONFIGDIR=/tmp/home/mpl
cd "$SERVOTUNE_VM_ROOT" || fail "no project root $SERVOTUNE_VM_ROOT in the guest"
read -r cmd <"$share/cmd"
eval "set -- $cmd"
"$@"
rc=$?
echo "$rc" >"$share/rc"
exit "$rc"
