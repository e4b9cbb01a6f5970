#!/bin/bash
# The GPU measurements that BENCHMARKS.md lists under "Not yet measured", one after the other
# (never two on the card at once, so each wall-clock is a lone run's): the camera agent's
# follow-ups in BENCHMARKS' order, then the compile, CNN and network ones.
#
#     bash bench/pending.sh [RESULTS_DIR]     # default runs/pending-<UTC date>
#     bash bench/pending.sh --dry-run         # print the commands, run nothing
#     bash bench/pending.sh [--dry-run] --skip a,b [DIR]  # leave out steps a and b (when the
#                                             # device time left cannot hold them all)
#     bash bench/pending.sh [--dry-run] --only a,b [DIR]  # run steps a and b alone (in this
#                                             # file's order)
#
# Each step writes RESULTS_DIR/<step>/ (its log.txt and, where the bench writes one, its JSON)
# under a time limit, so that a step that hangs or runs out of memory does not stop the rest;
# RESULTS_DIR/queue.log says when each step started and ended and its exit status. It ends
# with "all done". Run it under `setsid` to have it outlive the shell that started it, and
# follow it from that call and later ones with `bash bench/collect.sh SECONDS MARKER`, e.g.
#     setsid nohup bash bench/pending.sh > /dev/null 2>&1 < /dev/null & sleep 2; bash bench/collect.sh 540 "end mm_train_chunk0"
set -u
dry=0 skip=, only=
[ "${1:-}" = "--dry-run" ] && { dry=1; shift; }
[ "${1:-}" = "--skip" ] && { skip=,$2,; shift 2; }
[ "${1:-}" = "--only" ] && { only=,$2,; shift 2; }
cd "$(dirname "$0")/.."
R=${1:-runs/pending-$(date -u +%Y%m%d)}
[[ $R = /* ]] || R=$PWD/$R
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$R/jaxcache}
[ $dry = 1 ] || mkdir -p "$R"

log() { [ $dry = 1 ] || echo "[$(date -u +%H:%M:%S)] $*" >> "$R/queue.log"; }
step() {  # step NAME SECONDS COMMAND...
    local name=$1 limit=$2; shift 2
    if [[ $skip = *,$name,* || ( -n $only && $only != *,$name,* ) ]]; then [ $dry = 1 ] && echo "$name: skipped"; log "skip $name"; return; fi
    if [ $dry = 1 ]; then echo "$name (<= ${limit} s): $*"; return; fi
    log "start $name: $*"
    mkdir -p "$R/$name"
    OUT="$R/$name" timeout "$limit" "$@" > "$R/$name/log.txt" 2>&1
    log "end $name rc $?"
}
[ $dry = 1 ] || nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >> "$R/queue.log" 2>&1

# The camera agent, faster (issue 7's 90% in 10 minutes is met at the gpu_images preset: seed
# 0 at 470 s, seed 1 at the evaluation after its last chunk, 610 s, both at about 650 env
# steps/s; BENCHMARKS.md, 2026-12-21 and 2026-12-22). On an H100 the preset's chunk ran 650.7
# env steps/s, 1,022 with the CNN all at once (cnn_chunk 0; 1.57x, 13.9 GiB of temporaries
# where the preset needs 1.1, XLA's analysis on the CPU) and 1,128 with the actor on the
# critics' CNN (actor_reads_critic_cnn, DrQ: 5 CNN passes an update instead of 9; 1.73x).
# First both together in a timed chunk beside the preset's, one run on one card; then a
# 10-minute run of each: cnn_chunk 0 alone (the same values as the preset's, tested in
# tests/test_networks.py, so it should learn as the preset does, at 1.57x the env steps a
# second) with seed 2, and with the DrQ actor (which changes what the actor learns from)
# with seed 0. The timed chunk is the third of 20 iterations, when every update samples a
# full window.
mm_chunk() {  # mm_chunk NAME SETTINGS...: one timed multimodal chunk of the gpu_images preset
    local name=$1; shift
    step mm_chunk_$name 240 python3 bench/bench_compile.py --agents gtrxl --layouts unrolled --obs multimodal \
        --preset gpu_images --drones 256 --chunks 3 --no-eval --set random_steps=0 --set iters_per_chunk=20 "$@"
}
mm_chunk preset
mm_chunk chunk0_actor --set cnn_chunk=0 --set actor_reads_critic_cnn=true
step mm_train_chunk0 900 python3 train.py --obs multimodal --seed 2 --out "$R/mm_train_chunk0/run" --minutes 10 \
    --no-progress --set cnn_chunk=0
step mm_train_chunk0_actor 900 python3 train.py --obs multimodal --seed 0 --out "$R/mm_train_chunk0_actor/run" \
    --minutes 10 --no-progress --set cnn_chunk=0 --set actor_reads_critic_cnn=true
# Where the CNN's time goes (its forward + backward was 64x the TF32 floor on 2026-12-14).
step cnn 420 python3 bench/bench_cnn.py
# Compile times from cold: without the cache the steps above filled.
step compile 600 env -u JAX_COMPILATION_CACHE_DIR python3 bench/bench_compile.py --agents gtrxl mlp --drones 1024 --chunks 3
step compile_noautotune 600 env -u JAX_COMPILATION_CACHE_DIR XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" \
    python3 bench/bench_compile.py --agents gtrxl mlp --drones 1024 --chunks 3
step networks 300 python3 bench/bench_networks.py --agents gtrxl --dtypes float32 \
    --cases actor_fwd,actor_fwd_bwd,critic_fwd,critic_fwd_bwd --iters 10
log "all done"
