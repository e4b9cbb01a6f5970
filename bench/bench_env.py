"""CorridorEnv throughput: decision steps/s, sensor and multimodal, with baselines in the same run.

    python bench/bench_env.py                  # GPU: env1, 256 / 4096 / 16384 / 65536 drones
    python bench/bench_env.py --quick          # CPU smoke run
    python bench/bench_env.py --memory --mm-counts 131072 262144 --steps 4   # XLA's memory plan only
    python bench/bench_env.py --robust [--quick] [--camera-only]   # dynamics randomisation + sensor models on vs off

One env step = K = 20 physics substeps (PID + motors + mjx.step), the substep-wise collision
and limit checks, rewards, and in multimodal mode a 144 x 256 depth render + grayscale.
Baselines, same scene, same drones, same card:
  * bare `mjx.step` x K on the World's contact-free physics model with the same integrator
    (the physics floor of an env step), and with contacts on (MJX's own collision pipeline,
    the design's baseline, docs/DESIGN.md);
  * vmapped `mjx.ray` at 144 x 256 (the rendering baseline), at the drone counts it fits.
Batches that do not fit are reported as such; the largest batch tried that fits is listed.
With --robust, instead: the env's decision steps/s (sensor and multimodal) and the camera's
rays/s (render + grayscale) with every dynamics randomisation and sensor model on (`ROBUST`)
against all off, in the same run, and their ratios; then the camera with each depth model
alone, and with the range noise's normal by erf_inv (the code before its table). Each
off / on pair is timed in turns, `--reps` calls of each, and compared by their medians.
Writes $OUT/bench_env.json when $OUT is set.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import re
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jaxuav.sim._mjx import mjx  # noqa: E402  (without MJX's warp notice)

from jaxuav.sim import camera as C  # noqa: E402
from jaxuav.envs import corridor as E  # noqa: E402
from jaxuav.sim import flight  # noqa: E402
from jaxuav.sim import randomize as R  # noqa: E402
from jaxuav.sim import sensors as S  # noqa: E402

# Every model on, at plausible training ranges: what `--robust` times against all off.
ROBUST = dict(
    dynamics=R.DynamicsNoise(mass=(-0.2, 0.2), inertia=(-0.2, 0.2), thrust=(-0.1, 0.1), torque=(-0.1, 0.1),
                             motor_tau=(-0.3, 0.3), drag=(-0.3, 0.3), wind=(0.0, 3.0), gust=0.5),
    sensors=S.SensorNoise(depth_noise=0.05, depth_quantum=0.01, dropout=0.01, edge_dropout=0.2, pos_noise=0.02,
                          vel_noise=0.05, att_noise=0.01, obs_latency=1, action_latency=1),
)


def timeit(f, x, reps):
    out = f(x)
    jax.block_until_ready(out)
    t = time.perf_counter()
    for _ in range(reps):
        out = f(x)
    jax.block_until_ready(out)
    return (time.perf_counter() - t) / reps


def env_program(env, n, steps):
    """(reset, run): jitted vmapped AutoReset(env).reset and a scan of `steps` steps for n drones."""
    wrapped = E.AutoReset(env)
    reset = jax.jit(jax.vmap(wrapped.reset))
    action = jnp.tile(jnp.array([0.0, 1.0, 0.0]), (n, 1))

    @jax.jit
    def run(s):
        # Every step's observation feeds a checksum: returning only the reward let XLA drop
        # the camera from the loop (measured: the multimodal program had the sensor one's FLOPs).
        def body(carry, _):
            s, check = carry
            s = jax.vmap(wrapped.step)(s, action)
            check = check + sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(s.obs))
            return (s, check), None
        (s, check), _ = jax.lax.scan(body, (s, jnp.float32(0.0)), None, length=steps)
        return s.reward, check

    return reset, run


def _env_started(env, n, steps):
    """jit(scan(vmap(AutoReset(env).step))) for n drones, and its first state."""
    reset, run = env_program(env, n, steps)
    return run, reset(jax.random.split(jax.random.PRNGKey(0), n))


def env_call(env, n, steps):
    """(call, decision steps): one blocking call of `_env_started`'s program, compiled by a
    first call here, and the decision steps it takes."""
    run, s = _env_started(env, n, steps)
    call = lambda: jax.block_until_ready(run(s))  # noqa: E731
    call()
    return call, n * steps


def env_rate(env, n, steps, reps):
    """Decision steps/s of jit(scan(vmap(AutoReset(env).step))) for n drones, over `reps`
    calls dispatched back to back."""
    run, s = _env_started(env, n, steps)
    return n * steps / timeit(run, s, reps)


def interleaved(a, b, reps):
    """Median seconds of `reps` calls of each of two compiled `*_call` thunks, taken in turns
    (a, b, a, b, ...), so that a drift of the card's clocks or of the host falls on both
    alike: timed as all of one, then all of the other, 3 calls each, the "off" rates of one
    run's camera rows spread by 8% and an "on" came out 14% faster than its "off"."""
    times = ([], [])
    for _ in range(reps):
        for call, out in zip((a, b), times):
            t = time.perf_counter()
            call()
            out.append(time.perf_counter() - t)
    return tuple(sorted(t)[len(t) // 2] for t in times)


_INSTR = re.compile(r"^\s*(?:ROOT )?%?([\w.-]+) = (.*?) ([a-z][\w-]*)\(")
_ARRAY = re.compile(r"\b(pred|s8|u8|s16|u16|bf16|f16|s32|u32|f32|s64|u64|f64)\[([\d,]*)\]")
_COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.-]+) .*\{\s*$")
_FUSION_CALL = re.compile(r" fusion\(.*calls=%?([\w.-]+)")
# Views of other buffers, and control flow whose results are its body's.
_ALIASES = {"bitcast", "get-tuple-element", "tuple", "parameter", "while", "conditional", "call"}
_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "bf16": 2, "f16": 2, "s32": 4, "u32": 4, "f32": 4,
          "s64": 8, "u64": 8, "f64": 8}


