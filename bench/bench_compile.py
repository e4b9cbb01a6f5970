"""How long the training programs take to compile, and what a chunk costs once compiled.

    python bench/bench_compile.py --agents gtrxl mlp --drones 1024 --set sac.batch_size=512
    python bench/bench_compile.py --agents gtrxl --layouts unrolled   # GTrXL layers one way only
    XLA_FLAGS=--xla_gpu_autotune_level=0 python bench/bench_compile.py ...   # autotuning off
    python bench/bench_compile.py --quick                                    # CPU smoke run
    python bench/bench_compile.py --agents gtrxl --layouts unrolled --obs multimodal --preset gpu_images \
        --drones 256 --chunks 2 --no-eval --set random_steps=0 --set iters_per_chunk=20 --set net.cnn_chunk=0
                      # what a multimodal chunk costs with the CNN all at once (env steps/s of the last chunk)

A cold `python train.py` waits for `init`, `run_chunk` and `evaluate` to compile before it
learns anything; on the GPU that was most of the first chunk (157 s of a 273 s run to 90%
success; docs/results.md, "Compile times"). For each agent this times, separately:
`init`'s lowering, compile and run (with `demos`, the expert's flight), the chunk's and
the evaluation's tracing and lowering to StableHLO and XLA's compile, and then `--chunks`
runs of the compiled chunk and one evaluation, so a compiler flag's saving can be weighed
against what it costs at run time.
The MLP agent, same env and sizes, is the baseline in the same run (the difference is the
GTrXL); the GTrXL is compiled with its layers unrolled (the default) and scanned unless
`--layouts` names one. With `JAX_COMPILATION_CACHE_DIR` set and warm, "compile" is the
cache's load time.
Every row carries XLA's memory plan of the chunk (`chunk_argument_gib`: replay and state;
`chunk_temp_gib`: the temporaries); `--memory-only` compiles the chunk against abstract shapes
and stops there, so a size that would not fit the card can be weighed on any machine:
    python bench/bench_compile.py --memory-only --agents gtrxl --layouts unrolled --obs multimodal \
        --preset gpu_images --drones 256 --set net.cnn_chunk=0
`--lower-only` times what comes before any compile (the tracing and lowering; a warm
start's most), with no card needed:
    python bench/bench_compile.py --lower-only --agents gtrxl --layouts unrolled --obs multimodal \
        --preset gpu_encoder --set encoder=DIR
Writes $OUT/bench_compile.json when $OUT is set.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

from jaxuav.encoder import cache as encoder_cache  # noqa: E402
from jaxuav.training import config as C  # noqa: E402
from jaxuav.training import program as T  # noqa: E402


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    jax.block_until_ready(out)
    return out, time.perf_counter() - t


def measure(agent: str, layout: str | None, args) -> dict:
    cfg = C.preset(args.preset, net=dict(arch=agent), env=dict(obs=args.obs), seed=0, scene=args.scene,
                   num_drones=args.drones, total_steps=10**9, eval_episodes=args.eval_episodes)
    if args.quick:
        cfg = C.override(cfg, ["random_steps=0", "iters_per_chunk=2", "sac.batch_size=4", "replay_size=512",
                               "env.max_steps=20"])
    layers = [f"net.gtrxl.scan_layers={str(layout == 'scan').lower()}"] if layout else []
    cfg = encoder_cache.resolve(C.override(cfg, list(args.set) + layers))  # encoder=auto: the cache's
    key = jax.random.PRNGKey(0)
    row = {"agent": cfg.net.arch, "layers": layout, "obs": cfg.env.obs, "drones": cfg.num_drones,
           "batch": cfg.sac.batch_size,
           "grad_updates_per_step": cfg.sac.grad_updates_per_step, "iters_per_chunk": cfg.iters_per_chunk}
    if args.lower_only:  # builds a trainer of its own for each rep
        return row | _lowerings(cfg, key, args.reps)
    tr = T.make_train(cfg)
    if args.memory_only:  # abstract shapes: nothing is allocated or run
        ts = jax.eval_shape(tr.init, key)
    else:
        # init's own compile apart from its run (the reset, and with `demos` the expert's flight)
        lowered_i, row["init_lower_s"] = _timed(lambda: tr.init.lower(key))
        init, row["init_compile_s"] = _timed(lambda: lowered_i.compile())
        ts, row["init_run_s"] = _timed(lambda: init(key))
        row["init_s"] = round(row["init_lower_s"] + row["init_compile_s"] + row["init_run_s"], 2)
    # The compiled chunk holds the learning branch whether or not the timed chunks take it
    # (it waits for random_steps and a full window in the replay): compile times do not
    # depend on it, run times do (learning_fraction_last_chunk says which was timed).
    lowered, row["chunk_lower_s"] = _timed(lambda: tr.run_chunk.lower(ts))
    row["chunk_stablehlo_mb"] = round(len(lowered.as_text()) / 1e6, 2)
    chunk, row["chunk_compile_s"] = _timed(lambda: lowered.compile())
    mem = chunk.memory_analysis()  # XLA's plan: a card holds the arguments (replay, state) and the temporaries
    if mem is not None:
        row["chunk_argument_gib"] = round(mem.argument_size_in_bytes / 2**30, 2)
        row["chunk_temp_gib"] = round(mem.temp_size_in_bytes / 2**30, 2)
    if args.memory_only:
        return row
    times = []
    for _ in range(args.chunks):
        (ts, m), dt = _timed(lambda: chunk(ts))
        times.append(dt)
    row["chunk_run_s"] = times
    row["learning_fraction_last_chunk"] = float(m["chunk/learning_fraction"])
    row["env_steps_per_s_last_chunk"] = round(cfg.num_drones * cfg.iters_per_chunk / times[-1], 1)
    if args.no_eval:
        row["compile_total_s"] = round(row["chunk_lower_s"] + row["chunk_compile_s"], 2)
        return row
    lowered_e, row["eval_lower_s"] = _timed(lambda: tr.evaluate.lower(ts.sac.actor, key))
    ev, row["eval_compile_s"] = _timed(lambda: lowered_e.compile())
    _, row["eval_run_s"] = _timed(lambda: ev(ts.sac.actor, key))
    row["compile_total_s"] = round(row["chunk_lower_s"] + row["chunk_compile_s"] + row["eval_lower_s"]
                                   + row["eval_compile_s"], 2)
    return row


def _lowerings(cfg, key, reps: int) -> dict:
    """What a run does before its first compile starts, as `training.runner` does it: the
    state `init` will return (`jax.eval_shape`, the tracing of `init`), then `init`, the chunk
    and the evaluation traced and lowered to StableHLO. With a warm compilation cache this is
    most of the start-up. Each the best of `reps`, every rep from empty caches."""
    best = {}
    for _ in range(reps):
        jax.clear_caches()
        tr = T.make_train(cfg)
        ts, took = _timed(lambda: jax.eval_shape(tr.init, key))
        row = {"init_state_s": took}
        for name, program, args in (("init", tr.init, (key,)), ("chunk", tr.run_chunk, (ts,)),
                                    ("eval", tr.evaluate, (ts.sac.actor, key))):
            row[f"{name}_lower_s"] = _timed(lambda: program.lower(*args))[1]
        row["lower_total_s"] = sum(row.values())
        best = {k: round(min(v, best.get(k, v)), 2) for k, v in row.items()}
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke run)")
    ap.add_argument("--agents", nargs="+", default=["gtrxl", "mlp"])
    ap.add_argument("--layouts", nargs="+", default=["unrolled", "scan"], choices=["unrolled", "scan"],
                    help="GTrXL layers as one lax.scan and/or unrolled")
    ap.add_argument("--obs", default="sensor")
    ap.add_argument("--drones", type=int, default=1024)
    ap.add_argument("--scene", default="scenes/env1.toml")
    ap.add_argument("--preset", default="gpu")
    ap.add_argument("--eval-episodes", type=int, default=64)
    ap.add_argument("--chunks", type=int, default=3, help="timed runs of the compiled chunk")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config overrides")
    ap.add_argument("--memory-only", action="store_true",
                    help="compile the chunk against abstract shapes and report its memory plan; run nothing")
    ap.add_argument("--lower-only", action="store_true",
                    help="time the tracing and lowering of init, the chunk and the evaluation (best of --reps); "
                         "compile and run nothing")
    ap.add_argument("--reps", type=int, default=3, help="repetitions of --lower-only")
    ap.add_argument("--no-eval", action="store_true",
                    help="time the training chunk only (compile_total_s then leaves out the evaluation)")
    args = ap.parse_args(argv)
    if args.quick:
        args.drones, args.eval_episodes, args.chunks, args.preset = 4, 2, 1, "cpu_gtrxl"
    dev = jax.devices()[0]
    res = {"device": f"{dev.platform}:{dev.device_kind}", "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "compilation_cache_dir": jax.config.jax_compilation_cache_dir, "rows": []}
    print(f"device {res['device']}; XLA_FLAGS={res['xla_flags']!r}; cache {res['compilation_cache_dir']}", flush=True)
    for agent in args.agents:
        for layout in args.layouts if agent == "gtrxl" else [None]:
            row = measure(agent, layout, args)
            res["rows"].append(row)
            print(json.dumps(row), flush=True)
    out = os.environ.get("OUT")
    if out:
        pathlib.Path(out).mkdir(parents=True, exist_ok=True)
        pathlib.Path(out, "bench_compile.json").write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
