"""Flight throughput: jit(vmap(fly)) (physics + PID cascade, no rendering) against bare mjx.step.

For each drone count, in one run on one device:
  fly/RK4            jit(lax.scan over D decisions of vmap(fly)), FlightParams defaults (RK4)
  bare/RK4/free      lax.scan over D*K vmap(mjx.step), the same contacts-off physics model, RK4
  fly/Euler          fly with integrator="Euler"
  bare/Euler/free    bare mjx.step, contacts-off physics model, Euler
  bare/Euler/contact bare mjx.step on world.mjx_model (contacts on, Euler): DESIGN.md's baseline
all at the same sim_dt (K = decision_dt / sim_dt substeps a decision). Every number is
drone-physics-steps/s (drones x physics steps / wall time); the overhead of fly is the ratio
to bare mjx.step with the same model and integrator. The bare runs hold a constant hover
wrench in xfrc_applied (a drone that stays put; no NaN) and run the same loop nest as fly
(lax.scan over decisions of lax.scan over K steps). fly's cost includes its PID, motor lag,
wrench and the `mjx.kinematics` refresh after each decision.

    python bench/bench_flight.py                # GPU: 256, 4096, 16384, 65536 drones
    python bench/bench_flight.py --quick        # CPU smoke test at tiny sizes
    python bench/bench_flight.py --sizes 65536 --integrators RK4   # one slice (10 min limit)

Writes $OUT/bench_flight.json when OUT is set. Prints a table last.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jaxuav.sim._mjx import mjx  # noqa: E402  (without MJX's warp notice)

from jaxuav.sim import flight as F  # noqa: E402
from jaxuav.sim import scene  # noqa: E402


def timeit(fn, arg, reps):
    out = fn(arg)
    jax.block_until_ready(out)  # compile + warm-up
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn(arg)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / reps


def bench_fly(world, params, n, decisions, reps):
    layout = world.nominal
    start = jnp.asarray(world.corridor.start, jnp.float32)
    key = jax.random.PRNGKey(0)
    pos = start + 0.1 * jax.random.uniform(key, (n, 3), minval=-1.0, maxval=1.0)
    states = jax.jit(jax.vmap(lambda p: F.init_drone_state(world, layout, p, params=params)))(pos)
    cmds = 0.5 * jax.random.uniform(jax.random.PRNGKey(1), (decisions, n, 3), minval=-1.0, maxval=1.0)
    step = jax.vmap(lambda s, c: F.fly(world, layout, s, c, params))

    @jax.jit
    def roll(states):
        def body(s, c):
            return step(s, c), None
        s, _ = jax.lax.scan(body, states, cmds)
        return s

    dt = timeit(roll, states, reps)
    return n * decisions * params.substeps / dt


def bench_bare(world, model, params, n, decisions, reps):
    d0 = mjx.make_data(model)
    d0 = d0.replace(qpos=d0.qpos.at[0:3].set(jnp.asarray(world.corridor.start, jnp.float32)))
    hover = jnp.zeros(6, jnp.float32).at[2].set(params.airframe.mass * params.airframe.gravity)
    d0 = d0.replace(xfrc_applied=d0.xfrc_applied.at[world.drone_body].set(hover))
    ds = jax.vmap(lambda _: d0)(jnp.arange(n))
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    k = params.substeps

    @jax.jit
    def roll(ds):  # the same loop nest as fly: decisions x K substeps
        def inner(d, _):
            return step(model, d), None

        def outer(d, _):
            return jax.lax.scan(inner, d, None, length=k)[0], None

        d, _ = jax.lax.scan(outer, ds, None, length=decisions)
        return d

    dt = timeit(roll, ds, reps)
    return n * decisions * k / dt


def with_integrator(model, name, dt):
    return model.replace(opt=model.opt.replace(integrator=F.INTEGRATORS[name],
                                               timestep=jnp.asarray(dt, model.opt.timestep.dtype)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(scene.SCENES_DIR / "env1.toml"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 4096, 16384, 65536])
    ap.add_argument("--decisions", type=int, default=10, help="decision steps inside each timed jit")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke test")
    ap.add_argument("--integrators", nargs="+", default=["RK4", "Euler"], choices=["RK4", "Euler"],
                    help="fly and bare contacts-off runs for these integrators")
    ap.add_argument("--no-contact", action="store_true", help="skip bare mjx.step with contacts on")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.decisions, args.reps = [8, 64], 2, 1

    world = scene.load_world(args.scene)
    base = F.flight_params(world)
    k = base.substeps
    steps = args.decisions * k
    device = jax.devices()[0]
    dev = f"{device.platform}:{getattr(device, 'device_kind', str(device))}"
    print(f"device {dev}; jax {jax.__version__}; scene {world.scene.name}; sim_dt {base.sim_dt} s, "
          f"K = {k}, {args.decisions} decisions ({steps} physics steps) per timed call", flush=True)

    rows = []
    for n in args.sizes:
        row = {"drones": n}
        for integ in args.integrators:
            p = base.replace(integrator=integ)
            free = with_integrator(F.physics_model(world, world.nominal, p), integ, p.sim_dt)
            row[f"fly/{integ}"] = bench_fly(world, p, n, args.decisions, args.reps)
            print(f"  N={n:6d} fly/{integ:5s}          {row[f'fly/{integ}']:.3e} drone-steps/s", flush=True)
            row[f"bare/{integ}/free"] = bench_bare(world, free, p, n, args.decisions, args.reps)
            print(f"  N={n:6d} bare/{integ:5s}/free    {row[f'bare/{integ}/free']:.3e}", flush=True)
            row[f"overhead/{integ}"] = row[f"bare/{integ}/free"] / row[f"fly/{integ}"]
        if not args.no_contact:
            contact = with_integrator(world.mjx_model, "Euler", base.sim_dt)
            row["bare/Euler/contact"] = bench_bare(world, contact, base, n, args.decisions, args.reps)
            print(f"  N={n:6d} bare/Euler/contact {row['bare/Euler/contact']:.3e}", flush=True)
        for integ in args.integrators:
            row[f"fly_decisions_per_s/{integ}"] = row[f"fly/{integ}"] / k
        rows.append(row)

    result = {
        "device": dev, "jax": jax.__version__, "scene": world.scene.name, "sim_dt": base.sim_dt,
        "decision_dt": base.decision_dt, "substeps": k, "decisions_per_call": args.decisions,
        "units": "drone-physics-steps/s; overhead = bare / fly, same model and integrator",
        "rows": rows,
    }
    out = os.environ.get("OUT")
    if out:
        pathlib.Path(out).mkdir(parents=True, exist_ok=True)
        (pathlib.Path(out) / "bench_flight.json").write_text(json.dumps(result, indent=1))

    print(f"\nflight throughput on {dev} (drone-physics-steps/s; K = {k}; overhead = bare / fly, "
          "<= 1.25 is the target)")
    cols = []
    for integ in args.integrators:
        cols += [(f"fly/{integ}", f"fly/{integ}", "e"), (f"bare/{integ}", f"bare/{integ}/free", "e"),
                 (f"ovh {integ}", f"overhead/{integ}", "f"), (f"fly dec/s {integ}", f"fly_decisions_per_s/{integ}", "e")]
    if not args.no_contact:
        cols.append(("bare/Euler/contact", "bare/Euler/contact", "e"))
    widths = [max(len(h), 10) for h, _, _ in cols]
    print(f"{'drones':>7} " + " ".join(f"{h:>{w}}" for (h, _, _), w in zip(cols, widths)))
    for r in rows:
        cells = [(f"{r[key]:>{w}.3f}" if kind == "f" else f"{r[key]:>{w}.3e}") for (_, key, kind), w in zip(cols, widths)]
        print(f"{r['drones']:>7} " + " ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