def largest_values(hlo_text, top=6):
    """The `top` largest values that get a buffer of their own in an optimised HLO module, as
    (name, op, MiB, array types): instructions of the entry and control-flow computations,
    not the insides of fusions (registers) nor views (bitcasts, tuple elements, parameters,
    loop results); a tuple result counts all its arrays (a multi-output fusion, a gemm and
    its workspace; the first three are listed)."""
    fused = set(_FUSION_CALL.findall(hlo_text))
    found, inside = [], False
    for line in hlo_text.splitlines():
        head = _COMPUTATION.match(line)
        if head:
            inside = head.group(1) in fused
            continue
        m = None if inside else _INSTR.match(line)
        if m and m.group(3) not in _ALIASES:
            arrays = _ARRAY.findall(m.group(2))
            size = sum(_BYTES[t] * math.prod(int(d) for d in dims.split(",") if d) for t, dims in arrays)
            found.append((size, m.group(1), m.group(3), " ".join(f"{t}[{d}]" for t, d in arrays[:3])))
    found.sort(reverse=True)
    return [(name, op, round(size / 2**20, 1), types) for size, name, op, types in found[:top]]


def env_memory(env, n, steps):
    """Compile (never run) the reset and the stepping program for n drones and report what XLA
    plans for them in MiB (memory_analysis) with the largest buffers of the optimised HLO, and
    whether the larger plan fits this process's device memory limit."""
    reset, run = env_program(env, n, steps)
    keys = jax.eval_shape(lambda: jax.random.split(jax.random.PRNGKey(0), n))
    s = jax.eval_shape(reset, keys)
    out, need = {}, []
    for label, fn, arg in (("reset", reset, keys), ("run", run, s)):
        exe = fn.lower(arg).compile()
        mem = exe.memory_analysis()
        mib = {k: round(getattr(mem, f"{k}_size_in_bytes") / 2**20, 1)
               for k in ("argument", "output", "alias", "temp", "generated_code")} if mem is not None else {}
        if mib:
            need.append(mib["argument"] + mib["output"] - mib["alias"] + mib["temp"])
        out[label] = {"mib": mib, "largest": largest_values(exe.as_text())}
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats and need:
        out["need_mib"] = max(need)
        out["process_limit_mib"] = round(stats["bytes_limit"] / 2**20, 1)
        out["fits"] = out["need_mib"] <= out["process_limit_mib"]
    return out


def bare_step_rate(world, model, n, substeps, steps, reps, integrator):
    m = model.replace(opt=model.opt.replace(integrator=flight.INTEGRATORS[integrator]))
    d0 = mjx.make_data(m)
    d0 = d0.replace(qpos=d0.qpos.at[2].set(1.0))
    ds = jax.vmap(lambda _: d0)(jnp.arange(n))

    @jax.jit
    def run(ds):
        def body(ds, _):
            return jax.vmap(mjx.step, in_axes=(None, 0))(m, ds), None
        return jax.lax.scan(body, ds, None, length=steps * substeps)[0].qpos

    return n * steps / timeit(run, ds, reps)


