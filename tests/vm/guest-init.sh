#!/bin/busybox sh
# PID 1 of the VM's initramfs (built by run-vcan.sh): load the modules, mount the
# host's root read-only and the writable share, chroot into the host's root and run
# guest-run.sh there. Always powers off; the exit code goes back in the share.
/bin/busybox mkdir -p /sbin /usr/bin /usr/sbin /proc /sys /dev /out
/bin/busybox --install -s
export PATH=/bin:/sbin:/usr/bin:/usr/sbin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev

die() {
  echo "run-vcan guest: $*" >/dev/console
  [ -d /out/ok ] && echo "$*" >/out/error
  sync
  poweroff -f
}

while read -r module; do
  insmod "/modules/$module" || die "cannot load module $module"
done </modules/order

# cache=loose: the host's files do not change under a run, and each 9p round trip
# under software emulation is slow (importing numpy and scipy is thousands of them).
opts=trans=virtio,version=9p2000.L,msize=512000
mount -t 9p -o "$opts" vmout /out || die "cannot mount the writable share"
mkdir -p /out/ok
mount -t 9p -o "$opts,ro,cache=loose" hostroot /host || die "cannot mount the host's root"
mount -t proc proc /host/proc || die "cannot mount /proc in the host's root"
mount -t sysfs sysfs /host/sys
mount -t devtmpfs devtmpfs /host/dev
mkdir -p /host/dev/shm /host/dev/pts
mount -t tmpfs tmpfs /host/dev/shm
mount -t tmpfs tmpfs /host/tmp || die "cannot mount a tmpfs on /tmp"
mount -t tmpfs tmpfs /host/run
mkdir -p /host/tmp/vm-out
mount --bind /out /host/tmp/vm-out || die "cannot bind the writable share"

chroot /host /bin/bash /tmp/vm-out/guest-run.sh </dev/null >/dev/console 2>&1
echo "$?" >/out/chroot-rc
sync
poweroff -f
