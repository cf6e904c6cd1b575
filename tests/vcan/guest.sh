#!/bin/sh
# Runs as PID 1 in the vcan guest, on the host's root: CAN modules, vcan0, the tests.
ENVF="$1"
. "$ENVF"
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin HOME=/root
export PYTHONDONTWRITEBYTECODE=1 MPLBACKEND=Agg
# numba keys its cache to the CPU: compile once for a generic one, keep it between runs
export NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR="$CACHE_DIR/numba"
mount -t proc proc /proc
mount -t sysfs sys /sys
mountpoint -q /dev || mount -t devtmpfs dev /dev
# a private scratch space; /tmp stays the host's (the checkout may live there)
mkdir -p "$OUT/tmp" && mount -t tmpfs -o size=512m guesttmp "$OUT/tmp"
export TMPDIR="$OUT/tmp"
for m in net/can/can net/can/can-raw net/can/can-bcm drivers/net/can/dev/can-dev drivers/net/can/vcan \
         net/sched/sch_tbf; do
  insmod "$MODS/$m.ko" 2>>"$OUT/guest.err" || echo "guest: insmod $m failed" >>"$OUT/guest.err"
done
ip link set lo up
ip link add dev vcan0 type vcan && ip link set up vcan0
cd "$REPO"
t0=$(date +%s)
"$PYTHON" -c "from ddhcd_rt.config.params import default_params; from plant_emulator.model import Plant; Plant(default_params()).advance_samples(1)" >>"$OUT/guest.err" 2>&1
echo "guest: plant kernel ready after $(( $(date +%s) - t0 )) s" >>"$OUT/guest.err"
set --
while IFS= read -r a; do set -- "$@" "$a"; done <"$OUT/args"
export DDHCD_VCAN_RESULTS="$OUT/results"   # each test's result as it ends, for the host
"$PYTHON" -m pytest "$@" >"$OUT/log" 2>&1
echo $? >"$OUT/rc"
sync
echo o >/proc/sysrq-trigger