def mjx_ray_rate(world, cam, n, reps):
    layout = world.nominal
    pos = jnp.tile(jnp.asarray(world.corridor.start, jnp.float32), (n, 1))
    quat = jnp.tile(jnp.array([1.0, 0, 0, 0], jnp.float32), (n, 1))
    f = jax.jit(jax.vmap(lambda p, q: C.render_depth_mjx(world, layout, p, q, cam)))
    return n / timeit(lambda x: f(*x), (pos, quat), reps)


def camera_call(world, cam, n, noise=None, **patch):
    """(call, rays): one blocking call of jit(vmap(render_depth -> [noisy_depth] ->
    to_grayscale)) for n drones, compiled here with each `patch` NAME=FN in place of
    `sensors.NAME` while it traces, and the rays it casts."""
    layout = world.nominal
    pos = jnp.tile(jnp.asarray(world.corridor.start, jnp.float32), (n, 1))
    quat = jnp.tile(jnp.array([1.0, 0, 0, 0], jnp.float32), (n, 1))
    keys = jax.random.split(jax.random.PRNGKey(0), n)

    def frame(p, q, k):
        depth = C.render_depth(world, layout, p, q, cam)
        if noise is not None:
            depth = S.noisy_depth(k, depth, noise, cam.max_range)
        return C.to_grayscale(depth, cam.max_range)

    f = jax.jit(jax.vmap(frame))
    call = lambda: jax.block_until_ready(f(pos, quat, keys))  # noqa: E731
    saved = {name: getattr(S, name) for name in patch}
    try:  # the first call traces f, with the patches in place
        for name, fn in patch.items():
            setattr(S, name, fn)
        call()
    finally:
        for name, fn in saved.items():
            setattr(S, name, fn)
    return call, n * cam.height * cam.width


