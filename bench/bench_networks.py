"""Benchmark of the agent's networks (paper 5.1, Tables 1-2) on the default JAX device.

Times forward and backward passes of the actor and the twin critics on a batch of replayed
windows (default 256 x 16 steps of 144 x 256 images, the paper's sizes), float32 and bfloat16,
GTrXL agent and MLP baseline side by side, plus one acting step for a batch of drones; checks
that the step path still matches the window path in each dtype.

    python bench/bench_networks.py                 # full size, meant for the GPU
    python bench/bench_networks.py --quick         # tiny sizes, a CPU smoke test

Prints a table with the device name and, if $OUT is set, writes $OUT/bench_networks.json.

Cases (all jitted, inputs passed as arguments, timed after warmup with block_until_ready):
    actor_fwd           actor_window over the batch
    actor_fwd_bwd       grad of an actor-only surrogate (mean log-prob of sampled actions)
    actor_loss_fwd_bwd  grad of the SAC actor loss: actor window, sample, twin-critic two-stream
    critic_fwd          twin critic_window over the batch
    critic_fwd_bwd      grad of the twin-critic MSE loss
    critic_two_stream   twin critic_two_stream over the batch (forward)
    actor_step          one acting step for `batch` drones, memory carried
    step_vs_window      max |step path - window path| of the actor outputs on 8 windows
    bf16_vs_f32_mean    max |actor mean in bf16 - in f32|, same parameters, 8 windows

At full size the twin-critic backward keeps the CNN activations of 2 x 4096 images; if a case
runs out of memory it is reported as an error and the others still run (lower --batch).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time
import traceback

import jax
import jax.numpy as jnp

from jaxuav.agents import networks as N

V_MAX = 2.0
ALPHA = 0.2


def _data(key, batch, window, image_hw):
    k_state, k_image, k_act, k_first = jax.random.split(key, 4)
    obs = {
        "state": jax.random.normal(k_state, (batch, window, 10)),
        "image": jax.random.randint(k_image, (batch, window) + image_hw, 0, 256, jnp.int32).astype(
            jnp.uint8
        ),
    }
    act = jax.random.uniform(k_act, (batch, window, 3), minval=-V_MAX, maxval=V_MAX)
    # About one episode start per four windows, at a random position, plus window starts.
    first = jax.random.bernoulli(k_first, 0.25 / window, (batch, window))
    return obs, act, first


def _cases(nets):
    """name -> function of (actor_params, critic_params, obs, act, first, key)."""
    batched_actor = jax.vmap(nets.actor_window, in_axes=(None, 0, 0))
    batched_critic = jax.vmap(nets.critic_window, in_axes=(None, 0, 0, 0))
    batched_two_stream = jax.vmap(nets.critic_two_stream, in_axes=(None, 0, 0, 0, 0))
    batched_sample = jax.vmap(nets.sample_action, in_axes=(0, 0, 0, None))

    def sample(actor_params, obs, first, key):
        mean, log_std = batched_actor(actor_params, obs, first)
        return batched_sample(jax.random.split(key, mean.shape[0]), mean, log_std, V_MAX)

    def actor_surrogate(actor_params, obs, first, key):
        _, log_prob = sample(actor_params, obs, first, key)
        return jnp.mean(log_prob)

    def actor_loss(actor_params, critic_params, obs, act, first, key):
        policy_act, log_prob = sample(actor_params, obs, first, key)
        q = batched_two_stream(critic_params, obs, act, policy_act, first)
        return jnp.mean(ALPHA * log_prob - jnp.min(q, axis=1))

    def critic_loss(critic_params, obs, act, first, key):
        q = batched_critic(critic_params, obs, act, first)
        target = jax.random.normal(key, q.shape[:1] + q.shape[2:])
        return jnp.mean((q - target[:, None]) ** 2)

    def acting_step(actor_params, obs, first, memory):
        return jax.vmap(nets.actor_step, in_axes=(None, 0, 0, 0))(actor_params, obs, first, memory)

    return {
        "actor_fwd": lambda pa, pc, obs, act, first, key: batched_actor(pa, obs, first),
        "actor_fwd_bwd": lambda pa, pc, obs, act, first, key: jax.value_and_grad(
            actor_surrogate
        )(pa, obs, first, key),
        "actor_loss_fwd_bwd": lambda pa, pc, obs, act, first, key: jax.value_and_grad(
            actor_loss
        )(pa, pc, obs, act, first, key),
        "critic_fwd": lambda pa, pc, obs, act, first, key: batched_critic(pc, obs, act, first),
        "critic_fwd_bwd": lambda pa, pc, obs, act, first, key: jax.value_and_grad(critic_loss)(
            pc, obs, act, first, key
        ),
        "critic_two_stream": lambda pa, pc, obs, act, first, key: batched_two_stream(
            pc, obs, act, act[:, ::-1], first
        ),
    }, acting_step


def time_compiled(fn, args, warmup, iters) -> dict:
    """Compile jitted `fn` for `args`, run it `warmup` times, then time `iters` calls."""
    start = time.perf_counter()
    compiled = fn.lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    compile_s = time.perf_counter() - start
    for _ in range(warmup):
        jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return {
        "compile_and_first_s": compile_s,
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
    }


def _time(fn, args, warmup, iters, flop_fn=None):
    """`time_compiled`, plus GFLOP from `flop_fn` (default `fn`) lowered, not compiled: XLA
    counts a loop body once, so a chunked CNN's FLOPs come from its all-at-once twin."""
    row = time_compiled(fn, args, warmup, iters)
    # XLA's own count of the program's FLOPs: with the time, the achieved rate against the
    # card's peak is the distance to the compute floor. XLA:GPU has no cost analysis before
    # compiling (measured: none on an H100), so the count comes from the CPU lowering.
    try:
        cost = (flop_fn or fn).trace(*args).lower(lowering_platforms=("cpu",)).cost_analysis()
    except Exception as error:  # a count that fails must not lose the timing
        print(f"  (no FLOP count: {type(error).__name__}: {str(error)[:120]})", flush=True)
        cost = None
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    if cost and cost.get("flops"):
        row["gflop"] = float(cost["flops"]) / 1e9
        row["tflop_per_s"] = float(cost["flops"]) / (row["min_ms"] * 1e9)
    return row


