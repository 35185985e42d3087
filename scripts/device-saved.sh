#!/usr/bin/env bash
# Runs scripts/device.sh with its targets on the device machine, writing its
# logs under /tmp/o (device.sh's $OUT) and its output to /tmp/o/run.log, and
# returns all of it as one tarball, $OUT/run.tgz, every 15 s while it runs
# and once at the end: a call cut short by its time limit still brings back
# what was done, and the reply never has more than the one file that $OUT
# allows (at most 8, named in letters, digits, `.`, `_`, `-`).
#   run(command="scripts/device-saved.sh quicktests candidates", carry=[".dev"])
# Environment as for scripts/device.sh (CANDIDATES=..., TRACE_VARIANTS=...).
set -u
real_out=${OUT:?OUT: the folder whose files come back}
rm -rf /tmp/o
mkdir -p /tmp/o
save() { (cd /tmp/o && tar czf "$real_out/part.tgz" . && mv "$real_out/part.tgz" "$real_out/run.tgz"); }
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv > /tmp/o/gpu.txt 2>&1
(while sleep 15; do save; done) &
saver=$!
OUT=/tmp/o scripts/device.sh "$@" > /tmp/o/run.log 2>&1
status=$?
echo "device.sh $* exited $status after $SECONDS s" >> /tmp/o/run.log
kill "$saver" 2>/dev/null
wait "$saver" 2>/dev/null
save
tail -40 /tmp/o/run.log
exit "$status"
