#!/bin/sh
# PID 1 of the mrhil User-Mode Linux guest (root file system: the host's / over hostfs).
# $1 is the run directory the host prepared: python, exec.py, spec.json, moddir; rc is written there.
# Every line this prints goes to the host through the UML console.
PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export PATH
RUN="$1"

poweroff_now() {
    sync
    echo o > /proc/sysrq-trigger
    sleep 10
}

fail() {
    echo "@@mrhil-vcan:guest-error@@ $*"
    poweroff_now
}

mount -t proc proc /proc || { echo "mount /proc failed"; exit 1; }
mount -t sysfs sysfs /sys || fail "mount /sys failed"
mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev || fail "mount /dev failed"
mkdir -p /dev/pts /dev/shm
mount -t devpts devpts /dev/pts || fail "mount /dev/pts failed"
mount -t tmpfs tmpfs /dev/shm || fail "mount tmpfs on /dev/shm failed"
mount -t tmpfs tmpfs /run || fail "mount tmpfs on /run failed"
# Pitfall 2: the console is a tty; stop it turning LF into CRLF.
stty -onlcr 2>/dev/null
echo "@@mrhil-vcan:guest-ready@@"

# modprobe -d ROOT looks in ROOT/lib/modules/$(uname -r): bind the UML package's module tree there.
MODDIR=$(cat "$RUN/moddir")
mkdir -p /run/mrhil-modroot/lib/modules
mount --bind "$MODDIR" /run/mrhil-modroot/lib/modules || fail "bind-mount $MODDIR failed"
for mod in vcan can-raw can-bcm; do
    modprobe -d /run/mrhil-modroot "$mod" || fail "modprobe -d /run/mrhil-modroot $mod failed"
done
ip link set up lo
ip link add dev vcan0 type vcan || fail "ip link add dev vcan0 type vcan failed"
ip link set up vcan0 || fail "ip link set up vcan0 failed"

echo "mrhil-vcan: guest kernel $(uname -r) ($(uname -m)), $(nproc) CPU"
echo "mrhil-vcan: interfaces:"
ip -brief link show
ip -details link show vcan0

# The command runs behind a pipe (| cat) so it does not see the tty (no colours, no CRLF).
PY=$(cat "$RUN/python")
"$PY" -I -S "$RUN/exec.py" "$RUN" < /dev/null 2>&1 | cat
poweroff_now
