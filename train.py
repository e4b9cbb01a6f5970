"""Train a GTrXL-SAC (or MLP-SAC, or PPO) quadrotor policy on a corridor scene.

    python train.py                                  # CPU default: env1, sensor-only, minutes
    python train.py --preset gpu                     # GPU-sized (the default on a GPU backend)
    python train.py --agent mlp                      # MLP-SAC (on a GPU the gpu_mlp preset)
    python train.py --set algo=ppo                   # PPO (the cpu_ppo preset); --agent gtrxl: GTrXL-PPO
    python train.py --obs multimodal --set env.camera.height=128 --set env.camera.width=224 --set sac.learning_rate=1e-4
    python train.py --out runs/a --resume            # continue from the last checkpoint
    python train.py --minutes 10                     # stop (with a checkpoint) after 10 minutes
    python train.py --seeds 0 1 2 --out runs/env1    # three seeds in one program: runs/env1/s0, s1, s2
    python train.py --devices 2                      # the drones split over 2 of the devices (default: all)
    python train.py --coordinator host0:1234 --num-processes 2 --process-id 0   # one process per host

Writes into --out: config.json, metrics.jsonl, episodes.jsonl, checkpoints/{last,best}/, curves.png (and
TensorBoard logs under tb/ when tensorboardX is installed: tensorboard --logdir runs; with
--wandb PROJECT the same in Weights & Biases). Any config field below can be set
with --set PATH=VALUE (values read as JSON: true, null, [1, 2]; a whole section as an object,
--set 'sac={"gamma": 0.98}'); --print-config prints the resolved config and exits.
"""

from __future__ import annotations

import time

# Before the imports: the start-up a command waits through includes them. The first `main`
# of the process takes it; a later one (a notebook's, a test's) counts from its own call.
_IMPORTED = [time.perf_counter()]

import argparse  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

import jax  # noqa: E402
from tqdm import tqdm  # noqa: E402

from jaxuav.evaluation import plots  # noqa: E402
from jaxuav.fields import ConfigError  # noqa: E402
from jaxuav.sim.scene import SceneError, config_name, scene_path  # noqa: E402
from jaxuav.training import checkpoint as ckpt  # noqa: E402
from jaxuav.training import compile_cache  # noqa: E402
from jaxuav.training import config as C  # noqa: E402
from jaxuav.training import logs  # noqa: E402
from jaxuav.training import sharding as SH  # noqa: E402
from jaxuav.training.checkpoint import CheckpointError, has_checkpoint  # noqa: E402
from jaxuav.training.program import load_scene  # noqa: E402
from jaxuav.training.runner import TrainingDiverged, WriteFailed, fit, fit_seeds, resume_config  # noqa: E402