def _step_vs_window(nets, actor_params, obs, first, sequences):
    """Max |step path - window path| over mean and log_std for a few sequences."""

    @jax.jit
    def run(actor_params, obs, first):
        def one(obs, first):
            window = nets.actor_window(actor_params, obs, first)

            def body(memory, inputs):
                out, memory = nets.actor_step(actor_params, *inputs, memory)
                return memory, out

            steps = jax.lax.scan(body, nets.actor_init_memory(), (obs, first))[1]
            return jax.tree.map(lambda a, b: jnp.max(jnp.abs(a - b)), window, steps)

        return jax.tree.map(jnp.max, jax.vmap(one)(obs, first))

    sub = jax.tree.map(lambda x: x[:sequences], (obs, first))
    diffs = run(actor_params, *sub)
    return float(max(diffs))


def _print_row(row):
    label = f"{row['agent']:6s} {row['dtype']:9s} {row['case']:20s}"
    if "error" in row:
        print(f"{label} ERROR {row['error'][:80]}", flush=True)
    elif row["case"] == "step_vs_window":
        print(f"{label} max |step - window| = {row['max_abs_diff']:.2e} "
              f"(within 1e-2: {row['within_1e-2']})", flush=True)
    elif row["case"] == "bf16_vs_f32_mean":
        print(f"{label} max |actor mean bf16 - f32| = {row['max_abs_diff']:.2e}", flush=True)
    else:
        print(f"{label} {row['median_ms']:10.2f} {row['min_ms']:9.2f} "
              f"{row['compile_and_first_s']:10.2f} {row.get('gflop', float('nan')):9.1f} "
              f"{row.get('tflop_per_s', float('nan')):8.2f}", flush=True)


