#!/usr/bin/env bash
# Load time of a checkpoint on the CUDA backend against reading its files once.
#
#   scripts/device-load-time.sh FASTSLOW_BIN CKPT_DIR [TICKS]
#
# Prints, cold (page cache dropped first) and warm (files just read):
#   - `fastslow demo --backend cuda --model CKPT_DIR`'s startup line: the time
#     from process start to the first tick's command, by phase (start and
#     backend open, memory map + validation, upload, agent setup, first tick);
#   - the time of `cat CKPT_DIR/* > /dev/null`, the same files read once.
# Dropping the page cache (`sync; echo 3 > /proc/sys/vm/drop_caches`) needs
# root; without it the "cold" rows are marked as not cold. The files must fit
# in memory for the warm rows to be warm. FASTSLOW_BACKEND (default cuda)
# picks another backend, to try the script where there is no GPU.
set -uo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 FASTSLOW_BIN CKPT_DIR [TICKS]" >&2
  exit 2
fi
bin=$1
ck=$2
ticks=${3:-3}
backend=${FASTSLOW_BACKEND:-cuda}
if [ ! -x "$bin" ]; then echo "$0: $bin is not an executable" >&2; exit 2; fi
if [ ! -e "$ck/config.json" ]; then echo "$0: $ck has no config.json" >&2; exit 2; fi

files=()
for f in "$ck"/*; do [ -f "$f" ] && files+=("$f"); done
bytes=$(stat -L -c %s "${files[@]}" | awk '{ s += $1 } END { print s }')

drop_caches() {
  sync
  if echo 3 > /proc/sys/vm/drop_caches 2>/dev/null; then
    echo cold
  else
    echo "not cold (could not drop the page cache: not root?)"
  fi
}

now() { date +%s.%N; }

# Seconds `cat` takes to read every file of the checkpoint once.
time_cat() {
  local t0 t1
  t0=$(now)
  cat "${files[@]}" > /dev/null
  t1=$(now)
  echo "$t0 $t1" | awk '{ printf "%.3f", $2 - $1 }'
}

# The startup line of one demo run (and its exit status on failure).
time_demo() {
  local out
  out=$("$bin" demo --backend "$backend" --model "$ck" --ticks "$ticks" --quiet 2>&1)
  local rc=$?
  if [ $rc -ne 0 ]; then
    echo "fastslow demo failed ($rc):"
    echo "$out" | tail -5
    return $rc
  fi
  echo "$out" | grep '^startup:'
}

rate() { awk -v b="$bytes" -v s="$1" 'BEGIN { if (s > 0) printf "%.2f GB/s", b / s / 1e9; else print "-" }'; }

echo "checkpoint $ck: ${#files[@]} files, $(awk -v b="$bytes" 'BEGIN { printf "%.3f GB", b / 1e9 }')"
status=0

state=$(drop_caches)
echo "=== fastslow demo --backend $backend, $state"
time_demo || status=1

state=$(drop_caches)
s=$(time_cat)
echo "=== cat $ck/* > /dev/null, $state: $s s ($(rate "$s"))"

s=$(time_cat)
echo "=== cat $ck/* > /dev/null, warm: $s s ($(rate "$s"))"

echo "=== fastslow demo --backend $backend, warm"
time_demo || status=1
exit $status
