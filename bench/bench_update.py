"""Where one training update of the camera (multimodal) agent goes: its pieces timed apart, against their floors.

    pip install -e ".[cuda]"
    python bench/bench_update.py --json update.json                # gpu_images preset, on the GPU
    python bench/bench_update.py --set net.cnn_chunk=0             # any config field, as train.py's --set
    python bench/bench_update.py --set net.actor_reads_critic_cnn=true --reps 50
    JAX_PLATFORMS=cpu python bench/bench_update.py --quick         # tiny sizes, a CPU smoke run

`--quick` is the camera agent at tiny sizes (`--preset cpu_gtrxl`, 2 drones, batch 2 x window 4,
128 x 128 images, d_model 16, one layer, the CNN all at once) and leaves out train_iteration,
whose compile is the longest; `--quick --pieces train_iteration` runs that one.

Builds the training program of a preset (`make_train`, default `gpu_images`: 256 drones,
batch 32 windows of 16 + 1 records, 144 x 256 images, one CNN shared by the twin critics),
fills its replay with made-up records (the costs do not depend on the values), and then
times, each as its own jitted function (warmed up, then `--reps` runs with
`block_until_ready`; median and min):

    replay_sample             `replay.sample` of one batch: B windows of L records (the gather)
    cnn_fwd, cnn_fwd_bwd      the CNN over the batch's B x L images, vmapped over the windows as
                              the losses run it (so `net.cnn_chunk` images per window a step),
                              and the grad of the sum of its features w.r.t. its parameters
    critic_loss_fwd[_bwd]     the twin critics' loss (eqs. 12-13) over the batch, as
                              `make_sac`'s update batches `sac.critic_loss`; then its value and
                              gradient w.r.t. the critics
    actor_loss_fwd[_bwd]      the actor loss (eq. 14), likewise, against the same critics
    gtrxl_fwd[_bwd]           one GTrXL (window path) on precomputed tokens [B, L, d_model]:
                              forward, and grad w.r.t. its parameters and the tokens
    gtrxl_twin_2stream_fwd_bwd  the twins' GTrXLs, two-stream path ([B, 2L] tokens each), as
                              the critics run them for the target and the actor loss
    sac_update                one whole update: `make_sac`'s `update` on one sampled batch
    env_step                  one vectorised env step: vmap of the trainer's env step over
                              the drones (physics substeps and the camera)
    train_iteration           one whole training iteration: `run_chunk` of a program built with
                              iters_per_chunk = 1 (act, env step, replay write and
                              `sac.grad_updates_per_step` updates)

For every piece, XLA's own counts from `jit(f).lower(*args).compile()`: `cost_analysis()`
FLOPs and bytes accessed, and `memory_analysis()` temporaries. XLA counts the body of a loop
once whatever its trip count, so where the config runs the CNN as a loop over chunks of images
(`net.cnn_chunk` > 0; or the GTrXL's layers as a scan) the same piece is also compiled, not
run, with the CNN all at once and the layers unrolled, and its counts are the ones the floor
uses (marked * in the table). Counts of a program that still holds loops (the env step's
physics substeps, the iteration's updates) are one trip each, a lower bound (marked ~).

Floor: the longer of FLOPs / the card's peak FLOP rate and bytes / its memory bandwidth (the
`bound` column says which): the time no implementation of that much arithmetic and memory
traffic could beat on that card. FLOPs count at the dense TF32 tensor-core rate for float32
networks (what JAX lets XLA use for float32 matmuls and convolutions on these cards; the
plain float32 rate's floor is in the JSON too) and at the dense bfloat16 rate for
`net.dtype=bfloat16`. "x floor" is the measured min time over that floor: 1 would be the
card's limit; the larger it is, the more of the piece's time is overhead (launches,
layouts, small kernels, loops). Peaks come from a table keyed by `device_kind` (H100 SXM,
H100 PCIe, H200, datasheet figures); on another device only the counts are printed.

Writes the rows and the run's metadata to `--json PATH` (under $OUT when $OUT is set and PATH
is relative), or to $OUT/bench_update.json when only $OUT is set; rows print as they finish.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import re
import statistics
import sys
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxuav.agents import networks as N  # noqa: E402
from jaxuav.agents import sac as S  # noqa: E402
from jaxuav.encoder import cache as encoder_cache  # noqa: E402
from jaxuav.training import config as C  # noqa: E402
from jaxuav.training import program as T  # noqa: E402
from jaxuav.training import replay as R  # noqa: E402

# device_kind substring -> (float32 non-tensor, TF32 dense, bfloat16 dense TFLOP/s; TB/s). First match wins.
PEAKS = (
    ("H100 PCIe", (51.0, 378.0, 756.0, 2.0)),
    ("H100", (67.0, 495.0, 989.0, 3.35)),  # SXM
    ("H200", (67.0, 495.0, 989.0, 4.8)),
)

# What --quick sets over `--preset cpu_gtrxl`: the camera agent at tiny sizes, with gpu_images' shared
# CNN. The CNN runs all at once (cnn_chunk 0), so that no piece needs a twin compiled for its
# counts (half the compiles); `--quick --set net.cnn_chunk=1` checks the twins as well.
QUICK = ["env.obs=multimodal", f"env.camera.height={N.CNN_MIN_SIDE}", f"env.camera.width={N.CNN_MIN_SIDE}",
         "num_drones=2", "sac.batch_size=2", "sac.window=4", "sac.n_step=1", "sac.grad_updates_per_step=1",
         "net.gtrxl.d_model=16", "net.gtrxl.num_layers=1", "net.share_critic_cnn=true", "replay_size=64",
         "env.max_steps=20", "eval_episodes=2", "net.cnn_chunk=0"]

PIECES = ("replay_sample", "cnn_fwd", "cnn_fwd_bwd", "critic_loss_fwd", "critic_loss_fwd_bwd", "actor_loss_fwd",
          "actor_loss_fwd_bwd", "gtrxl_fwd", "gtrxl_fwd_bwd", "gtrxl_twin_2stream_fwd_bwd", "sac_update", "env_step",
          "train_iteration")

# Fields the timed program needs whatever the preset says; they shape neither the update nor the env step.
TIMING = ["iters_per_chunk=1", "random_steps=0"]


def peaks_for(kind: str):
    for name, peaks in PEAKS:
        if name in kind:
            return name, peaks
    return None, None


def _find_cnn(tree):
    """The CNN's variables inside a network's parameters: the first 'cnn' subtree."""
    if not isinstance(tree, dict):
        return None
    for k, v in tree.items():
        if k == "cnn":
            return v if "params" in v else {"params": v}
        found = _find_cnn(v)
        if found is not None:
            return found
    return None


def _position_weights(last, burn_in: int):
    """[B] weights turning the windows' own means into one mean over all fitted positions, as
    sac.py's update weighs them (its helper is private; this is the same arithmetic)."""
    fitted = (last == 0) & (jnp.arange(last.shape[1])[None, :] >= burn_in)
    n = jnp.sum(fitted, axis=1).astype(jnp.float32)
    return n / jnp.maximum(jnp.sum(n), 1.0)


