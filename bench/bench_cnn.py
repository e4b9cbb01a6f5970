"""Where the CNN's time goes: each layer of Table 1, forward and forward + backward, against its floor.

    python bench/bench_cnn.py                       # GPU: 256 and 4096 images of 144 x 256
    python bench/bench_cnn.py --quick               # CPU smoke run (tiny sizes)

bench_networks.py puts the multimodal actor's forward + backward at 64x its TF32 FLOP floor on
an H100 (docs/results.md, "Networks at the paper's batch"). This splits the CNN (paper Table 1:
conv 3x3 + ELU, max-pool 4 or 3 with stride 2, VALID) into its layers and times, for each, on
the input shape that layer sees:

    conv           the 3x3 convolution alone (`lax.conv_general_dilated`, NHWC as the network runs it)
    conv_patches   the same as a matmul over 3x3 patches (im2col; `networks.patch_conv`, the
                   network's `net.cnn_conv='patches'`), its backward a matmul and slice gradients
    conv_nchw      the same in NCHW layout, transposed in and out
    layer          conv + ELU + pool (`networks.max_pool`), as the network runs it (one jit)
    pool           the pool alone on the conv output: `reduce_window` (flax `nn.max_pool`), whose
                   gradient is XLA's `select_and_scatter` (the baseline of pool_slices)
    pool_slices    the same pool as `networks.max_pool`, a max over strided slices, rows then
                   columns (the same values; its gradient is elementwise selects, no scatter)

each as "fwd" and "fwd+bwd" (gradients of sum(out * g) for a fixed random g, with respect to
the input and, for convolutions, the kernel). Then the whole CNN (`networks.CNN`, all at once)
for comparison with the sum of its layers.

Floor columns: FLOPs of the convolution (2 N Ho Wo Cout 9 Cin forward, twice that for the two
backward convolutions), and the bytes that must cross memory at least once: forward reads
the input and writes the output; forward + backward also reads g and the input again and
writes the input's gradient. The achieved GB/s against the card's (3.35 TB/s on an H100
SXM) says whether a stage is bound by memory; TFLOP/s against about 495 dense TF32 whether
by arithmetic.

Writes $OUT/bench_cnn.json when $OUT is set; rows print as they finish.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from bench_networks import time_compiled  # noqa: E402  (bench/ is the script's directory)
from jaxuav.agents import networks as N  # noqa: E402


def pool_window(x, window: int, stride: int):
    return nn.max_pool(x, (window, window), strides=(stride, stride), padding="VALID")


def conv(x, kernel):
    return jax.lax.conv_general_dilated(x, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def conv_patches(x, kernel):
    """The same convolution as `networks.patch_conv` runs it (`net.cnn_conv='patches'`): one matmul
    over the 3 x 3 shifted slices (im2col), [N Ho Wo, 9 Cin] @ [9 Cin, Cout], so that its
    backward is a matmul and slice gradients instead of cuDNN's data and filter gradients,
    which can be slow at a few channels on large maps."""
    return N.patch_conv(x, kernel, (1, 1), "VALID")


def conv_nchw(x, kernel):
    """The same convolution in NCHW / OIHW layout, transposed in and out, to see whether the
    layout XLA gives the NHWC one costs time."""
    y = jax.lax.conv_general_dilated(jnp.transpose(x, (0, 3, 1, 2)), jnp.transpose(kernel, (3, 2, 0, 1)), (1, 1),
                                     "VALID", dimension_numbers=("NCHW", "OIHW", "NCHW"))
    return jnp.transpose(y, (0, 2, 3, 1))


def check_convs(tolerance: float = 1e-2):
    """The conv variants agree with `conv` in values and gradients on a small random case (to
    TF32's precision on a GPU); a variant that does not is a bug, not a timing."""
    k_x, k_k, k_g = jax.random.split(jax.random.PRNGKey(0), 3)
    x, kernel = jax.random.normal(k_x, (2, 9, 11, 3)), jax.random.normal(k_k, (3, 3, 3, 5))
    y = conv(x, kernel)
    g = jax.random.normal(k_g, y.shape)
    ref = (y,) + _fwd_bwd(conv, 2)(g, x, kernel)
    for f in (conv_patches, conv_nchw):
        got = (f(x, kernel),) + _fwd_bwd(f, 2)(g, x, kernel)
        for what, a, b in zip(("output", "input gradient", "kernel gradient"), got, ref):
            err = float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))
            if not err <= tolerance:
                raise AssertionError(f"{f.__name__}: {what} differs from conv's by {err:.2e} (relative)")


