"""Depth camera throughput: the fused caster (`camera.render_depth`, and `render_gray`, its uint8
output fused in) against vmapped `mjx.ray` (`camera.render_depth_mjx`), same scene, same
drones, same run, with the static floor of the kernel and the fraction of it achieved.

    python bench/bench_camera.py                 # GPU: 144x256, 64/256/1024 drones, env1, env3
    python bench/bench_camera.py --quick         # CPU smoke run at tiny sizes

Prints a table (device name first) and writes $OUT/bench_camera.json when $OUT is set.
Floor: per-ray op counts come from the kernel's jaxpr (`camera.kernel_op_counts`); the
FMA-pipe instruction estimate adds DIV_FMA_PIPE instructions per fp32 division and
SQRT_FMA_PIPE per square root (their non-MUFU part on NVIDIA GPUs; an assumption, printed),
and the MUFU pipe (16 ops/clk/SM) is checked separately; peak = SMs x 128 fp32 lanes x clock.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxuav.sim import camera as C  # noqa: E402
from jaxuav.sim._mjx import mjx  # noqa: E402  (without MJX's warp notice)
from jaxuav.sim import scene  # noqa: E402

DIV_FMA_PIPE = 4  # div.full.f32: MUFU.RCP + ~4 FMA-pipe instructions (assumed)
SQRT_FMA_PIPE = 6  # sqrt.rn.f32: MUFU.RSQ + ~6 (assumed)
# Fallbacks when the device does not say: (SMs, max SM clock GHz, HBM TB/s)
KNOWN = {"H100": (132, 1.98, 3.35), "H200": (132, 1.98, 4.8), "A100": (108, 1.41, 2.0)}


def device_info():
    d = jax.devices()[0]
    info = {"platform": d.platform, "device_kind": d.device_kind, "n_devices": jax.device_count(),
            "jax": jax.__version__}
    if d.platform != "gpu":
        return info
    sms = getattr(d, "core_count", None)
    clock = None
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=clocks.max.sm,name", "--format=csv,noheader,nounits"],
                             capture_output=True, text=True, timeout=20).stdout.strip().splitlines()
        if out:
            clock = float(out[0].split(",")[0]) / 1000.0
            info["nvidia_smi_name"] = out[0].split(",", 1)[1].strip()
    except Exception:  # noqa: BLE001
        pass
    for k, (s, c, bw) in KNOWN.items():
        if k in d.device_kind:
            sms = sms or s
            clock = clock or c
            info["hbm_tb_s"] = bw
    if sms and clock:
        info.update(sms=int(sms), clock_ghz=clock, lane_ops_per_s=sms * 128 * clock * 1e9,
                    mufu_ops_per_s=sms * 16 * clock * 1e9, fp32_flops_per_s=sms * 256 * clock * 1e9)
    return info


def floor(world, cam, dev):
    c = C.kernel_op_counts(world.geom_types)
    fma_pipe = c["instr"] + DIV_FMA_PIPE * c["div"] + SQRT_FMA_PIPE * c["sqrt"]
    mufu = c["div"] + c["sqrt"]
    out = dict(c, fma_pipe_instr=fma_pipe, mufu=mufu, bytes_per_frame_depth=4 * cam.height * cam.width,
               bytes_per_frame_gray=cam.height * cam.width,
               params_per_drone=sum(C.params_per_geom(t) for t in world.geom_types))
    if "lane_ops_per_s" in dev:
        out["floor_rays_per_s"] = min(dev["lane_ops_per_s"] / fma_pipe, dev["mufu_ops_per_s"] / mufu)
        out["flop_floor_rays_per_s"] = dev["fp32_flops_per_s"] / c["flops"]
    return out


def timeit(f, args, min_time, min_reps, fallback=None):
    try:
        out = f(*args)
    except TypeError:  # a Compiled object that will not take the args: time the jitted function
        if fallback is None:
            raise
        f = fallback
        out = f(*args)
    jax.block_until_ready(out)  # warmup (compiled already)
    reps, total = 0, 0.0
    t0 = time.perf_counter()
    while reps < min_reps or total < min_time:
        n = max(1, min_reps if reps == 0 else reps)
        t = time.perf_counter()
        for _ in range(n):
            out = f(*args)
        jax.block_until_ready(out)
        total += time.perf_counter() - t
        reps += n
        if time.perf_counter() - t0 > 60 * min_time + 30:
            break
    return total / reps, out


def compile_stats(jitted, args, n):
    comp = jitted.lower(*args).compile()
    st = {"kernels": None, "mem_per_drone": None}
    try:
        txt = comp.as_text()
        entry = txt[txt.index("ENTRY"):]
        entry = entry[: entry.index("\n}")]
        free = ("parameter(", "constant(", "bitcast(", "get-tuple-element(", "tuple(", "opt-barrier(")
        st["kernels"] = sum(1 for ln in entry.splitlines()[1:]
                            if "=" in ln and not any(f in ln.split("=", 1)[1][:160] for f in free))
    except Exception:  # noqa: BLE001
        pass
    try:
        ma = comp.memory_analysis()
        tot = ma.temp_size_in_bytes + ma.output_size_in_bytes + ma.argument_size_in_bytes
        st.update(mem_per_drone=tot / n, temp_bytes=ma.temp_size_in_bytes, out_bytes=ma.output_size_in_bytes)
    except Exception:  # noqa: BLE001
        pass
    return comp, st


def ours_fn(world, cam, fn):
    """jit(vmap over drones); the layout is an argument (data, as in training), not a constant."""
    return jax.jit(jax.vmap(lambda lay, p, q: fn(world, lay, p, q, cam), in_axes=(None, 0, 0)))


def mjx_fn(world, cam, n, chunk):
    """jit(vmap over drones of mjx.ray vmapped over pixels); model and data are arguments."""
    one = jax.vmap(lambda lay, m, d, p, q: C.render_depth_mjx(world, lay, p, q, cam, mjx_model=m, mjx_data=d),
                   in_axes=(None, None, None, 0, 0))
    if not chunk or n <= chunk:
        return jax.jit(one)

    def chunked(lay, m, d, p, q):
        k = n // chunk
        out = jax.lax.map(lambda a: one(lay, m, d, *a), (p.reshape(k, chunk, 3), q.reshape(k, chunk, 4)))
        return out.reshape((n,) + out.shape[2:])
    return jax.jit(chunked)


def fmt(x, spec=".3g"):
    return "-" if x is None else format(x, spec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke run)")
    ap.add_argument("--scenes", nargs="+", default=None)
    ap.add_argument("--drones", nargs="+", type=int, default=None)
    ap.add_argument("--res", default=None, help="HxW, default 144x256 (18x32 with --quick)")
    ap.add_argument("--min-time", type=float, default=None, help="seconds timed per config")
    ap.add_argument("--no-mjx", action="store_true")
    ap.add_argument("--mjx-chunk", type=int, default=256,
                    help="if vmapped mjx.ray runs out of memory, retry as lax.map over chunks of this many drones")
    args = ap.parse_args(argv)
    quick = args.quick
    scenes = args.scenes or ["env1", "env3"]
    drones = args.drones or ([4, 16] if quick else [64, 256, 1024])
    H, W = (int(v) for v in (args.res or ("18x32" if quick else "144x256")).lower().split("x"))
    min_time = args.min_time if args.min_time is not None else (0.05 if quick else 1.0)
    min_reps = 2 if quick else 5
    cam = C.Camera(H, W)

    dev = device_info()
    res = {"device": dev, "camera": {"height": H, "width": W, "fov_deg": cam.fov_deg,
                                     "max_range": cam.max_range},
           "assumptions": {"div_fma_pipe": DIV_FMA_PIPE, "sqrt_fma_pipe": SQRT_FMA_PIPE}, "rows": [],
           "floor": {}}
    print(f"device: {dev.get('nvidia_smi_name', dev['device_kind'])} ({dev['platform']}, "
          f"{dev['n_devices']} device(s)), jax {jax.__version__}", flush=True)

    for name in scenes:
        w = scene.load_world(scene.scene_path(name))
        lay = w.nominal
        fl = floor(w, cam, dev)
        res["floor"][name] = fl
        print(f"{name}: {w.num_geoms} static geoms; per ray {fl['ops']} ops = {fl['flops']} flops "
              f"({fl['fma']} FMA, {fl['div']} div, {fl['sqrt']} sqrt), ~{fl['fma_pipe_instr']} FMA-pipe "
              f"instr; {fl['params_per_drone']} params/drone; floor "
              f"{fmt(fl.get('floor_rays_per_s'))} rays/s", flush=True)
        mjx_data = mjx.make_data(w.mjx_model)
        nmax = max(drones)
        pos_all, quat_all = C.sample_poses(w, lay, nmax, seed=0)
        for n in drones:
            row = {"scene": name, "drones": n, "H": H, "W": W}
            P = jnp.asarray(pos_all[:n], jnp.float32)
            Q = jnp.asarray(quat_all[:n], jnp.float32)
            rays = n * H * W
            ours = None
            for key, fn in (("depth", C.render_depth), ("gray", C.render_gray)):
                try:
                    f = ours_fn(w, cam, fn)
                    a = (lay, P, Q)
                    t = time.perf_counter()
                    comp, st = compile_stats(f, a, n)
                    row[f"{key}_compile_s"] = time.perf_counter() - t
                    dt, out = timeit(comp, a, min_time, min_reps, f)
                    row[f"{key}_s"] = dt
                    row[f"{key}_fps"] = n / dt
                    row[f"{key}_rays_per_s"] = rays / dt
                    row[f"{key}_kernels"] = st["kernels"]
                    row[f"{key}_mem_per_drone"] = st["mem_per_drone"]
                    if key == "depth":
                        ours = np.asarray(out)
                        row["nan"] = int(np.isnan(ours).sum())
                        if "floor_rays_per_s" in fl:
                            row["floor_fraction"] = row["depth_rays_per_s"] / fl["floor_rays_per_s"]
                            row["flop_fraction"] = row["depth_rays_per_s"] * fl["flops"] / dev["fp32_flops_per_s"]
                except Exception as e:  # noqa: BLE001
                    traceback.print_exc()
                    row[f"{key}_error"] = f"{type(e).__name__}: {str(e)[:200]}"
            if not args.no_mjx:
                for chunk in (None, args.mjx_chunk):
                    if chunk is not None and (not chunk or n <= chunk or n % chunk):
                        break
                    try:
                        f = mjx_fn(w, cam, n, chunk)
                        a = (lay, w.mjx_model, mjx_data, P, Q)
                        t = time.perf_counter()
                        comp, st = compile_stats(f, a, n)
                        row["mjx_compile_s"] = time.perf_counter() - t
                        dt, out = timeit(comp, a, min_time, min_reps, f)
                        row.update(mjx_s=dt, mjx_fps=n / dt, mjx_rays_per_s=rays / dt,
                                   mjx_mem_per_drone=st["mem_per_drone"], mjx_kernels=st["kernels"],
                                   mjx_chunk=chunk)
                        row.pop("mjx_error", None)
                        if ours is not None:
                            diff = np.abs(np.asarray(out) - ours)
                            row["vs_mjx_max_abs_diff"] = float(diff.max())
                            row["vs_mjx_frac_within_1mm"] = float((diff <= 1e-3).mean())
                        if "depth_rays_per_s" in row:
                            row["speedup"] = row["depth_rays_per_s"] / row["mjx_rays_per_s"]
                        break
                    except Exception as e:  # noqa: BLE001
                        print(f"mjx.ray {name} N={n} chunk={chunk}: {type(e).__name__}: {str(e)[:300]}",
                              flush=True)
                        row["mjx_error"] = f"{type(e).__name__}: {str(e)[:200]}"
            res["rows"].append(row)
            print("  " + json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}),
                  flush=True)

    out_dir = os.environ.get("OUT")
    if out_dir:
        pathlib.Path(out_dir).mkdir(parents=True, exist_ok=True)
        with open(os.path.join(out_dir, "bench_camera.json"), "w") as fh:
            json.dump(res, fh, indent=1)

    print()
    print(f"depth camera {H}x{W}, device {dev.get('nvidia_smi_name', dev['device_kind'])}"
          + (f" ({dev['sms']} SMs @ {dev['clock_ghz']:.2f} GHz)" if "sms" in dev else ""))
    hdr = (f"{'scene':6} {'N':>5} | {'ours fps':>9} {'rays/s':>9} {'gray fps':>9} | {'mjx fps':>9} "
           f"{'rays/s':>9} | {'x mjx':>6} | {'floor%':>6} {'flop%':>6} | {'MB/drone':>8} {'mjx MB':>8} "
           f"| {'kern':>4} {'maxdiff':>8}")
    print(hdr)
    print("-" * len(hdr))
    for r in res["rows"]:
        mb = lambda v: None if v is None else v / 2**20  # noqa: E731
        print(f"{r['scene']:6} {r['drones']:>5} | {fmt(r.get('depth_fps')):>9} {fmt(r.get('depth_rays_per_s')):>9} "
              f"{fmt(r.get('gray_fps')):>9} | {fmt(r.get('mjx_fps')):>9} {fmt(r.get('mjx_rays_per_s')):>9} | "
              f"{fmt(r.get('speedup'), '.1f'):>6} | "
              f"{fmt(None if r.get('floor_fraction') is None else 100 * r['floor_fraction'], '.0f'):>6} "
              f"{fmt(None if r.get('flop_fraction') is None else 100 * r['flop_fraction'], '.0f'):>6} | "
              f"{fmt(mb(r.get('depth_mem_per_drone')), '.3f'):>8} {fmt(mb(r.get('mjx_mem_per_drone')), '.2f'):>8} | "
              f"{fmt(r.get('depth_kernels'), 'd'):>4} {fmt(r.get('vs_mjx_max_abs_diff'), '.1e'):>8}"
              + (" mjx chunked" if r.get("mjx_chunk") else "") + (" ERR" if any(k.endswith("_error") for k in r) else ""))
    for name, fl in res["floor"].items():
        print(f"floor {name}: {fl['ops']} ops/ray ({fl['flops']} flops, {fl['div']} div, {fl['sqrt']} sqrt) "
              f"~{fl['fma_pipe_instr']} FMA-pipe instr/ray -> {fmt(fl.get('floor_rays_per_s'))} rays/s "
              f"(FLOP floor {fmt(fl.get('flop_floor_rays_per_s'))}); output {fl['bytes_per_frame_depth']} B/frame "
              f"depth, {fl['bytes_per_frame_gray']} B/frame gray")
    return res


if __name__ == "__main__":
    main()