def make_pieces(nets, sac_cfg, v_max, length: int):
    """name -> the piece as a function of arrays (what main passes each), built from the
    public functions of networks.py and sac.py the way `make_sac`'s update puts them together."""
    spec = nets.config
    n_step, burn_in = sac_cfg.n_step, sac_cfg.burn_in

    def critic_loss(critic, target, actor, log_alpha, batch, key):
        # make_sac's batched_critic_loss: vmap of sac.critic_loss over the windows (actor
        # window + sampled next actions, target two-stream, online critic window, n-step
        # targets), weighted by each window's share of the fitted positions.
        keys = jax.random.split(key, jax.tree.leaves(batch)[0].shape[0])
        losses, aux = jax.vmap(
            lambda w, k: S.critic_loss(nets, sac_cfg, v_max, critic, target, actor, log_alpha, w, k))(batch, keys)
        w = _position_weights(batch["last"][:, :S.critic_positions(length, n_step)], burn_in)
        return jnp.sum(w * losses), jax.tree.map(lambda x: jnp.sum(w * x), aux)

    def actor_loss(actor, critic, log_alpha, batch, key):
        # make_sac's batched_actor_loss: vmap of sac.actor_loss (actor window, sampled actions,
        # the critics' two-stream Q), weighted likewise.
        keys = jax.random.split(key, jax.tree.leaves(batch)[0].shape[0])
        losses, logp = jax.vmap(
            lambda w, k: S.actor_loss(nets, v_max, actor, critic, log_alpha, w, k, burn_in, n_step))(batch, keys)
        w = _position_weights(batch["last"][:, :S.actor_positions(length, n_step)], burn_in)
        return jnp.sum(w * losses), jnp.sum(w * logp)

    pieces = {
        "critic_loss_fwd": lambda sac, batch, key: critic_loss(
            sac.critic, sac.target, sac.actor, sac.log_alpha, batch, key),
        # The gradient w.r.t. the critics only, as the update takes it (the actor's forward
        # stays: it samples the target's next actions).
        "critic_loss_fwd_bwd": lambda sac, batch, key: jax.value_and_grad(critic_loss, has_aux=True)(
            sac.critic, sac.target, sac.actor, sac.log_alpha, batch, key),
        "actor_loss_fwd": lambda sac, batch, key: actor_loss(sac.actor, sac.critic, sac.log_alpha, batch, key),
        # The gradient w.r.t. the actor only; the critics' CNN runs forward only (no parameter
        # of the actor reaches it) and their GTrXLs backward w.r.t. the policy-action tokens.
        "actor_loss_fwd_bwd": lambda sac, batch, key: jax.value_and_grad(actor_loss, has_aux=True)(
            sac.actor, sac.critic, sac.log_alpha, batch, key),
    }
    if spec.multimodal:
        cnn = N.CNN(spec)

        def features(params, images):
            # Under vmap over windows, as inside the losses: each window's L images run in
            # steps of cnn_chunk, all B windows side by side in each step.
            return jax.vmap(lambda x: cnn.apply(params, x))(images)

        pieces["cnn_fwd"] = lambda params, images: features(params, images)
        pieces["cnn_fwd_bwd"] = lambda params, images: jax.value_and_grad(
            lambda p: jnp.sum(features(p, images).astype(jnp.float32)))(params)
    if spec.net.arch == "gtrxl":
        core = spec.gtrxl()
        window = jax.vmap(lambda p, x, f: core.apply(p, x, f), in_axes=(None, 0, 0))
        pieces["gtrxl_fwd"] = lambda params, tokens, first, twin: window(params, tokens, first)
        # Grad w.r.t. the parameters and the tokens: in the update the tokens come from the
        # encoders, so the backward runs through every layer into them.
        pieces["gtrxl_fwd_bwd"] = lambda params, tokens, first, twin: jax.grad(
            lambda p, x: jnp.sum(window(p, x, first)), argnums=(0, 1))(params, tokens)

        def twin_two_stream(twin, tokens, first):
            # Both twins (parameters with a leading axis of 2) over every window, context and
            # query streams as one 2L-token sequence each (gtrxl.GTrXL.two_stream).
            def one(p, x, f):
                return core.apply(p, x, x[::-1], f, method="two_stream")
            per_twin = jax.vmap(lambda p: jax.vmap(lambda x, f: one(p, x, f))(tokens, first))
            ctx, query = per_twin(twin)
            return jnp.sum(ctx) + jnp.sum(query)

        pieces["gtrxl_twin_2stream_fwd_bwd"] = lambda params, tokens, first, twin: jax.grad(
            twin_two_stream, argnums=(0, 1))(twin, tokens, first)
    return pieces