def _time(fn, args, warmup, iters):
    return time_compiled(jax.jit(fn), args, warmup, iters)


def _fwd_bwd(f, n_diff):
    """Gradient of sum(f(*diff, *rest) * g) with respect to the first n_diff arguments."""
    def run(g, *args):
        return jax.grad(lambda *d: jnp.sum(f(*d, *args[n_diff:]) * g), argnums=tuple(range(n_diff)))(*args[:n_diff])
    return run


def layer_cases(n, height, width, dtype, key):
    """(name, layer index, fwd fn, args, n_diff, floor dict) for every stage of every layer."""
    cases = []
    h, w, c_in = height, width, 1
    for index, (c_out, pool) in enumerate(N.CNN_LAYERS):
        k_x, k_k, key = jax.random.split(key, 3)
        x = jax.random.normal(k_x, (n, h, w, c_in), dtype)
        kernel = (jax.random.normal(k_k, (3, 3, c_in, c_out), jnp.float32) / (3.0 * c_in ** 0.5)).astype(dtype)
        ho, wo = h - 2, w - 2
        size = jnp.dtype(dtype).itemsize
        conv_in, conv_out = n * h * w * c_in * size, n * ho * wo * c_out * size
        flop = 2 * n * ho * wo * c_out * 9 * c_in
        conv_floor = dict(gflop=flop / 1e9, fwd_gb=(conv_in + conv_out) / 1e9, bwd_gb=(3 * conv_in + 2 * conv_out) / 1e9)
        for name, fn in (("conv", conv), ("conv_patches", conv_patches), ("conv_nchw", conv_nchw)):
            cases.append((name, index, fn, (x, kernel), 2, (x.shape, (ho, wo, c_out)), conv_floor))
        if pool is None:
            out_bytes = conv_out
            layer = lambda x, k: jax.nn.elu(conv(x, k))  # noqa: E731
            ph, pw = ho, wo
        else:
            ph, pw = (ho - pool) // N._POOL_STRIDE + 1, (wo - pool) // N._POOL_STRIDE + 1
            out_bytes = n * ph * pw * c_out * size
            layer = functools.partial(lambda x, k, p: N.max_pool(jax.nn.elu(conv(x, k)), p), p=pool)
            y = jax.random.normal(key, (n, ho, wo, c_out), dtype)
            pool_floor = dict(fwd_gb=(conv_out + out_bytes) / 1e9, bwd_gb=(3 * conv_out + 2 * out_bytes) / 1e9)
            cases.append(("pool", index, functools.partial(pool_window, window=pool, stride=N._POOL_STRIDE),
                          (y,), 1, (y.shape, (ph, pw, c_out)), pool_floor))
            cases.append(("pool_slices", index, functools.partial(N.max_pool, window=pool),
                          (y,), 1, (y.shape, (ph, pw, c_out)), pool_floor))
        cases.append(("layer", index, layer, (x, kernel), 2, (x.shape, (ph, pw, c_out)),
                      dict(gflop=flop / 1e9, fwd_gb=(conv_in + out_bytes) / 1e9,
                           bwd_gb=(3 * conv_in + 2 * out_bytes) / 1e9)))
        h, w, c_in = ph, pw, c_out
    return cases


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke test)")
    ap.add_argument("--images", type=int, nargs="+", default=[256, 4096],
                    help="images per call (256: one step of the chunked CNN at batch 256; 4096: 256 x 16 at once)")
    ap.add_argument("--height", type=int, default=144)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--dtypes", default="float32")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    args = ap.parse_args(argv)
    if args.quick:
        args.images, args.iters, args.warmup = [2], 2, 1
        args.height = args.width = N.CNN_MIN_SIDE
    dev = jax.devices()[0]
    header = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__,
              "image_hw": [args.height, args.width], "iters": args.iters}
    print(f"device {header['device']}  image {args.height}x{args.width}  ({args.iters} timed iters)")
    check_convs()
    print(f"{'images':>6} {'dtype':8} {'layer':>5} {'stage':12} {'pass':8} {'median ms':>10} {'GB floor':>9} "
          f"{'GB/s':>8} {'GFLOP':>8} {'TFLOP/s':>8}", flush=True)
    rows = []
    out_dir = os.environ.get("OUT")

    def emit(row):
        rows.append(row)
        if "error" in row:
            print(f"{row['images']:>6} {row['dtype']:8} {row['layer']:>5} {row['stage']:12} {row['pass']:8} "
                  f"ERROR {row['error'][:80]}", flush=True)
        else:
            print(f"{row['images']:>6} {row['dtype']:8} {row['layer']:>5} {row['stage']:12} {row['pass']:8} "
                  f"{row['median_ms']:10.3f} {row['gb_floor']:9.3f} {row['gb_per_s']:8.0f} "
                  f"{row.get('gflop', float('nan')):8.1f} {row.get('tflop_per_s', float('nan')):8.2f}", flush=True)
        if out_dir:
            pathlib.Path(out_dir).mkdir(parents=True, exist_ok=True)
            pathlib.Path(out_dir, "bench_cnn.json").write_text(json.dumps({"header": header, "rows": rows}, indent=1))

    for dtype_name in args.dtypes.split(","):
        dtype = jnp.dtype(dtype_name)
        for n in args.images:
            key = jax.random.PRNGKey(0)
            for stage, index, fn, inputs, n_diff, (in_shape, out_hwc), floor in layer_cases(
                    n, args.height, args.width, dtype, key):
                g = jax.random.normal(jax.random.PRNGKey(index + 1), (n,) + out_hwc, dtype)
                for pass_name, f, f_args, gb in (("fwd", fn, inputs, floor["fwd_gb"]),
                                                 ("fwd+bwd", _fwd_bwd(fn, n_diff), (g,) + inputs, floor["bwd_gb"])):
                    row = {"images": n, "dtype": dtype_name, "layer": index, "stage": stage, "pass": pass_name,
                           "input": list(in_shape), "gb_floor": gb}
                    try:
                        row.update(_time(f, f_args, args.warmup, args.iters))
                        row["gb_per_s"] = gb / (row["min_ms"] * 1e-3)
                        if "gflop" in floor:
                            gflop = floor["gflop"] * (1 if pass_name == "fwd" else 3)
                            row["gflop"] = gflop
                            row["tflop_per_s"] = gflop / row["min_ms"]
                    except Exception as error:  # out of memory at 4096: record, go on
                        row["error"] = f"{type(error).__name__}: {error}"[:300]
                    emit(row)
            config = N.NetworkSpec(net=N.NetworkConfig(arch="gtrxl", dtype=dtype_name, cnn_chunk=0),
                                   image_hw=(args.height, args.width))
            cnn = N.CNN(config)
            image = jax.random.randint(key, (n, args.height, args.width), 0, 256, jnp.int32).astype(jnp.uint8)
            params = jax.jit(cnn.init)(key, image[:1])
            for pass_name, f, f_args in (
                    ("fwd", lambda p, x: cnn.apply(p, x), (params, image)),
                    ("fwd+bwd", lambda p, x: jax.grad(lambda q: jnp.sum(cnn.apply(q, x) ** 2))(p), (params, image))):
                row = {"images": n, "dtype": dtype_name, "layer": "all", "stage": "networks.CNN", "pass": pass_name,
                       "gb_floor": float("nan")}
                try:
                    row.update(_time(f, f_args, args.warmup, args.iters))
                    row["gb_per_s"] = float("nan")
                except Exception as error:
                    row["error"] = f"{type(error).__name__}: {error}"[:300]
                emit(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
