#!/usr/bin/env bash
# fastslow next to its peers on the GPU machine, in one call:
#
#   benches/peers/run-device.sh FASTSLOW_BIN OUTDIR
#
# Needs python3 with torch, transformers, safetensors and numpy, a CUDA GPU, and the
# fastslow binary (built elsewhere: scripts/build-device.sh); no network, no Rust.
# Steps, each with a time cap, the whole within PEERS_RUN_BUDGET_S (default 290 s, the
# checkpoint's writing included: the peers get what is left):
#   1. the llama7b checkpoint: /tmp/llama7b if its config.json exists (and `fastslow
#      inspect` finds it valid), else
#      `fastslow synth --preset llama7b --out /tmp/llama7b --dtype f16 --seed 1` (13.5 GB)
#   2. the agreement input (40 instruction tokens + 40 frames, also a 40-tick episode),
#      `fastslow prefill` and `fastslow replay --k 1` on it (CUDA)
#   3. `fastslow bench --backend cuda --model /tmp/llama7b --json` (prefill, append,
#      expert stages; 10,20,40,100 frames)
#   4. benches/peers/peers.py bench on the same checkpoint, with the agreement check,
#      given what is left of the budget (torch.compile only if 90 s of it are left)
#   5. benches/peers/side_by_side.py: the Markdown table
# Writes 3 files into OUTDIR: fastslow-bench.json, peers.json, peers-run.log (everything
# printed, the table at the end). Exit status: 0 when the bench and the peers both ran.
set -uo pipefail
if [ $# -ne 2 ]; then
  echo "usage: $0 FASTSLOW_BIN OUTDIR" >&2
  exit 2
fi
bin=$(readlink -f "$1")
out=$2
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$out"
out=$(cd "$out" && pwd)
# Overrides, for a dry run without a GPU (benches/peers/README.md):
#   PEERS_PRESET=tiny PEERS_BACKEND=cpu PEERS_CHECKPOINT=/tmp/peer_tiny PEERS_RUNS=20
preset=${PEERS_PRESET:-llama7b}
backend=${PEERS_BACKEND:-cuda}
ck=${PEERS_CHECKPOINT:-/tmp/$preset}
work=${PEERS_WORK:-/tmp/peers-work}
total=${PEERS_RUN_BUDGET_S:-290}
history=${PEERS_HISTORY:-10,20,40,100}
runs=${PEERS_RUNS:-100}
device=cuda
[ "$backend" = cuda ] || device=cpu
# What the CUDA backend needs (scripts/device.sh sets the same).
export LD_LIBRARY_PATH=/usr/local/cuda/lib64${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
export FASTSLOW_CUDA_INCLUDE=${FASTSLOW_CUDA_INCLUDE:-/usr/local/cuda/include}

main() {
  local start=$SECONDS status=0
  step() { echo "=== [$((SECONDS - start)) s] $*"; }
  # cap C R: a step's timeout, C seconds at most, leaving R seconds of the budget to the
  # steps after it (20 s at least).
  cap() {
    local c=$1 r=$((total - (SECONDS - start) - $2))
    [ "$r" -lt 20 ] && r=20
    [ "$r" -lt "$c" ] && c=$r
    echo "$c"
  }
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
  python3 -c 'import torch, transformers, sys; print("python", sys.version.split()[0], "torch", torch.__version__, "cuda", torch.version.cuda, "transformers", transformers.__version__)' || true

  if [ -e "$ck/config.json" ] && "$bin" inspect "$ck" >/dev/null 2>&1; then
    step "reusing the checkpoint in $ck"
  else
    rm -rf "$ck"
    step "fastslow synth --preset $preset --out $ck --dtype f16 --seed 1"
    if ! timeout 240 "$bin" synth --preset "$preset" --out "$ck" --dtype f16 --seed 1; then
      echo "FAIL: synth did not write $ck"
      return 1
    fi
  fi

  step "agreement input, fastslow prefill and replay ($backend)"
  rm -rf "$work" && mkdir -p "$work"
  timeout "$(cap 60 150)" python3 "$here/peers.py" inputs --model "$ck" --work "$work" --ticks 40 || status=1
  timeout "$(cap 60 150)" "$bin" prefill --backend "$backend" --model "$ck" --input "$work/agree_input.safetensors" \
    --output "$work/fastslow_prefill.safetensors" 2>&1 | grep -v "^\s*$" | tail -3
  timeout "$(cap 60 150)" "$bin" replay --backend "$backend" --model "$ck" --episode "$work/agree_input.safetensors" \
    --output "$work/fastslow_replay.safetensors" --k 1 --end-threshold 1 --staleness 0 2>&1 | tail -8

  step "fastslow bench --backend $backend --model $ck --history $history"
  rm -f "$out/fastslow-bench.json"
  timeout "$(cap 120 80)" "$bin" bench --backend "$backend" --model "$ck" --history "$history" --runs "$runs" \
    --stages "prefill,append,expert tick" --json "$out/fastslow-bench.json" || status=1
  [ -s "$out/fastslow-bench.json" ] || status=1

  local left=$((total - (SECONDS - start) - 10))
  [ "$left" -lt 45 ] && left=45
  step "peers.py bench (budget ${left} s)"
  local agree=()
  if [ -s "$work/fastslow_prefill.safetensors" ] && [ -s "$work/fastslow_replay.safetensors" ]; then
    agree=(--agree "$work")
  else
    echo "fastslow's prefill or replay output is missing: no agreement check"
  fi
  rm -f "$out/peers.json"
  timeout $((left + 20)) python3 "$here/peers.py" bench --model "$ck" --device "$device" \
    --history "$history" --runs "$runs" --out "$out/peers.json" --budget-s "$left" \
    ${agree[@]+"${agree[@]}"} || status=1

  step "side by side"
  if [ -s "$out/fastslow-bench.json" ] && [ -s "$out/peers.json" ]; then
    python3 "$here/side_by_side.py" "$out/fastslow-bench.json" "$out/peers.json" || status=1
  else
    echo "FAIL: a report is missing, no table"
    status=1
  fi
  step "done (status $status)"
  return $status
}

main 2>&1 | tee "$out/peers-run.log"
exit "${PIPESTATUS[0]}"
