#!/bin/busybox sh
# /init of the test VM (busybox, PID 1).  Loads CAN and 9p modules, brings up vcan0,
# mounts the host's root read-only over 9p at /host with writable memory-backed places
# (tmpfs, overlays on /tmp and /var/tmp), runs the pytest command in a chroot there, and writes its exit
# status to the console as FIVEBAR_VM_EXIT[<nonce>]=<n> before powering off.
# /fivebar-vm/config (written by vcan_tests/vm/run) sets FIVEBAR_VM_NONCE;
# /fivebar-vm/pytest.sh is the command to run inside the chroot.

/bin/busybox mkdir -p /proc /sys /dev /host /usr/bin /usr/sbin /sbin
/bin/busybox --install -s
export PATH=/bin:/sbin:/usr/bin:/usr/sbin

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev

. /fivebar-vm/config

finish() {
    echo "FIVEBAR_VM_EXIT[$FIVEBAR_VM_NONCE]=$1"
    sync
    sleep 1          # let the UART drain the marker before the machine goes away
    poweroff -f
}

fail() {
    echo "fivebar-vm: error: $*"
    finish 125
}

uptime_s() { cut -d' ' -f1 /proc/uptime; }

while read -r module; do
    insmod "/fivebar-vm/modules/$module" || fail "insmod $module failed"
done < /fivebar-vm/modules/load-order

mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=262144,cache=loose hostroot /host \
    || fail "cannot mount the host root over 9p (tag hostroot)"

mount -t proc proc /host/proc || fail "mount /host/proc"
mount -t sysfs sysfs /host/sys || fail "mount /host/sys"
mount -t devtmpfs devtmpfs /host/dev || fail "mount /host/dev"
mkdir -p /host/dev/pts /host/dev/shm
mount -t devpts devpts /host/dev/pts
mount -t tmpfs -o mode=1777 tmpfs /host/dev/shm || fail "mount /host/dev/shm"
mount -t tmpfs -o mode=1777 tmpfs /host/run || fail "mount tmpfs on /host/run"

# /tmp and /var/tmp: the host's content stays visible (a checkout may live there),
# writes land in guest memory (overlayfs with a tmpfs upper layer).
mkdir -p /rw && mount -t tmpfs -o mode=755 tmpfs /rw || fail "mount tmpfs on /rw"
for dir in /tmp /var/tmp; do
    [ -d "/host$dir" ] || continue
    layer=/rw/$(echo "$dir" | tr / _)
    mkdir -p "$layer/upper" "$layer/work"
    chmod "$(stat -c %a "/host$dir")" "$layer/upper"
    mount -t overlay overlay -o "lowerdir=/host$dir,upperdir=$layer/upper,workdir=$layer/work" \
        "/host$dir" || fail "cannot put a writable overlay on $dir"
done
mkdir -p /host/tmp/home /host/run/fivebar-vm
cp /bin/busybox /fivebar-vm/pytest.sh /host/run/fivebar-vm/

ip link set lo up
# busybox ip creates the link through rtnetlink; iproute2 from the host is the fallback.
if ! ip link add dev vcan0 type vcan 2>/dev/null; then
    echo "fivebar-vm: busybox ip cannot create vcan0, using the host's ip"
    chroot /host ip link add dev vcan0 type vcan || fail "cannot create vcan0"
fi
ip link set up vcan0 || fail "cannot bring vcan0 up"

echo "fivebar-vm: vcan0 up, starting pytest at guest uptime $(uptime_s) s"
chroot /host /run/fivebar-vm/busybox sh /run/fivebar-vm/pytest.sh
status=$?
echo "fivebar-vm: pytest exited with status $status at guest uptime $(uptime_s) s"
finish "$status"