def xla_counts(compiled) -> dict:
    """XLA's cost and memory analyses of a compiled program (None where it gives none), and
    how many while loops its optimised HLO still holds (their bodies are counted once)."""
    out = {"flops": None, "bytes": None, "temp_bytes": None, "loops": None}
    try:
        cost = compiled.cost_analysis()
    except Exception:  # a backend without a cost model must not lose the timing
        cost = None
    if isinstance(cost, (list, tuple)):  # older JAX: one dict per program
        cost = cost[0] if cost else None
    if cost:
        flops, nbytes = cost.get("flops"), cost.get("bytes accessed")
        out["flops"] = float(flops) if flops is not None and flops >= 0 else None
        out["bytes"] = float(nbytes) if nbytes is not None and nbytes >= 0 else None
    try:
        mem = compiled.memory_analysis()
        out["temp_bytes"] = int(mem.temp_size_in_bytes) if mem is not None else None
    except Exception:
        pass
    try:
        out["loops"] = sum(1 for line in compiled.as_text().splitlines() if _counted_loop(line))
    except Exception:
        pass
    return out


_WHILE = re.compile(r"=\s*\((?P<types>[^=]*?)\)\s+while\(")


def _counted_loop(line: str) -> bool:
    """A while loop of the optimised HLO that does real work: not the rolled rounds of the
    threefry PRNG (JAX rolls them into a loop on the CPU), whose carry is 32-bit integers only."""
    m = _WHILE.search(re.sub(r"/\*.*?\*/", "", line))  # tuples of over 5 carry /*index=5*/ comments
    if m is None:
        return False
    types = re.findall(r"([a-z]+[0-9]*)\[", m.group("types"))
    return not all(t in ("u32", "s32") for t in types)