def robust_rows(sensor, multi, counts, mm_counts, steps, reps, cam, camera_only=False):
    """--robust: each rate with the models off and on, and on / off (`camera_only`: the
    camera's rows alone, at the multimodal counts)."""
    rows = []

    def pair(label, n, off, on, unit):
        (call_off, work), (call_on, _) = off(), on()
        t_off, t_on = interleaved(call_off, call_on, reps)
        r_off, r_on = work / t_off, work / t_on
        rows.append({"what": label, "drones": n, f"off_{unit}": r_off, f"on_{unit}": r_on, "ratio": r_on / r_off,
                     "calls": reps})
        print(f"{label:<34} {n:>6} drones  off {r_off:10.3e}  on {r_on:10.3e} {unit}  on/off {r_on / r_off:.3f}",
              flush=True)

    sensor_on = sensor.replace_config(**ROBUST)
    multi_on = multi.replace_config(**ROBUST)
    for n in [] if camera_only else counts:
        pair("env sensor", n, lambda: env_call(sensor, n, steps), lambda: env_call(sensor_on, n, steps),
             "steps/s")
    for n in mm_counts:
        if not camera_only:
            pair(f"env multimodal {cam.height}x{cam.width}", n, lambda: env_call(multi, n, steps),
                 lambda: env_call(multi_on, n, steps), "steps/s")
        pair(f"camera {cam.height}x{cam.width} + grayscale", n, lambda: camera_call(sensor.world, cam, n),
             lambda: camera_call(sensor.world, cam, n, ROBUST["sensors"]), "rays/s")
        # Each depth model alone, to say which one the camera's cost is, and the range
        # noise's normal by erf_inv (the code before its table) in place of the table.
        depth = ROBUST["sensors"]
        for part in ("depth_noise", "depth_quantum", "dropout", "edge_dropout"):
            alone = S.SensorNoise(**{part: getattr(depth, part)})
            pair(f"camera, {part} alone", n, lambda: camera_call(sensor.world, cam, n),
                 lambda: camera_call(sensor.world, cam, n, alone), "rays/s")
            if part == "depth_noise":
                pair("camera, depth_noise alone, normal by erf_inv", n,
                     lambda: camera_call(sensor.world, cam, n),
                     lambda: camera_call(sensor.world, cam, n, alone, normal16=S.normal16_erf), "rays/s")
        pair("camera, every model, normal by erf_inv", n, lambda: camera_call(sensor.world, cam, n),
             lambda: camera_call(sensor.world, cam, n, depth, normal16=S.normal16_erf), "rays/s")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scene", default="scenes/env1.toml")
    ap.add_argument("--counts", type=int, nargs="*", help="sensor-env drone counts (default 256 .. 65536)")
    ap.add_argument("--mm-counts", type=int, nargs="*", help="multimodal-env drone counts (default 256 .. 4096)")
    ap.add_argument("--ray-counts", type=int, nargs="*", help="vmapped mjx.ray drone counts (default 256, 1024)")
    ap.add_argument("--steps", type=int, help="decisions per timed call (default 10)")
    ap.add_argument("--reps", type=int, help="timed calls (default 3; with --robust, of each side of a pair)")
    ap.add_argument("--robust", action="store_true",
                    help="time the env and the camera with dynamics randomisation and sensor models on against off")
    ap.add_argument("--camera-only", action="store_true", help="with --robust: the camera's rows alone")
    ap.add_argument("--memory", action="store_true",
                    help="multimodal counts: compile only and report XLA's memory plan (no run, no timing)")
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    name = f"{dev.platform}:{dev.device_kind}"
    if args.quick:
        counts, mm_counts, ray_counts, steps, reps, cam = [16], [8], [8], 2, 1, C.Camera(height=36, width=64)
    else:
        counts, mm_counts, ray_counts, steps, reps, cam = [256, 4096, 16384, 65536], [256, 1024, 4096], [256, 1024], 10, 3, C.Camera()
    steps = steps if args.steps is None else args.steps
    reps = reps if args.reps is None else args.reps
    counts = counts if args.counts is None else args.counts
    mm_counts = mm_counts if args.mm_counts is None else args.mm_counts
    ray_counts = ray_counts if args.ray_counts is None else args.ray_counts
    sensor = E.CorridorEnv(args.scene, E.EnvConfig(obs="sensor"))
    multi = E.CorridorEnv(sensor.world, E.EnvConfig(obs="multimodal", camera=cam))
    world = sensor.world
    fp = sensor.flight
    k = fp.substeps
    rows = []

    def attempt(label, fn, n, frames=False):
        try:
            r = fn()
            rows.append({"what": label, "drones": n, "frames_per_s" if frames else "steps_per_s": r})
            unit = "frames/s" if frames else f"decision steps/s  ({r * k:.3e} physics steps/s)"
            print(f"{label:<40} {n:>6} drones  {r:10.3e} {unit}", flush=True)
            return r
        except Exception as e:  # out of memory at the largest sizes: record and go on
            rows.append({"what": label, "drones": n, "error": f"{type(e).__name__}: {str(e)[:200]}"})
            print(f"{label:<40} {n:>6} drones  failed: {type(e).__name__}", flush=True)
            return None

    print(f"device {name}; scene {args.scene}; K = {k} substeps of {fp.sim_dt} s; integrator {fp.integrator}")
    if args.robust:
        rows = robust_rows(sensor, multi, counts, mm_counts, steps, reps, cam, args.camera_only)
        counts, mm_counts, ray_counts = [], [], []
    if args.memory:
        for n in mm_counts:
            try:
                plan = env_memory(multi, n, steps)
            except Exception as e:
                plan = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            rows.append({"what": f"memory plan, env multimodal {cam.height}x{cam.width}", "drones": n, **plan})
            print(f"memory plan {n:>7} drones: {json.dumps(plan)}", flush=True)
        counts, mm_counts, ray_counts = [], [], []
    for n in counts:
        attempt("env sensor", lambda: env_rate(sensor, n, steps, reps), n)
        attempt(f"bare mjx.step x{k} (contacts off, {fp.integrator})",
                lambda: bare_step_rate(world, world.physics_model, n, k, steps, reps, fp.integrator), n)
        attempt(f"bare mjx.step x{k} (contacts on, Euler)",
                lambda: bare_step_rate(world, world.mjx_model, n, k, steps, reps, "Euler"), n)
    for n in mm_counts:
        attempt(f"env multimodal {cam.height}x{cam.width}", lambda: env_rate(multi, n, steps, reps), n)
    for n in ray_counts:
        attempt(f"vmapped mjx.ray {cam.height}x{cam.width}", lambda: mjx_ray_rate(world, cam, n, reps), n, frames=True)
    out = os.environ.get("OUT")
    if out:
        pathlib.Path(out).mkdir(parents=True, exist_ok=True)
        pathlib.Path(out, "bench_env.json").write_text(json.dumps({"device": name, "substeps": k, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
