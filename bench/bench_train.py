"""Training throughput and learning speed, with brax's SAC as the baseline in the same run.

    python bench/bench_train.py pendulum           # ours vs brax SAC on brax inverted_pendulum
    python bench/bench_train.py corridor --agent gtrxl --obs sensor --minutes 4 --seeds 0
    python bench/bench_train.py corridor --agent mlp --seeds 0 1 2 --parallel   # 3 processes, one card
    python bench/bench_train.py pendulum --quick   # CPU smoke run

pendulum: brax 0.14.2 `sac.train` and our trainer on the same brax env (backend mjx,
episode length 1000), 256 envs, batch 256, 8 gradient updates per env step, replay 1M,
8192 random steps, lr 6e-4, gamma 0.99, MLP 256 x 2 for both. brax calls
`jax.device_put_replicated`, removed in jax 0.10; a shim restores it for the baseline.
Throughput is env steps/s after the first evaluation (compile excluded) for both; returns
are deterministic-policy eval returns at the same env steps.

corridor: our trainer on a corridor scene until `--minutes` of wall-clock or 90% eval
success; reports wall-clock and env steps to 90% (compile included, as a user waits it), and
the time spent in init and in compiling the chunk and the evaluation apart. With $OUT set,
each seed's final deterministic policy then flies 16 episodes more, drawn to
traj_<agent>_<obs>_seed<s>.png (with .npz), so that a stalled run shows where it stops.
Writes $OUT/bench_train_pendulum.json or bench_train_corridor_<agent>_<obs>_<preset>_<drones>.json
when $OUT is set ('default' where the preset or the drone count is left to the defaults).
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
import numpy as np  # noqa: E402

from jaxuav.encoder import cache as encoder_cache  # noqa: E402
from jaxuav.training import config as C  # noqa: E402
from jaxuav.training import program as T  # noqa: E402


def _shim():
    try:
        jax.device_put_replicated  # noqa: B018
    except AttributeError:
        def dpr(x, devices):
            return jax.tree.map(lambda a: jax.pmap(lambda _: a, devices=devices)(np.arange(len(devices))), x)
        jax.device_put_replicated = dpr


def brax_pendulum(steps, envs, grad, quick):
    _shim()
    from brax import envs as benvs
    from brax.training.agents.sac import train as sac

    env = benvs.get_environment("inverted_pendulum", backend="mjx")
    times, marks, returns = [time.perf_counter()], [], []

    def progress(n, metrics):
        times.append(time.perf_counter())
        marks.append(int(n))
        returns.append(float(metrics.get("eval/episode_reward", np.nan)))
        print(f"  brax  {n:>8} steps  {times[-1] - times[0]:7.1f}s  eval return {returns[-1]:.1f}", flush=True)

    sac.train(environment=env, num_timesteps=steps, num_evals=4, episode_length=1000, num_envs=envs,
              batch_size=256 if not quick else 32, grad_updates_per_step=grad, max_replay_size=1_000_000,
              min_replay_size=8192 if not quick else 256, learning_rate=6e-4, discounting=0.99, seed=0,
              progress_fn=progress)
    sps = (marks[-1] - marks[0]) / (times[-1] - times[1]) if len(marks) >= 2 else float("nan")
    return {"env_steps_per_s": sps, "evals": list(zip(marks, returns)), "total_s": times[-1] - times[0]}


def ours_pendulum(steps, envs, grad, quick):
    from brax import envs as benvs
    from brax.envs.wrappers.training import EpisodeWrapper

    env = EpisodeWrapper(benvs.get_environment("inverted_pendulum", backend="mjx"), episode_length=1000, action_repeat=1)
    chunk = 50 if not quick else 5
    cfg = C.preset("gpu", num_drones=envs, total_steps=steps, random_steps=8192 if not quick else 256,
                   replay_size=1_000_000 if not quick else 10_000, iters_per_chunk=chunk, eval_every=10**9,
                   eval_episodes=16, env=dict(max_steps=1000, spread_starts=0.0),
                   net=dict(arch="mlp", mlp_hidden=256),
                   sac=dict(batch_size=256 if not quick else 32, grad_updates_per_step=grad, learning_rate=6e-4,
                            gamma=0.99, max_grad_norm=0.0, reward_scale=1.0, n_step=1))  # brax's one-step target
    tr = T.make_train(cfg, env)
    t0 = time.perf_counter()
    ts = tr.init(jax.random.PRNGKey(0))
    n_chunks = tr.sizes.chunks
    evals, marks, times = [], [], []
    eval_at = {max(1, n_chunks * (i + 1) // 4) - 1 for i in range(4)}
    for c in range(n_chunks):
        ts, m = tr.run_chunk(ts)
        if c in eval_at:
            # As for brax: wall clock between evaluations, evaluation included.
            e = jax.device_get(tr.evaluate(ts.sac.actor, jax.random.PRNGKey(c)))
            times.append(time.perf_counter())
            marks.append(int(ts.env_steps))
            evals.append(float(e["eval/return"]))
            print(f"  ours  {marks[-1]:>8} steps  {times[-1] - t0:7.1f}s  eval return {evals[-1]:.1f}"
                  f"  critic {float(m['train/critic_loss']):.3f}", flush=True)
    sps = (marks[-1] - marks[0]) / (times[-1] - times[0]) if len(marks) >= 2 else float("nan")
    return {"env_steps_per_s": sps, "evals": list(zip(marks, evals)), "total_s": time.perf_counter() - t0}


def corridor(agent, obs, minutes, seed, scene, drones, image_hw, preset=None, assignments=()):
    cnn = C.asks_for_cnn(list(assignments))  # as train.py chooses
    preset = preset or C.default_preset(jax.default_backend(), obs, agent, end_to_end=cnn)
    sizes = {} if drones is None else {"num_drones": drones}
    height, width = image_hw
    cfg = C.preset(preset, net=dict(arch=agent), env=dict(obs=obs, camera=dict(height=height, width=width)),
                   seed=seed, scene=scene, total_steps=10**9, eval_episodes=64, **sizes)
    cfg = encoder_cache.resolve(C.override(cfg, list(assignments)))  # encoder=auto: the cache's, as train.py's runs
    print(f"  config: {C.to_dict(cfg)}", flush=True)
    tr = T.make_train(cfg)
    t0 = time.perf_counter()
    ts = tr.init(jax.random.PRNGKey(seed))
    jax.block_until_ready(ts)
    init_s = time.perf_counter() - t0
    # Compiled ahead of the first chunk so that compile time is reported apart from training
    # (both count towards the wall-clock, as a user waits for both).
    run_chunk = tr.run_chunk.lower(ts).compile()
    evaluate = tr.evaluate.lower(ts.sac.actor, jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - t0 - init_s
    print(f"  init {init_s:.1f} s (compile included), run_chunk + evaluate compile {compile_s:.1f} s", flush=True)
    history = []
    reached = None
    first_chunk_s = None
    c = 0
    while time.perf_counter() - t0 < minutes * 60:
        ts, m = run_chunk(ts)
        c += 1
        if first_chunk_s is None:
            jax.block_until_ready(ts.env_steps)
            first_chunk_s = time.perf_counter() - t0
            steps_at_first = int(ts.env_steps)
        if c % cfg.eval_every == 0:
            jax.block_until_ready(ts.env_steps)
            t_eval = time.perf_counter()
            e = jax.device_get(evaluate(ts.sac.actor, jax.random.PRNGKey(10_000 + c)))
            wall = time.perf_counter() - t0
            row = {"wall_s": round(wall, 1), "env_steps": int(ts.env_steps),
                   "steps_per_s_after_first_chunk": round((int(ts.env_steps) - steps_at_first)
                                                          / max(wall - first_chunk_s, 1e-9)),
                   "eval_s": round(time.perf_counter() - t_eval, 3), "eval_decisions": int(e["eval/decisions"]),
                   "eval_success": float(e["eval/success_rate"]), "eval_obstacles": float(e["eval/obstacles_passed"]),
                   "eval_collision": float(e["eval/collision"]),
                   "train_success": float(m["episode/success"]), "train_obstacles": float(m["episode/obstacles_passed"]),
                   "critic_loss": float(m["train/critic_loss"]), "alpha": float(m["train/alpha"]),
                   "q": float(m["train/q"])}
            history.append(row)
            print(f"  {cfg.net.arch}/{cfg.env.obs} seed {seed}: {row}", flush=True)
            if reached is None and row["eval_success"] >= 0.9:
                reached = row
                break
    return {"agent": cfg.net.arch, "obs": cfg.env.obs, "seed": seed, "drones": cfg.num_drones, "config": C.to_dict(cfg),
            "init_s": init_s, "compile_s": compile_s, "first_chunk_s": first_chunk_s, "reached_90": reached, "history": history,
            "final": history[-1] if history else None,
            "final_policy": _final_rollout(cfg, tr, ts.sac.actor, f"{cfg.net.arch}_{cfg.env.obs}_seed{seed}")}


def _final_rollout(cfg, tr, actor, tag, episodes: int = 16):
    """Where the final deterministic policy flies (after the timed run, so not in its
    wall-clock): with $OUT set, `traj_<tag>.png` (the corridor from above and the side with
    the episodes' paths) and `traj_<tag>.npz` (eval.py's trajectories.npz fields), so that a
    run that stalls shows where; returns eval.py's summary of those episodes, with the
    summary of 4 x `episodes` more from starts drawn along the corridor (eval.py
    --spread-starts 1) under 'spread_starts': where it fails from past the obstacle it stalls at."""
    out = os.environ.get("OUT")
    if not out:
        return None
    from jaxuav.agents.policy import deterministic_policy
    from jaxuav.evaluation import plots, report

    pathlib.Path(out).mkdir(parents=True, exist_ok=True)
    env = T.make_env(cfg)
    policy = deterministic_policy(tr.nets, actor, env.action_limit)
    rec = report.fly(env, policy, jax.random.PRNGKey(7), episodes)
    paths = report.trajectories(rec)["pos"]
    plots.corridor_figure(env.world, trajectories=list(paths), path=pathlib.Path(out, f"traj_{tag}.png"),
                          title=f"{tag}: final policy, {episodes} episodes")
    np.savez_compressed(pathlib.Path(out, f"traj_{tag}.npz"), **report.npz_arrays(tag, rec))
    summary = report.summarize(rec, env)
    print(f"  final policy {tag}: {summary['success_rate']:.2f} success, "
          f"{summary['obstacles_passed_mean']:.2f} obstacles", flush=True)
    spread_env = env.replace_config(spread_starts=1.0)
    spread = report.summarize(report.fly(spread_env, policy, jax.random.PRNGKey(8), 4 * episodes), spread_env)
    for e in spread["endings"]:
        print("  " + report.ending_line(f"final policy {tag}, starts along the corridor", e, 4 * episodes), flush=True)
    return {**summary, "spread_starts": spread}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["pendulum", "corridor"])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=300_000)
    ap.add_argument("--envs", type=int, default=256)
    ap.add_argument("--grad", type=int, default=8)
    ap.add_argument("--agent", default="gtrxl")
    ap.add_argument("--obs", default="sensor")
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--scene", default="scenes/env1.toml")
    ap.add_argument("--drones", type=int, help="corridor: drones (default: the preset's)")
    ap.add_argument("--image-hw", type=int, nargs=2, default=[144, 256])
    ap.add_argument("--skip-brax", action="store_true")
    ap.add_argument("--preset", help="corridor: the config preset (default: train.py's, by backend, --agent and --obs)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="corridor: config overrides, as train.py's --set")
    ap.add_argument("--parallel", action="store_true",
                    help="corridor: run the seeds as concurrent processes sharing the card (each gets "
                         "1/n of its memory; their wall-clocks are then upper bounds of a lone run's)")
    argv = sys.argv[1:] if argv is None else argv
    args = ap.parse_args(argv)
    if args.mode == "corridor" and args.parallel and len(args.seeds) > 1:
        return _parallel_seeds(args, argv)
    dev = jax.devices()[0]
    res = {"device": f"{dev.platform}:{dev.device_kind}"}
    print("device", res["device"], flush=True)
    if args.mode == "pendulum":
        steps = args.steps if not args.quick else 2_000
        envs = args.envs if not args.quick else 16
        grad = args.grad if not args.quick else 1
        res["ours"] = ours_pendulum(steps, envs, grad, args.quick)
        if not args.skip_brax:
            res["brax"] = brax_pendulum(steps, envs, grad, args.quick)
            res["speedup"] = res["ours"]["env_steps_per_s"] / res["brax"]["env_steps_per_s"]
        print(json.dumps({k: v for k, v in res.items()}, indent=1))
    else:
        res["runs"] = []
        for s in args.seeds:
            res["runs"].append(corridor(args.agent, args.obs, args.minutes, s, args.scene, args.drones,
                                        args.image_hw, args.preset, args.set))
            _write(args, res)
        print(json.dumps(res, indent=1))
    _write(args, res)


def _parallel_seeds(args, argv):
    """One child process a seed (same arguments, --seeds s), run at once on the one card;
    their JSONs are merged into this run's, marked as shared."""
    import subprocess

    base = [a for a in argv if a != "--parallel"]
    i = base.index("--seeds")
    j = i + 1
    while j < len(base) and not base[j].startswith("--"):
        j += 1
    out = pathlib.Path(os.environ.get("OUT") or ".")
    env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / len(args.seeds):.3f}")
    procs = []
    for s in args.seeds:
        d = out / f"seed{s}"
        d.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, __file__] + base[:i] + ["--seeds", str(s)] + base[j:]
        log = open(d / "log.txt", "w")
        procs.append((s, d, log, subprocess.Popen(cmd, env=dict(env, OUT=str(d)), stdout=log,
                                                  stderr=subprocess.STDOUT)))
    res = {"shared_card_by": len(procs), "runs": []}
    for s, d, log, p in procs:
        p.wait()
        log.close()
        files = sorted(d.glob("bench_train_*.json"))
        if files:
            child = json.loads(files[0].read_text())
            res["device"] = child.get("device")
            res["runs"] += child["runs"]
        else:
            res["runs"].append({"seed": s, "error": f"exit {p.returncode}; see {d / 'log.txt'}"})
    print(json.dumps(res, indent=1))
    _write(args, res)
    return 0


def _write(args, res):
    out = os.environ.get("OUT")
    if out:
        tag = args.mode if args.mode == "pendulum" else \
            f"corridor_{args.agent}_{args.obs}_{args.preset or 'default'}_{args.drones or 'default'}"
        pathlib.Path(out).mkdir(parents=True, exist_ok=True)
        pathlib.Path(out, f"bench_train_{tag}.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
