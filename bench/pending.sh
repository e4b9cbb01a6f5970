#!/bin/bash
# The GPU measurements that BENCHMARKS.md lists under "Not yet measured", one after the other
# (never two on the card at once, so each wall-clock is a lone run's): issue 7's runs in
# BENCHMARKS' order, then the compile, CNN and network follow-ups.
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
#     setsid nohup bash bench/pending.sh > /dev/null 2>&1 < /dev/null & sleep 2; bash bench/collect.sh 540 "end mm_train"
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

# Issue 7, sensor: MLP-SAC with 16 updates of 512 a step (the gpu preset takes 4), seeds 0-2
# one after the other in one process, at the preset's 1,024 drones and then at 2,048. At 4 a
# step, 2 of 3 seeds reached 90% within 5 minutes both at 1,024 drones (H100, 2026-12-21)
# and at 2,048 (H200, 2026-12-22), the stalled seed passing 3 obstacles at nearly every
# evaluation. At 1,024 the seeds that got through needed 2.3-2.7M env steps (8.8-10.4k
# updates; the CPU's three seeds 2.1-2.7M), at 2,048 12.9M and 20.5M (25k and 40k updates):
# each transition replayed half as often cost 5-8x the env steps. On the H200 the chunk's
# iteration is about 9 ms of env step at either size and 0.45 ms an update, so 16 updates a
# step run about 990 updates/s where 4 ran 375 (BENCHMARKS.md, 2026-12-22, twenty-first
# session): whether four times the replay of each transition, at about 1.5x the chunk's
# time an env step (16 ms an iteration, not 10.7), takes all three seeds through.
step mlp_g16 1050 python3 bench/bench_train.py corridor --agent mlp --minutes 5 --seeds 0 1 2 \
    --set sac.grad_updates_per_step=16
step mlp_2048_g16 1050 python3 bench/bench_train.py corridor --agent mlp --minutes 5 --seeds 0 1 2 --drones 2048 \
    --set sac.grad_updates_per_step=16
# Issue 7, multimodal: 90% in 10 minutes is the target. The gpu_images preset (one CNN for
# both twin critics, n_step 1) reached 100% at one evaluation, 470 s into its 10 minutes, seed
# 0, at 659 env steps/s on an H100, the update's CNN nearly all of it; its later evaluations
# fell back to 0% (BENCHMARKS.md, 2026-12-21 twentieth session). First whether the CNN all at
# once (cnn_chunk 0: the 544 images of a batch, no rematerialised 17-step scan) fits and learns
# in its timed chunk, with lax's convolutions and with patch_conv's matmuls (cnn_conv), beside
# the preset's cnn_chunk 1 (17 rematerialised steps of 32 images), so the sweep's rows come
# from one run on one card. Then the 10-minute run with seed 1, with the fastest of those that
# learned: whether a second seed also reaches 90%, and whether it keeps it. The timed chunk
# is the third of 20 iterations, when every update samples a full window.
mm_chunk() {  # mm_chunk CNN_CHUNK CNN_CONV: one timed multimodal chunk, step mm_chunk<CHUNK>_<CONV>
    step mm_chunk$1_$2 240 python3 bench/bench_compile.py --agents gtrxl --layouts unrolled --obs multimodal \
        --preset gpu_images --drones 256 --chunks 3 --no-eval --set random_steps=0 --set iters_per_chunk=20 \
        --set cnn_chunk=$1 --set cnn_conv=$2
}
mm_chunk 1 xla
# The actor on the critics' CNN with the gradient stopped (DrQ): 5 CNN passes an update
# instead of 9 (tests/test_sac.py counts them); not yet in a preset, nor timed.
step mm_chunk1_xla_actor 240 python3 bench/bench_compile.py --agents gtrxl --layouts unrolled --obs multimodal \
    --preset gpu_images --drones 256 --chunks 3 --no-eval --set random_steps=0 --set iters_per_chunk=20 \
    --set actor_reads_critic_cnn=true
mm_chunk 0 xla
mm_chunk 0 patches
best="1 xla"
[ $dry = 1 ] || best=$(python3 - "$R" <<'EOF_PY'
import json, pathlib, sys
rows = []
for f in pathlib.Path(sys.argv[1]).glob("mm_chunk*/bench_compile.json"):
    parts = f.parent.name[len("mm_chunk"):].split("_")
    if len(parts) != 2:  # a variant beyond cnn_chunk and cnn_conv (mm_chunk1_xla_actor): not the preset's
        continue
    chunk, conv = parts
    for r in json.loads(f.read_text())["rows"]:
        if r.get("learning_fraction_last_chunk") == 1.0:
            rows.append((r["env_steps_per_s_last_chunk"], chunk, conv))
print(*max(rows)[1:] if rows else ("1", "xla"))
EOF_PY
)
log "mm_train cnn_chunk cnn_conv: $best"
set -- $best
step mm_train 900 python3 train.py --obs multimodal --seed 1 --out "$R/mm_train/run" --minutes 10 --no-progress \
    --set cnn_chunk=$1 --set cnn_conv=$2
# Where the CNN's time goes (its forward + backward was 64x the TF32 floor on 2026-12-14).
step cnn 420 python3 bench/bench_cnn.py
# Compile times from cold: without the cache the steps above filled.
step compile 600 env -u JAX_COMPILATION_CACHE_DIR python3 bench/bench_compile.py --agents gtrxl mlp --drones 1024 --chunks 3
step compile_noautotune 600 env -u JAX_COMPILATION_CACHE_DIR XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" \
    python3 bench/bench_compile.py --agents gtrxl mlp --drones 1024 --chunks 3
step networks 300 python3 bench/bench_networks.py --agents gtrxl --dtypes float32 \
    --cases actor_fwd,actor_fwd_bwd,critic_fwd,critic_fwd_bwd --iters 10
log "all done"
