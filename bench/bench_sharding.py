"""The training chunk split over 1, 2, 4, 8 devices: env steps/s, updates/s and the efficiency.

    python bench/bench_sharding.py                              # gpu and gpu_images, every device count
    python bench/bench_sharding.py --agents sensor --devices 1 2 4 --chunks 5
    python bench/bench_sharding.py --baseline-ref c1d2922       # one device: this code against that commit's
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu python bench/bench_sharding.py --quick
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu python bench/bench_sharding.py --quick --baseline-ref HEAD~4

Agents: `sensor` is the gpu preset (GTrXL-SAC, 1,024 drones, batch 512 x 4 updates a step),
`camera` the gpu_images preset (256 drones, 144 x 256 images, batch 32 x 4). For each agent
and device count N (those of `--devices` that the host has, default 1, 2, 4, 8), two runs:

    weak     N times the preset's drones, replay and batch: each device steps, stores and
             learns from what one device does in the preset (efficiency t_1 / t_N)
    strong   the preset as it is, split N ways (efficiency t_1 / (N t_N))

where t is one training chunk's seconds (`run_chunk`, `iters_per_chunk` iterations of acting,
env steps, replay writes and `grad_updates_per_step` updates each). Each run builds the
trainer with `make_train(cfg, devices=N)`, runs a first chunk (compile, and the replay filled
past `random_steps = 0`'s first window so that every timed step updates), then times
`--chunks` chunks, each to `block_until_ready`, and reports their median: env steps/s =
iterations x drones / t, updates/s = iterations x updates a step / t (one update is one
gradient step on the whole batch, whatever N), and windows/s = updates/s x batch.

`--baseline-ref REF` measures one device only: the code of this checkout (its sharded program
on a mesh of one device) against the code of commit REF, checked out into a temporary git
worktree and run by this same script in a subprocess with that tree first on PYTHONPATH
(`--measure`). The two alternate, `--rounds` times each, so drift of the card's clock hits
both alike; the ratio of their medians shows whether one device's speed is unchanged.

Prints the card (`device_kind`, and nvidia-smi's name on a GPU) and writes every row to
`--json PATH` (under $OUT when set and PATH is relative).
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
# The jaxuav tree measured: this checkout, or for `--baseline-ref`'s subprocess the older commit's.
CODE = pathlib.Path(os.environ.get("JAXUAV_BENCH_CODE", ROOT))
if str(CODE) not in sys.path:
    sys.path.insert(0, str(CODE))

import jax  # noqa: E402

from jaxuav.training import config as C  # noqa: E402
from jaxuav.training import program as T  # noqa: E402

PRESETS = {"sensor": "gpu", "camera": "gpu_images"}

# Every timed step updates: no random phase (the first chunk fills the replay past a window).
COMMON = ["random_steps=0", "eval_every=1000000"]

# --quick: the two agents at tiny sizes, for a CPU smoke run.
QUICK = {
    "sensor": ["num_drones=8", "replay_size=512", "sac.batch_size=8", "sac.window=4", "sac.n_step=2",
               "sac.grad_updates_per_step=1", "net.gtrxl.d_model=16", "net.gtrxl.num_layers=1",
               "iters_per_chunk=8", "env.max_steps=20", "eval_episodes=2"],
    "camera": ["num_drones=4", "replay_size=256", "sac.batch_size=4", "sac.window=4",
               "sac.grad_updates_per_step=1", "net.gtrxl.d_model=16", "net.gtrxl.num_layers=1",
               "env.camera.height=36", "env.camera.width=36", "iters_per_chunk=4", "env.max_steps=20",
               "eval_episodes=2"],
}


def card() -> str:
    d = jax.devices()[0]
    name = d.device_kind
    if d.platform == "gpu":
        try:
            out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                                 text=True, timeout=20).stdout.strip().splitlines()
            name = out[0] if out else name
        except (OSError, subprocess.SubprocessError):
            pass
    return f"{name} ({d.platform}, {jax.device_count()} visible)"


def config(agent: str, quick: bool, devices: int, weak: bool, extra: list[str]):
    cfg = C.override(C.preset(PRESETS[agent]), COMMON + (QUICK[agent] if quick else []) + extra)
    if weak and devices > 1:
        cfg = C.override(cfg, [f"num_drones={cfg.num_drones * devices}", f"replay_size={cfg.replay_size * devices}",
                               f"sac.batch_size={cfg.sac.batch_size * devices}"])
    return cfg


def measure(cfg, devices: int, chunks: int) -> dict:
    """One trainer's chunk, timed. `devices` is passed where `make_train` takes it (a commit
    before sharding has no such argument and runs on JAX's default device)."""
    kw = {"devices": devices} if "devices" in inspect.signature(T.make_train).parameters else {}
    tr = T.make_train(cfg, **kw)
    t0 = time.perf_counter()
    ts = tr.init(jax.random.PRNGKey(0))
    ts, m = tr.run_chunk(ts)  # compile, and the replay past its first window
    jax.block_until_ready(ts)
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(chunks):
        t = time.perf_counter()
        ts, m = tr.run_chunk(ts)
        jax.block_until_ready((ts, m))
        times.append(time.perf_counter() - t)
    t = statistics.median(times)
    iters, g = cfg.iters_per_chunk, cfg.sac.grad_updates_per_step
    return {"drones": cfg.num_drones, "batch": cfg.sac.batch_size, "devices": devices, "chunk_s": t,
            "chunk_s_all": times, "first_chunk_s": first_s, "env_steps_per_s": iters * cfg.num_drones / t,
            "updates_per_s": iters * g / t, "windows_per_s": iters * g * cfg.sac.batch_size / t,
            "learning_fraction": float(m["chunk/learning_fraction"])}