def synthetic_replay(buf: R.Replay, key, v_max) -> R.Replay:
    """The replay full (every row written) of made-up records: the pieces' costs do not depend
    on the values, and filling it by flying would take the whole program's compile first.
    Images vary by drone and row (a random frame per drone, shifted by the row), episode starts
    and ends about one record in twenty."""
    cap = buf.capacity
    keys = iter(jax.random.split(key, len(jax.tree.leaves(buf.data))))

    def fill(path, x):
        k = next(keys)
        name = getattr(path[-1], "key", "")
        if x.dtype == jnp.uint8:
            base = jax.random.bits(k, x.shape[1:], jnp.uint8).astype(jnp.int32)
            row = (37 * jnp.arange(cap, dtype=jnp.int32)).reshape((cap,) + (1,) * (x.ndim - 1))
            return ((base[None] + row) % 256).astype(jnp.uint8)
        if x.dtype == jnp.bool_:
            return jax.random.bernoulli(k, 0.05, x.shape)
        if name in ("terminated", "truncated"):
            return jax.random.bernoulli(k, 0.05, x.shape).astype(x.dtype)
        if name == "action":
            return jax.random.uniform(k, x.shape, x.dtype, -v_max, v_max)
        return (0.5 * jax.random.normal(k, x.shape)).astype(x.dtype)

    data = jax.tree_util.tree_map_with_path(fill, buf.data)
    return buf.replace(data=data, ptr=jnp.int32(0), size=jnp.int32(cap))