FIELDS_HELP = f"""config fields (PATH  type  S: static, shapes the program / D: dynamic, a number it reads  = default  meaning):
{C.help_text()}

presets: {', '.join(C.PRESETS)} (see jaxuav/training/config.py)"""


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, epilog=FIELDS_HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default=None,
                    help="cpu | cpu_gtrxl | cpu_ppo | gpu | gpu_mlp | gpu_encoder | gpu_images | gpu_ppo | paper | "
                         "paper_images (default: cpu, or on a GPU backend gpu, gpu_mlp with --agent mlp, gpu_encoder "
                         "with --obs multimodal, gpu_images with that and --set encoder=end_to_end; with --set "
                         "algo=ppo, cpu_ppo or gpu_ppo)")
    ap.add_argument("--scene", help="scene TOML file or name in scenes/ (default scenes/env1.toml)")
    ap.add_argument("--agent", choices=["gtrxl", "mlp"])
    ap.add_argument("--obs", choices=["sensor", "multimodal"])
    ap.add_argument("--num-drones", type=int)
    ap.add_argument("--steps", type=int, help="total environment steps (all drones)")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--seeds", type=int, nargs="+", metavar="SEED",
                    help="train these seeds in one program (one device), each its own run: OUT/s<seed> with "
                         "--out OUT, else each run's default directory")
    ap.add_argument("--out", default=None, help="run directory (default runs/<scene>-<agent>-<obs>-s<seed>)")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                    help="override any config field (listed below), e.g. sac.n_step=5 or env.camera.height=128")
    ap.add_argument("--print-config", action="store_true",
                    help="print the resolved config (preset, flags and --set) as JSON and exit")
    ap.add_argument("--minutes", type=float, default=None,
                    help="stop at the first chunk past this wall-clock limit (compiling included), "
                         "with a checkpoint there; --resume continues the run")
    ap.add_argument("--no-progress", action="store_true", help="print one line per chunk instead of a progress bar")
    ap.add_argument("--wandb", metavar="PROJECT", default=None,
                    help="also log the config, every metric and the evaluation images to this Weights & Biases "
                         "project (needs the wandb package: pip install 'jaxuav[wandb]'); a resume logs into "
                         "the same W&B run")
    ap.add_argument("--devices", type=int, default=None,
                    help=f"{SH.Parallel.__dataclass_fields__['devices'].metadata['doc']} (default 0)")
    for name in ("coordinator", "num_processes", "process_id"):
        doc = SH.Parallel.__dataclass_fields__[name].metadata["doc"]
        ap.add_argument("--" + name.replace("_", "-"), type=str if name == "coordinator" else int, default=None,
                        help=doc)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    started = _IMPORTED.pop() if _IMPORTED else time.perf_counter()
    args = parse(argv)
    compile_cache.enable()
    out = None
    try:
        parallel = SH.Parallel.from_environ(devices=args.devices, coordinator=args.coordinator,
                                            num_processes=args.num_processes, process_id=args.process_id)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    SH.initialize(parallel)  # before anything touches a device
    say = print if SH.is_writer() else _silent  # one process speaks for a run over several
    try:
        if args.minutes is not None and not args.minutes > 0:
            raise ValueError(f"--minutes {args.minutes}: expected > 0")
        if args.wandb is not None:
            logs.require_wandb(args.wandb)  # before minutes of compiling, not after
        flags = {k: v for k, v in dict(scene=args.scene, num_drones=args.num_drones, total_steps=args.steps,
                                        seed=args.seed).items() if v is not None}
        if "scene" in flags:
            flags["scene"] = config_name(scene_path(flags["scene"]))
        if args.agent is not None:
            flags["net"] = {"arch": args.agent}
        if args.obs is not None:
            flags["env"] = {"obs": args.obs}
        if args.resume:
            # --steps goes to the resumed run's own config (resume_config), not to a preset's.
            flags.pop("total_steps", None)
        if args.seeds is not None:
            if args.seed is not None:
                raise ValueError("--seed and --seeds: give one of them")
            if len(set(args.seeds)) < len(args.seeds):
                raise ValueError(f"--seeds {' '.join(map(str, args.seeds))}: each seed once")
            if parallel.num_processes > 1:
                raise ValueError("--seeds trains in one process; a run over several processes takes one seed")
        seeds = args.seeds or [flags.get("seed")]
        runs = []  # (config, run directory) of each seed
        for seed in seeds:
            name, cfg = C.resolve(jax.default_backend(), args.preset, flags if seed is None else dict(flags, seed=seed),
                                  args.set)
            if args.print_config and not args.resume:
                print(C.to_json(cfg))
                if seed == seeds[-1]:
                    return 0
                continue
            agent = cfg.net.arch if cfg.algo == "sac" else f"{cfg.net.arch}-{cfg.algo}"
            default = f"runs/{pathlib.Path(cfg.scene).stem}-{agent}-{cfg.env.obs}-s{cfg.seed}"
            out = pathlib.Path(args.out if args.seeds is None and args.out else
                               f"{args.out}/s{cfg.seed}" if args.out else default)
            checked = _check_run(args, cfg, out, flags, say)
            if isinstance(checked, int):
                return checked
            runs.append(checked + (out,))
        cfg, meta, out = runs[0]
        runs = [(c, o) for c, _, o in runs]
        outs = [o for _, o in runs]
        if not args.resume:
            C.check_chunks(cfg)  # before the banner: the user's input, not a failure of the run
        if cfg.algo == "sac" and cfg.random_steps >= cfg.total_steps:
            say(f"note: random_steps = {cfg.random_steps} >= {cfg.total_steps} env steps: the whole run takes "
                f"random actions and never updates the networks", file=sys.stderr)
        # The scene is read and checked before the banner: its errors are the user's input's,
        # not something that went wrong while compiling.
        scene = load_scene(cfg, meta.get("scene_toml") if args.resume else None)
        what = "resuming a run" if args.resume else f"{name} preset"
        where = ", ".join(map(str, outs)) if len(outs) > 1 else str(out)
        say(f"jaxuav: {what} on {jax.default_backend()} ({jax.devices()[0].device_kind}{_spread(cfg, parallel)}); "
            f"{cfg.net.arch}-{cfg.algo.upper()}, {cfg.env.obs}, {cfg.num_drones} drones, {cfg.total_steps} env steps"
            f"{f', seeds {seeds} in one program' if len(outs) > 1 else ''} -> {where}\n"
            f"compiling; progress shows from the first chunk of {C.derive(cfg).env_steps_per_chunk} env steps",
            flush=True)
        limit = None if args.minutes is None else 60.0 * args.minutes
        # One progress display: the first seed's (the others train in the same chunks).
        progress = _Progress(cfg, args.no_progress if SH.is_writer() else None)
        common = dict(resume=args.resume, time_limit_s=limit, total_steps=args.steps if args.resume else None,
                      scene=scene, say=lambda line: say(line, flush=True), wandb=args.wandb, devices=parallel.devices,
                      started=started)
        try:
            if len(runs) == 1:
                results = [fit(cfg, out, progress=progress, **common)]
            else:
                results = fit_seeds([c for c, _ in runs], outs, progress=[progress] + [None] * (len(runs) - 1),
                                    **common)
        finally:
            progress.close()
    except (SceneError, ConfigError, ValueError, CheckpointError, TrainingDiverged, WriteFailed) as e:
        print(f"\nerror: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file no part of the run names in its own errors
        print(f"\nerror: {_os_error_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{_interrupted_line(out)}", file=sys.stderr)
        return 130
    rows = results[0][1]
    if not SH.is_writer():
        return 130 if rows and rows[-1].get("stopped") == "interrupt" else 0
    codes = [_report(args, c, o, r, scene, seeds if len(runs) > 1 else None) for (c, o), (_, r) in zip(runs, results)]
    return max(codes)


def _check_run(args, cfg, out: pathlib.Path, flags: dict, say):
    """The checks of one run directory before anything compiles: (config, checkpoint
    metadata), a resume's from its checkpoint, or an exit status where the command ends here."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a run directory")
    blocker = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        raise ValueError(f"--out {out}: {blocker} is a file, not a directory")
    if not args.resume and has_checkpoint(out):
        print(f"error: {out} already holds a run; pass --resume to continue it or --out for a new one", file=sys.stderr)
        return 2
    if args.resume:
        cfg, meta = resume_config(out, args.steps)
        if args.print_config:
            print(C.to_json(cfg))
            return 0
        ignored = args.set or args.preset or set(flags)
        if ignored:
            say("note: with --resume the run keeps its checkpoint's config; --preset, --set and the "
                  "config flags other than --steps are ignored", file=sys.stderr)
        if int(meta["chunk"]) + 1 >= C.derive(cfg).chunks:
            say(f"{out}: the run is complete ({meta['env_steps']} env steps); "
                  f"train it on with --resume --steps N (N > {meta['env_steps']})")
            return 0
        return cfg, meta
    return cfg, {}


def _report(args, cfg, out: pathlib.Path, rows: list[dict], scene, seeds) -> int:
    """A finished run's curves and closing lines; its exit status."""
    try:
        plots.training_curves([rows], out / "curves.png", labels=[out.name], obstacles=scene[0].max_obstacles)
    except OSError as e:
        print(f"warning: {_os_error_line(e)}; the run's checkpoints and metrics are kept", file=sys.stderr)
    last_eval = next((r for r in reversed(rows) if "eval/success_rate" in r), {})
    stopped = rows[-1].get("stopped") if rows else None
    if seeds is not None:
        print(f"\nseed {cfg.seed}:", end="")
    if stopped:
        why = f"the {args.minutes:g}-minute limit" if stopped == "time_limit" else "the interrupt"
        again = (f"python train.py --seeds {' '.join(map(str, seeds))}{f' --out {args.out}' if args.out else ''} --resume"
                 if seeds is not None else f"python train.py --out {out} --resume")
        print(f"\nstopped at {why} after chunk {rows[-1]['chunk']}, with a checkpoint; continue with: {again}")
    print(f"\ndone: {rows[-1]['env_steps'] if rows else 0} env steps; eval success {last_eval.get('eval/success_rate', float('nan')):.2f}, "
          f"first obstacle passed in {last_eval.get('eval/first_obstacle_rate', float('nan')):.0%} of eval episodes; "
          f"checkpoints in {out / 'checkpoints'}, curves in {out / 'curves.png'}")
    if "eval_scenes/success_rate" in last_eval:
        print(f"eval_scenes: success {last_eval['eval_scenes/success_rate']:.2f} over their corridors, "
              f"{last_eval['eval_scenes/obstacles_passed_share']:.0%} of their obstacles passed")
    best = _best_line(out, last_eval)
    if best:
        print(best)
    print(_convergence_line(out, cfg.num_drones, rows))
    return 130 if stopped == "interrupt" else 0


def _os_error_line(e: OSError) -> str:
    """An OSError in one line: the file, then the OS's reason."""
    return f"{e.filename}: {e.strerror}" if e.filename and e.strerror else f"{e.strerror or e}"


def _interrupted_line(out: pathlib.Path | None) -> str:
    """What a run stopped by a second Ctrl-C keeps, and how to go on from it: a run stopped
    before its first checkpoint has nothing to resume, so it starts again."""
    if out is not None and has_checkpoint(out):
        return (f"interrupted: the checkpoints saved so far are kept in {out / 'checkpoints'}; "
                f"continue with: python train.py --out {out} --resume")
    return ("interrupted before the first checkpoint: no checkpoint was written yet, so there is "
            "nothing to resume; start the run again with the same command")


def _best_line(out: pathlib.Path, last_eval: dict) -> str:
    """The best checkpoint's evaluation, when it is not the last one's: a policy can pass the
    corridor at one evaluation and lose it by the next, and the run's final line alone would
    then read as a failure."""
    best_dir = out / "checkpoints" / "best"
    try:  # the manager directory itself, so that a run without a best never falls back to last
        meta = ckpt.read_meta(best_dir)
    except ckpt.CheckpointError:
        return ""
    e = meta.get("eval") or {}
    if "eval/success_rate" not in e or meta.get("env_steps") == last_eval.get("env_steps"):
        return ""
    return (f"best: eval success {e['eval/success_rate']:.2f}, first obstacle passed in "
            f"{e.get('eval/first_obstacle_rate', float('nan')):.0%} of eval episodes, at {meta.get('env_steps')} "
            f"env steps; kept in {best_dir}, which eval.py flies by default")


def _convergence_line(out: pathlib.Path, num_drones: int, rows: list[dict]) -> str:
    """The run's convergence as the paper counts it, episodes until the training return stays
    on its plateau (docs/training.md, "Episodes to convergence"; `plots.return_plateau` over
    episodes.jsonl), beside the env steps and wall-clock to 90% eval success."""
    window = plots.plateau_window(num_drones)
    try:
        episodes = logs.read_episodes(out)
        p = plots.return_plateau(episodes, window)
    except (ValueError, KeyError) as e:  # a row spoilt since the run wrote it: the run itself is done
        return f"convergence: not measured: {out / logs.EPISODES}: {e}"
    except OSError as e:
        return f"convergence: not measured: {_os_error_line(e)}"
    if p is not None:
        trained = (f"training return on its plateau ({p['plateau']:.1f} +- {p['tolerance']:.1f}) from episode "
                   f"{p['episodes']:,} of {len(episodes):,} (env step {p['env_steps']:,})")
    else:
        trained = f"training return not settled on a plateau over {len(episodes):,} episodes (window {window})"
    e = plots.convergence(rows)
    if e is None:
        evaluated = "eval success never reached 0.9"
    else:
        # The start-ups of the calls that led there, which `wall_s` leaves out (runner.fit);
        # rows recorded before they were kept have none.
        startups = [r["time/startup_s"] for r in rows if r["env_steps"] <= e["env_steps"] and "time/startup_s" in r]
        evaluated = (f"eval success >= 0.9 first at env step {e['env_steps']:,}, {e['wall_s']:.0f} s"
                     + (f" of training after {sum(startups):.0f} s of start-up" if startups else ""))
    return f"convergence: {trained}; {evaluated}"


def _silent(*args, **kwargs) -> None:
    """What a process other than process 0 prints of a run over several: nothing."""


def _spread(cfg, parallel: SH.Parallel) -> str:
    """The banner's note on devices and processes, when there is more than one."""
    devices = parallel.devices or jax.device_count()
    if devices == 1:
        return ""
    hosts = f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""
    return f" x {devices}{hosts}, {cfg.num_drones // devices} drones each"


class _Progress:
    """One line per chunk (`plain`), or a tqdm bar opened at the first chunk, so that an error
    while compiling is not printed under an empty bar; nothing with `plain` None."""

    def __init__(self, cfg, plain: bool | None):
        self.cfg, self.plain, self.bar = cfg, plain, None

    def __call__(self, row, n):
        if self.plain is None:
            return
        if self.plain:
            print(_describe(row), flush=True)
            return
        if self.bar is None:
            self.bar = tqdm(total=C.derive(self.cfg).iterations * self.cfg.num_drones, initial=row["env_steps"], unit="step",
                            dynamic_ncols=True)
        self.bar.n = row["env_steps"]
        self.bar.set_postfix_str(_describe(row, short=True))
        self.bar.refresh()
        if "eval/success_rate" in row:
            self.bar.write(_describe(row))

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _describe(row, short=False) -> str:
    # The losses are means over the chunk's updating iterations; a chunk of random steps has none.
    if row.get("chunk/learning_fraction", 0.0) > 0 and "train/alpha" in row:
        learning = f"critic {row['train/critic_loss']:.3f}, alpha {row['train/alpha']:.3f}"
        if "train/bc_loss" in row:  # DAgger's behaviour cloning
            learning += f", bc {row['train/bc_loss']:.3f}"
    elif "train/value_loss" in row:  # PPO (agents/ppo.py)
        learning = f"value {row['train/value_loss']:.3f}, kl {row['train/approx_kl']:.3f}"
    else:
        learning = "random actions, no updates yet"
    s = (f"{row['env_steps_per_s']:.0f} sps, {row['chunk/episodes']:.0f} ep, "
         f"success {row['episode/success']:.2f}, return {row['episode/return']:.2f}, {learning}")
    if short:
        return s
    if "eval/success_rate" in row:
        s += (f" | eval success {row['eval/success_rate']:.2f}, obstacles {row['eval/obstacles_passed']:.2f}, "
              f"first obstacle {row['eval/first_obstacle_rate']:.2f}")
    if "eval_scenes/success_rate" in row:
        s += (f" | eval_scenes success {row['eval_scenes/success_rate']:.2f}, "
              f"obstacles {row['eval_scenes/obstacles_passed_share']:.0%}")
    return f"step {row['env_steps']}: " + s


if __name__ == "__main__":
    sys.exit(main())
