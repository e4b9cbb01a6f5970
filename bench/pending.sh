#!/bin/bash
# The GPU measurements that BENCHMARKS.md lists under "Not yet measured", one after the other
# (never two on the card at once, so each wall-clock is a lone run's): issue 7's runs in
# BENCHMARKS' order, then the compile, CNN and network follow-ups.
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
[ $dry = 1 ] || nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >> "$R/queue.log" 2>&1

# Issue 7: GTrXL-SAC seed 2, alone on the card for the wall-clock (seeds 0 and 1 reached 90%
# on 2026-12-17; seed 2 ran 126 s of its 5 minutes before the device time ran out).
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