def time_runs(call, warmup: int, reps: int) -> dict:
    for _ in range(warmup):
        jax.block_until_ready(call())
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    return {"median_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times)}


def add_floor(row: dict, peaks, dtype: str) -> None:
    """Floor columns from the counts the row's floor uses (the whole twin's where there is one)."""
    whole = row.get("whole")
    src = whole if whole and whole.get("flops") is not None else row["xla"]
    row["floor_counts"] = "whole" if src is whole else "compiled"
    row["gflop"] = src["flops"] / 1e9 if src.get("flops") is not None else None
    row["gb"] = src["bytes"] / 1e9 if src.get("bytes") is not None else None
    row["loops_in_counts"] = src.get("loops")
    if peaks is None or row["gflop"] is None or row["gb"] is None:
        return
    fp32, tf32, bf16, tb_s = peaks
    tensor = bf16 if dtype == "bfloat16" else tf32
    row["flop_floor_ms"] = row["gflop"] / tensor  # GFLOP / (TFLOP/s) = ms
    row["flop_floor_fp32_ms"] = row["gflop"] / fp32
    row["memory_floor_ms"] = row["gb"] / tb_s  # GB / (TB/s) = ms
    row["floor_ms"] = max(row["flop_floor_ms"], row["memory_floor_ms"])
    row["bound"] = "flop" if row["flop_floor_ms"] >= row["memory_floor_ms"] else "mem"
    if "min_ms" in row and row["floor_ms"] > 0:
        row["x_floor"] = row["min_ms"] / row["floor_ms"]


COLUMNS = (f"{'piece':27s} {'ms median':>10s} {'ms min':>9s} {'GFLOP':>10s} {'GB':>9s} {'temp MiB':>9s} "
           f"{'floor ms':>9s} {'x floor':>8s} {'bound':>5s}")


def format_row(row: dict) -> str:
    if "error" in row:
        return f"{row['piece']:27s} ERROR {row['error'][:90]}"

    def num(v, fmt):
        return format(v, fmt) if v is not None else "-"

    mark = "*" if row.get("floor_counts") == "whole" else " "
    if row.get("loops_in_counts"):
        mark = "~"
    temp = row["xla"].get("temp_bytes")
    return (f"{row['piece']:27s} {row['median_ms']:10.3f} {row['min_ms']:9.3f} "
            f"{num(row.get('gflop'), '9.3f'):>9s}{mark} {num(row.get('gb'), '9.4f'):>9s} "
            f"{num(temp / 2**20 if temp is not None else None, '9.1f'):>9s} "
            f"{num(row.get('floor_ms'), '9.3f'):>9s} {num(row.get('x_floor'), '8.1f'):>8s} "
            f"{row.get('bound', '-'):>5s}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="gpu_images", help="config preset (training.config.PRESETS)")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                    help="override any config field, as train.py's --set (e.g. net.cnn_chunk=0)")
    ap.add_argument("--reps", type=int, default=20, help="timed runs of each piece")
    ap.add_argument("--warmup", type=int, default=3, help="untimed runs of each piece first")
    ap.add_argument("--pieces", default="", help=f"comma-separated subset of: {', '.join(PIECES)} (default all; "
                    "with --quick all but train_iteration)")
    ap.add_argument("--no-whole", action="store_true",
                    help="skip compiling the CNN-all-at-once twins (their counts are the floors of looped pieces)")
    ap.add_argument("--json", default=None, metavar="PATH", help="write the rows and metadata here")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke run): --preset cpu_gtrxl and "
                    + " ".join(QUICK))
    args = ap.parse_args(argv)
    preset = "cpu_gtrxl" if args.quick else args.preset
    overrides = (QUICK if args.quick else []) + list(args.set)
    if args.quick:
        args.reps, args.warmup = min(args.reps, 2), 0
    cfg = encoder_cache.resolve(C.override(C.preset(preset), overrides + TIMING))  # encoder=auto: the cache's
    sizes = C.derive(cfg)
    batch_size, length = cfg.sac.batch_size, sizes.sequence_length

    dev = jax.devices()[0]
    card, peaks = peaks_for(dev.device_kind)
    meta = {
        "device": f"{dev.platform}:{dev.device_kind}", "device_kind": dev.device_kind, "jax": jax.__version__,
        "python": platform.python_version(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "preset": preset, "overrides": overrides, "timing_overrides": TIMING,
        "peaks": {"card": card, "fp32_tflop_s": peaks[0], "tf32_tflop_s": peaks[1], "bf16_tflop_s": peaks[2],
                  "tb_s": peaks[3]} if peaks else None,
        "num_drones": cfg.num_drones, "batch": batch_size, "sequence_length": length,
        "obs": cfg.env.obs, "image_hw": list(sizes.network.image_hw) if sizes.network.image_hw else None,
        "arch": cfg.net.arch, "d_model": cfg.net.gtrxl.d_model, "num_layers": cfg.net.gtrxl.num_layers,
        "dtype": cfg.net.dtype, "cnn_chunk": cfg.net.cnn_chunk, "cnn_conv": cfg.net.cnn_conv,
        "share_critic_cnn": cfg.net.share_critic_cnn, "actor_reads_critic_cnn": cfg.net.actor_reads_critic_cnn,
        "grad_updates_per_step": cfg.sac.grad_updates_per_step, "reps": args.reps, "warmup": args.warmup,
    }
    print(f"device {dev.device_kind} ({dev.platform}{', peaks of ' + card if card else ', no peak table: counts only'})"
          f"  jax {jax.__version__}  preset {preset}  overrides {' '.join(overrides) or '-'}", flush=True)
    image = f"{sizes.network.image_hw[0]}x{sizes.network.image_hw[1]} images" if sizes.network.image_hw else "no images"
    print(f"{cfg.num_drones} drones, batch {batch_size} windows x {length} records, {image}, {cfg.net.arch} "
          f"d_model {cfg.net.gtrxl.d_model} x {cfg.net.gtrxl.num_layers} layers, {cfg.net.dtype}, "
          f"cnn_chunk {cfg.net.cnn_chunk}, share_critic_cnn {cfg.net.share_critic_cnn}; "
          f"{args.reps} timed runs after {args.warmup}; timed program {' '.join(TIMING)}", flush=True)

    json_path = None
    out_dir = os.environ.get("OUT")
    if args.json:
        json_path = pathlib.Path(args.json)
        if out_dir and not json_path.is_absolute():
            json_path = pathlib.Path(out_dir) / json_path
    elif out_dir:
        json_path = pathlib.Path(out_dir) / "bench_update.json"
    rows = []

    def emit(row):
        rows.append(row)
        print(format_row(row), flush=True)
        if json_path:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))

    if args.pieces:
        wanted = set(args.pieces.split(","))
        if wanted - set(PIECES):
            ap.error(f"--pieces: unknown {', '.join(sorted(wanted - set(PIECES)))} (known: {', '.join(PIECES)})")
    else:
        # --quick leaves out the whole iteration: its compile (env, acting and update in one
        # program) alone took 92 s on a busy 2-core CPU. `--quick --pieces train_iteration` runs it.
        wanted = set(PIECES) - {"train_iteration"} if args.quick else None

    def want(name):
        return wanted is None or name in wanted

    # --- the program, its state, and a full replay ----------------------------------------
    start = t0 = time.perf_counter()
    tr = T.make_train(cfg)
    t1 = time.perf_counter()
    ts = jax.block_until_ready(tr.init(jax.random.PRNGKey(cfg.seed)))
    t2 = time.perf_counter()
    ts = ts.replace(replay=jax.jit(lambda buf, k: synthetic_replay(buf, k, tr.v_max), donate_argnums=0)(
        ts.replay, jax.random.PRNGKey(cfg.seed + 1)))
    jax.block_until_ready(ts)
    meta.update(make_train_s=t1 - t0, init_s=t2 - t1, replay_fill_s=time.perf_counter() - t2)
    print(f"make_train {meta['make_train_s']:.1f} s, init {meta['init_s']:.1f} s (compile included), "
          f"replay fill {meta['replay_fill_s']:.1f} s", flush=True)

    nets = tr.nets
    whole_spec = dataclasses.replace(sizes.network, net=dataclasses.replace(
        cfg.net, cnn_chunk=0, gtrxl=dataclasses.replace(cfg.net.gtrxl, scan_layers=False)))
    # Which pieces loop where the twin does not: the CNN over a window's images in steps of
    # cnn_chunk, the GTrXL's layers as a scan. Only those pieces get a twin compiled.
    cnn_loops = sizes.network.multimodal and 0 < cfg.net.cnn_chunk < length
    layer_loops = cfg.net.arch == "gtrxl" and cfg.net.gtrxl.scan_layers
    twin_of = {"cnn": cnn_loops, "gtrxl": layer_loops, "loss": cnn_loops or layer_loops}
    if args.no_whole:
        twin_of = dict.fromkeys(twin_of, False)
    pieces = make_pieces(nets, cfg.sac, tr.v_max, length)
    whole_nets = N.make_networks(whole_spec) if any(twin_of.values()) else None
    whole_pieces = make_pieces(whole_nets, cfg.sac, tr.v_max, length) if whole_nets else {}
    _, update = S.make_sac(nets, cfg.sac, sizes.network.action_dim, tr.v_max)  # the trainer's update, rebuilt
    whole_update = (S.make_sac(whole_nets, cfg.sac, sizes.network.action_dim, tr.v_max)[1]
                    if twin_of["loss"] else None)

    def twin(name):
        kind = "cnn" if name.startswith("cnn") else "gtrxl" if name.startswith("gtrxl") else "loss"
        return whole_pieces.get(name) if twin_of[kind] else None

    def measure(name, fn, fn_args, whole_fn=None, note=None):
        if not want(name):
            return None
        row = {"piece": name}
        if note:
            row["note"] = note
        try:
            t = time.perf_counter()
            compiled = jax.jit(fn).lower(*fn_args).compile()
            row["compile_s"] = time.perf_counter() - t
            row["xla"] = xla_counts(compiled)
            if whole_fn is not None:
                # Compiled only, never run: its memory plan may be more than the card holds.
                t = time.perf_counter()
                row["whole"] = xla_counts(jax.jit(whole_fn).lower(*fn_args).compile())
                row["whole_compile_s"] = time.perf_counter() - t
            row.update(time_runs(lambda: compiled(*fn_args), args.warmup, args.reps))
            add_floor(row, peaks, cfg.net.dtype)
        except Exception as error:  # an OOM in one piece should not lose the others
            row["error"] = f"{type(error).__name__}: {error}"[:500]
            traceback.print_exc()
        emit(row)
        return row

    key = jax.random.PRNGKey(1)
    print(COLUMNS, flush=True)
    # 1. The replay gather: B windows of L records from the [capacity, drones, ...] columns.
    measure("replay_sample", lambda buf, k: R.sample(buf, k, batch_size, length), (ts.replay, key))
    batch = jax.block_until_ready(jax.jit(lambda buf, k: R.sample(buf, k, batch_size, length))(ts.replay, key))

    # 2. The CNN over every image of the batch: the critics' shared CNN where there is one,
    # else the actor's (same layers; with share_critic_cnn off each twin holds one more).
    if sizes.network.multimodal:
        cnn_params = ts.sac.critic["cnn"] if cfg.net.share_critic_cnn else _find_cnn(ts.sac.actor)
        images = batch["obs"]["image"]
        for name in ("cnn_fwd", "cnn_fwd_bwd"):
            measure(name, pieces[name], (cnn_params, images), twin(name))

    # 3-4. The losses: critic (target work included) and actor, forward and value + gradient.
    for name in ("critic_loss_fwd", "critic_loss_fwd_bwd", "actor_loss_fwd", "actor_loss_fwd_bwd"):
        measure(name, pieces[name], (ts.sac, batch, key), twin(name))

    # 5. The GTrXL alone, on tokens as the encoders would give them.
    if cfg.net.arch == "gtrxl":
        core = sizes.network.gtrxl()
        k_tok, k_init = jax.random.split(jax.random.PRNGKey(2))
        tokens = jax.random.normal(k_tok, (batch_size, length, cfg.net.gtrxl.d_model), jnp.float32)
        first = batch["first"]
        core_params = jax.jit(core.init)(k_init, tokens[0], first[0])
        twin_params = jax.jit(jax.vmap(lambda k: core.init(k, tokens[0], first[0])))(
            jax.random.split(k_init, N.NUM_CRITICS))
        for name in ("gtrxl_fwd", "gtrxl_fwd_bwd", "gtrxl_twin_2stream_fwd_bwd"):
            measure(name, pieces[name], (core_params, tokens, first, twin_params), twin(name))

    # 6. One whole SAC update: both losses' values and gradients, three optax steps, the soft
    # target update and the metrics.
    measure("sac_update", update, (ts.sac, batch, key), whole_update)
    del batch

    # 7. For scale: one vectorised env step, and one whole training iteration.
    action = jax.random.uniform(jax.random.PRNGKey(3), (cfg.num_drones, sizes.network.action_dim),
                                minval=-tr.v_max, maxval=tr.v_max)
    measure("env_step", jax.vmap(tr.env.step), (ts.env, action))
    if want("train_iteration"):
        row = {"piece": "train_iteration",
               "note": f"run_chunk at iters_per_chunk=1: act, env step, replay write, "
                       f"{cfg.sac.grad_updates_per_step} updates"}
        try:
            t = time.perf_counter()
            chunk = tr.run_chunk.lower(ts).compile()  # donates the state: each call takes the last one's
            row["compile_s"] = time.perf_counter() - t
            row["xla"] = xla_counts(chunk)
            state = {"ts": ts}
            learned = []

            def one():
                state["ts"], out = chunk(state["ts"])
                learned.append(out["chunk/learning_fraction"])
                return state["ts"]

            row.update(time_runs(one, args.warmup, args.reps))
            # 1: every timed iteration learned (random_steps 0, a full replay).
            row["learning_fraction"] = float(jnp.mean(jnp.stack(learned)))
            add_floor(row, peaks, cfg.net.dtype)
        except Exception as error:
            row["error"] = f"{type(error).__name__}: {error}"[:500]
            traceback.print_exc()
        emit(row)

    print("* counts of the same piece compiled with the CNN all at once (net.cnn_chunk=0, layers unrolled): "
          "XLA counts a loop's body once", flush=True)
    print("~ counts of a program that still loops (physics substeps, the updates of an iteration): "
          "one trip a loop, a lower bound", flush=True)
    if peaks is None:
        print(f"no peak figures for {dev.device_kind!r}: counts only, no floors", flush=True)
    meta["total_s"] = time.perf_counter() - start
    print(f"{meta['total_s']:.0f} s in all", flush=True)
    if json_path:
        json_path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
        print(f"wrote {json_path}", flush=True)
    return rows


if __name__ == "__main__":
    main()