def _save(header, results):
    out_dir = os.environ.get("OUT")
    if not out_dir:
        return None
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "bench_networks.json")
    with open(path, "w") as f:
        json.dump({"header": header, "results": results}, f, indent=2)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke test)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--window", type=int, default=16)
    parser.add_argument("--height", type=int, default=144)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--agents", default="gtrxl,mlp")
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--cases", default="", help="comma-separated subset of the timed cases (default all)")
    parser.add_argument("--cnn-chunk", type=int, default=N.NetworkConfig().cnn_chunk,
                        help="images per rematerialised CNN step (net.cnn_chunk; 0: all at once)")
    args = parser.parse_args(argv)
    if args.quick:
        args.batch, args.window, args.iters, args.warmup = 2, 4, 2, 1
        args.height = args.width = N.CNN_MIN_SIDE
    image_hw = (args.height, args.width)

    device = jax.devices()[0]
    header = {
        "device": f"{device.platform}:{device.device_kind}",
        "jax": jax.__version__,
        "python": platform.python_version(),
        "batch": args.batch,
        "window": args.window,
        "image_hw": list(image_hw),
        "iters": args.iters,
        "warmup": args.warmup,
    }
    print(
        f"device {header['device']}  jax {header['jax']}  batch {args.batch} x window "
        f"{args.window}  image {image_hw[0]}x{image_hw[1]}  ({args.iters} timed iters)"
    )
    obs, act, first = _data(jax.random.key(0), args.batch, args.window, image_hw)
    results = []

    def emit(row):
        # Rows print (and the JSON is rewritten) as they finish, so a run cut off by a time
        # limit still reports what it measured.
        results.append(row)
        _print_row(row)
        _save(header, results)

    print(f"{'agent':6s} {'dtype':9s} {'case':20s} {'median ms':>10s} {'min ms':>9s} "
          f"{'compile s':>10s} {'GFLOP':>9s} {'TFLOP/s':>8s}", flush=True)
    for agent in args.agents.split(","):
        # Same key and float32 parameters for every dtype, so the outputs are comparable.
        reference_means = {}
        for dtype in args.dtypes.split(","):
            net = N.NetworkConfig(arch=agent, dtype=dtype, cnn_chunk=args.cnn_chunk)
            config = N.NetworkSpec(net=net, image_hw=image_hw)  # an image size: the multimodal networks
            nets = N.make_networks(config)
            k_actor, k_critic = jax.random.split(jax.random.key(1))
            one = jax.tree.map(lambda x: x[0], (obs, act))
            actor_params = jax.jit(nets.actor_init)(k_actor, one[0])
            critic_params = jax.jit(nets.critic_init)(k_critic, *one)
            cases, acting_step = _cases(nets)
            whole_cases, _ = _cases(N.make_networks(
                dataclasses.replace(config, net=dataclasses.replace(net, cnn_chunk=0))))
            if args.cases:
                wanted = args.cases.split(",")
                unknown = sorted(set(wanted) - set(cases))
                if unknown:
                    parser.error(f"--cases: unknown {', '.join(unknown)} (known: {', '.join(cases)})")
                cases = {k: v for k, v in cases.items() if k in wanted}
            inputs = (actor_params, critic_params, obs, act, first, jax.random.key(2))
            for name, fn in cases.items():
                row = {"agent": net.arch, "dtype": dtype, "case": name}
                try:
                    row.update(_time(jax.jit(fn), inputs, args.warmup, args.iters, jax.jit(whole_cases[name])))
                except Exception as error:  # an OOM in one case should not lose the others
                    row["error"] = f"{type(error).__name__}: {error}"[:500]
                    traceback.print_exc()
                emit(row)
            memory = jax.tree.map(
                lambda m: jnp.broadcast_to(m, (args.batch,) + m.shape), nets.actor_init_memory()
            )
            step_obs = jax.tree.map(lambda x: x[:, 0], obs)
            row = {"agent": net.arch, "dtype": dtype, "case": "actor_step"}
            row.update(
                _time(
                    jax.jit(acting_step),
                    (actor_params, step_obs, first[:, 0], memory),
                    args.warmup,
                    args.iters,
                )
            )
            emit(row)
            sequences = min(8, args.batch)
            sub = jax.tree.map(lambda x: x[:sequences], (obs, first))
            reference_means[dtype] = jax.jit(jax.vmap(nets.actor_window, in_axes=(None, 0, 0)))(
                actor_params, *sub
            )[0]
            diff = _step_vs_window(nets, actor_params, obs, first, sequences)
            emit(
                {
                    "agent": net.arch,
                    "dtype": dtype,
                    "case": "step_vs_window",
                    "max_abs_diff": diff,
                    "within_1e-2": diff < 1e-2,
                }
            )
        if "float32" in reference_means and "bfloat16" in reference_means:
            deviation = jnp.max(jnp.abs(reference_means["bfloat16"] - reference_means["float32"]))
            emit(
                {
                    "agent": net.arch,
                    "dtype": "bfloat16",
                    "case": "bf16_vs_f32_mean",
                    "max_abs_diff": float(deviation),
                }
            )

    path = _save(header, results)
    if path:
        print(f"wrote {path}")
    return results


if __name__ == "__main__":
    main()
