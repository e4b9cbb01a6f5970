#!/bin/bash
# The GPU measurements that BENCHMARKS.md lists under "Not yet measured", one after the other
# (never two on the card at once, so each wall-clock is a lone run's): issue 5's compile-only
# memory plans and the timing of the largest size that fits first (minutes, and they settle
# that issue), then issue 7's runs in BENCHMARKS' order.
#
#     bash bench/pending.sh [RESULTS_DIR]     # default runs/pending-<UTC date>
#     bash bench/pending.sh --dry-run         # print the commands, run nothing
#
# Each step writes RESULTS_DIR/<step>/ (its log.txt and, where the bench writes one, its JSON)
# under a time limit, so that a step that hangs or runs out of memory does not stop the rest;
# RESULTS_DIR/queue.log says when each step started and ended and its exit status. It ends
# with "all done". Run it under `setsid` to have it outlive the shell that started it.
set -u
dry=0
[ "${1:-}" = "--dry-run" ] && { dry=1; shift; }
cd "$(dirname "$0")/.."
R=${1:-runs/pending-$(date -u +%Y%m%d)}
[[ $R = /* ]] || R=$PWD/$R
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$R/jaxcache}
[ $dry = 1 ] || mkdir -p "$R"

log() { [ $dry = 1 ] || echo "[$(date -u +%H:%M:%S)] $*" >> "$R/queue.log"; }
step() {  # step NAME SECONDS COMMAND...
    local name=$1 limit=$2; shift 2
    if [ $dry = 1 ]; then echo "$name (<= ${limit} s): $*"; return; fi
    log "start $name: $*"
    mkdir -p "$R/$name"
    OUT="$R/$name" timeout "$limit" "$@" > "$R/$name/log.txt" 2>&1
    log "end $name rc $?"
}
largest_fitting() {  # the largest multimodal batch whose memory plan fits, from the mem step's log
    [ $dry = 1 ] && { echo N; return; }
    python3 - "$R/mem/log.txt" <<'EOF'
import json, re, sys
ok = [int(m.group(1)) for line in open(sys.argv[1])
      if (m := re.match(r"memory plan +(\d+) drones: (.*)", line)) and json.loads(m.group(2)).get("fits")]
print(max(ok) if ok else "")
EOF
}

[ $dry = 1 ] || nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >> "$R/queue.log" 2>&1

# Issue 5: whether batches above 262,144 fit, and why 131,072 did not (compile only). On an
# 80 GB card (65,536 fit an H100 on 2026-12-14) the sizes between that and the H200's 262,144.
MIB=$( [ $dry = 1 ] || nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits 2>/dev/null | head -n 1)
if [ "${MIB:-0}" -gt 100000 ] || [ $dry = 1 ]; then MM="393216 524288 262144 131072"; else MM="131072 98304 262144 65536"; fi
step mem 300 python3 bench/bench_env.py --memory --mm-counts $MM --steps 4
N=$(largest_fitting)
log "largest multimodal batch whose plan fits: ${N:-none}"
[ -n "$N" ] && step mm_time 300 python3 bench/bench_env.py --counts --mm-counts "$N" --ray-counts 1024 --steps 4 --reps 2
# The sensor env after the episode-end change, against the same run's bare mjx.step (a minute).
step env_sensor 240 python3 bench/bench_env.py --counts 65536 --mm-counts --ray-counts
# Issue 7: GTrXL-SAC seeds 0, 1 and 2, alone on the card for the wall-clock (seed 0 again: the
# PID cascade changed on 2026-12-16 after its run); seeds 1 and 2 compile from the cache.
step gtrxl_s0 540 python3 bench/bench_train.py corridor --agent gtrxl --minutes 5 --seeds 0
step gtrxl_s1 540 python3 bench/bench_train.py corridor --agent gtrxl --minutes 5 --seeds 1
step gtrxl_s2 540 python3 bench/bench_train.py corridor --agent gtrxl --minutes 5 --seeds 2
step mlp 480 python3 bench/bench_train.py corridor --agent mlp --seeds 0 1 2 --parallel --minutes 5
step mm_train 900 python3 train.py --obs multimodal --out "$R/mm_train/run" --minutes 10 --no-progress
# Compile times from cold: without the cache the steps above filled.
step compile 600 env -u JAX_COMPILATION_CACHE_DIR python3 bench/bench_compile.py --agents gtrxl mlp --drones 1024 --chunks 3
step compile_noautotune 600 env -u JAX_COMPILATION_CACHE_DIR XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" \
    python3 bench/bench_compile.py --agents gtrxl mlp --drones 1024 --chunks 3
step cnn 300 python3 bench/bench_cnn.py
step networks 300 python3 bench/bench_networks.py --agents gtrxl --dtypes float32 \
    --cases actor_fwd,actor_fwd_bwd,critic_fwd,critic_fwd_bwd --iters 10
log "all done"