def scaling(args) -> list[dict]:
    counts = [n for n in args.devices if n <= jax.device_count()]
    rows = []
    for agent in args.agents:
        for mode in ("weak", "strong"):
            base = None
            for n in counts:
                cfg = config(agent, args.quick, n, mode == "weak", args.set)
                if cfg.num_drones % n:
                    print(f"{agent} {mode} x{n}: {cfg.num_drones} drones do not divide over {n} devices; skipped")
                    continue
                r = {"agent": agent, "mode": mode, **measure(cfg, n, args.chunks)}
                base = base or r
                ratio = base["chunk_s"] / r["chunk_s"]
                r["efficiency"] = ratio if mode == "weak" else ratio * base["devices"] / n
                rows.append(r)
                print(f"{agent:6} {mode:6} x{n}: {r['drones']:5} drones, batch {r['batch']:4}: "
                      f"{r['env_steps_per_s']:10,.0f} env steps/s {r['updates_per_s']:8,.1f} updates/s "
                      f"{r['windows_per_s']:10,.0f} windows/s  chunk {r['chunk_s']:.3f} s  "
                      f"efficiency {r['efficiency']:.2f}  (learning {r['learning_fraction']:.2f}, "
                      f"first chunk {r['first_chunk_s']:.1f} s)", flush=True)
    return rows


def baseline(args) -> list[dict]:
    """This checkout against commit `args.baseline_ref` on one device, alternating."""
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="jaxuav-baseline-"))
    given = pathlib.Path(args.baseline_ref).is_dir()  # that code's tree itself, where no git repository is
    tree = pathlib.Path(args.baseline_ref).absolute() if given else tmp / "tree"
    if not given:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), args.baseline_ref],
                       check=True, capture_output=True)
    rows = []
    try:
        for agent in args.agents:
            got = {"this": [], args.baseline_ref: []}
            for _ in range(args.rounds):
                for name, path in (("this", ROOT), (args.baseline_ref, tree)):
                    out = tmp / "row.json"
                    env = {**os.environ, "JAXUAV_BENCH_CODE": str(path)}
                    cmd = [sys.executable, __file__, "--measure", str(out), "--agents", agent, "--chunks",
                           str(args.chunks), *(["--quick"] if args.quick else []),
                           *[x for s in args.set for x in ("--set", s)]]
                    subprocess.run(cmd, env=env, check=True)
                    r = json.loads(out.read_text())
                    got[name].append(r)
                    print(f"{agent:6} {name:>12}: {r['env_steps_per_s']:10,.0f} env steps/s "
                          f"{r['updates_per_s']:8,.1f} updates/s  chunk {r['chunk_s']:.4f} s", flush=True)
            this = statistics.median(r["chunk_s"] for r in got["this"])
            then = statistics.median(r["chunk_s"] for r in got[args.baseline_ref])
            rows.append({"agent": agent, "mode": "baseline", "ref": args.baseline_ref, "this_chunk_s": this,
                         "ref_chunk_s": then, "speed_ratio": then / this, "runs": got})
            print(f"{agent:6} one device: this code runs at {then / this:.3f}x the speed of {args.baseline_ref} "
                  f"(median chunk {this:.4f} s against {then:.4f} s over {args.rounds} rounds)", flush=True)
    finally:
        if not given:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    ap.add_argument("--devices", nargs="+", type=int, default=[1, 2, 4, 8])
    ap.add_argument("--chunks", type=int, default=5, help="timed chunks per run (their median)")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke run)")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", help="any config field, as train.py's")
    ap.add_argument("--baseline-ref", default=None, metavar="REF",
                    help="one device: this code against commit REF's (a temporary git worktree), or "
                         "against the jaxuav tree in directory REF")
    ap.add_argument("--rounds", type=int, default=3, help="with --baseline-ref: alternating runs of each")
    ap.add_argument("--json", default=None, help="write the rows here (under $OUT when set and relative)")
    ap.add_argument("--measure", default=None, help=argparse.SUPPRESS)  # one run on one device, for --baseline-ref
    args = ap.parse_args(argv)
    if args.measure:
        (agent,) = args.agents
        pathlib.Path(args.measure).write_text(json.dumps(measure(config(agent, args.quick, 1, False, args.set), 1,
                                                                 args.chunks)))
        return 0
    print(f"card: {card()}, jax {jax.__version__}", flush=True)
    rows = baseline(args) if args.baseline_ref else scaling(args)
    path = args.json or (f"bench_sharding{'_baseline' if args.baseline_ref else ''}.json" if os.environ.get("OUT") else None)
    if path:
        p = pathlib.Path(path)
        if not p.is_absolute() and os.environ.get("OUT"):
            p = pathlib.Path(os.environ["OUT"]) / p
        p.write_text(json.dumps({"card": card(), "jax": jax.__version__, "rows": rows}, indent=1))
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
