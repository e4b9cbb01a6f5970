"""Evaluate a trained policy (or the scripted expert) with the paper's test protocol (6.2).

    python eval.py runs/env1-gtrxl-sensor-s0                     # its training scene
    python eval.py runs/env1-gtrxl-sensor-s0 --all-scenes --episodes 64
    python eval.py --policy expert --scene scenes/env3.toml --out eval/expert-env3
    python eval.py runs/env1-gtrxl-sensor-s0 --suite heldout --episodes 64

Restores the checkpoint (best, or --which last) with its saved config and scene, runs N
deterministic episodes per scene in parallel (start jitter, fresh layouts for families) and
writes into --out (default <run>/eval/best-<env steps>, with -all-scenes or -<scene names>,
-<N>ep, -seed<S>, -<M>steps, -spread<F>, -<integrator>, -observer<TAU> and -nominal when those are
chosen): summary.json,
trajectories.npz, and per scene <scene>_views.png (top and side views with every trajectory
coloured by how it ended, a marker where it ended, the obstacles numbered as the endings
name them, and an x-z cross-section of each window, arch, U-channel and inclined cylinder
with where the episodes crossed it), <scene>_position.png, <scene>_velocity.png,
<scene>_attitude.png and <scene>_episode.gif (the first failed episode, else the first: the
depth camera beside the moving top and side views, captioned with what the policy
observes), and, when tensorboardX is installed, the summary's numbers and the views (and
the GIF's last camera frame) as TensorBoard events in tb/. `--suite` flies every corridor
of a suite (a folder of scenes/, e.g. scenes/heldout, or any folder of .toml files) and
writes its table, suite.md and suite.json: per corridor the outcome rates, obstacles passed
and time to goal, and their mean row.

    python eval.py runs/env1-gtrxl-sensor-s0 --which last --spread-starts 1

flies from starts drawn along the corridor instead of the paper's start: where a stalled
policy fails from each part of the corridor, which the paper's start alone does not show.

    python eval.py runs/env1-gtrxl-sensor-s0 --perturb mass=-0.3,-0.2,0,0.2,0.3

flies the episodes once per level of one perturbation of the dynamics or the sensors
(`jaxuav/evaluation/sweep.py`: mass, wind, depth_noise, obs_latency, ...) and writes, instead
of the figures above, sweep_<name>.md and .json (success, collisions, timeouts and obstacles
passed per level) and sweep_<name>.png into --out (default suffix -perturb-<name>).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from jaxuav.agents.policy import deterministic_policy
from jaxuav.envs import corridor as E
from jaxuav.envs.expert import expert_policy
from jaxuav.evaluation import plots, report, restore, sweep
from jaxuav.evaluation.report import EvalError
from jaxuav.fields import ConfigError
from jaxuav.sim import camera
from jaxuav.sim.flight import INTEGRATORS
from jaxuav.sim import scene as sc
from jaxuav.sim.scene import SceneError
from jaxuav.training import checkpoint as ckpt
from jaxuav.training import compile_cache
from jaxuav.training import logs
from jaxuav.training.checkpoint import CheckpointError

SUMMARY_COLUMNS = (("success_rate", "success", "{:.2f}"), ("collision_rate", "collide", "{:.2f}"),
                   ("timeout_rate", "timeout", "{:.2f}"), ("time_to_goal_mean_s", "t_goal s", "{:.1f}"),
                   ("path_length_mean_m", "path m", "{:.1f}"), ("mean_speed_mps", "speed", "{:.2f}"),
                   ("min_clearance_m", "min clr m", "{:.2f}"), ("mean_jerk_mps3", "jerk", "{:.1f}"),
                   ("obstacles_passed_mean", "passed", "{:.2f}"))


DEFAULTS = {"episodes": 32, "seed": 0, "spread_starts": 0.0}


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", nargs="?", help="run dir, checkpoints/{best,last} dir or a step dir")
    ap.add_argument("--policy", choices=["agent", "expert"], default="agent")
    ap.add_argument("--which", choices=["best", "last"], default="best")
    scenes = ap.add_mutually_exclusive_group()
    scenes.add_argument("--scene", action="append", default=[], help="scene file or name (repeatable)")
    scenes.add_argument("--all-scenes", action="store_true", help="every scene in scenes/")
    scenes.add_argument("--suite", metavar="NAME|DIR", help="every corridor of a suite: a folder of scenes/ (e.g. "
                                                            "heldout) or a folder of .toml files; writes suite.md and suite.json")
    ap.add_argument("--episodes", type=int, default=DEFAULTS["episodes"])
    ap.add_argument("--seed", type=int, default=DEFAULTS["seed"])
    ap.add_argument("--out", default=None, help="output dir (default <run>/eval/<best|last>-<env steps>, or "
                                                "eval/expert, with -<scenes>, -<N>ep, -seed<S>, -<M>steps, -spread<F>, "
                                                "-<integrator>, -observer<TAU>, -nominal when chosen)")
    ap.add_argument("--max-steps", type=int, default=None, help="decisions per episode (default: the checkpoint's, or 200)")
    ap.add_argument("--spread-starts", type=float, default=DEFAULTS["spread_starts"], metavar="F",
                    help="fraction of episodes started at rest at a random clear point between the scene's "
                         "start and its goal (the training aid spread_starts); 1 shows where the policy fails "
                         "from anywhere along the corridor (default 0: the paper's start)")
    ap.add_argument("--perturb", default=None, metavar="NAME=V1,V2,...",
                    help="a robustness sweep: fly every level of one perturbation (" + ", ".join(sweep.PERTURBATIONS)
                         + ") and write its success-against-level table and plot")
    ap.add_argument("--integrator", choices=sorted(INTEGRATORS), default=None,
                    help="fly with this integrator of the physics (default: the run's, RK4 for the expert): "
                         "how much a policy's flight depends on the simulator's accuracy")
    ap.add_argument("--observer", type=float, default=None, metavar="TAU",
                    help="fly with the PID's disturbance observer at time constant TAU s, or without one at 0 "
                         "(default: the run's, none for the expert): how much of a failure under mass or wind "
                         "the flight controller, not the policy, accounts for")
    ap.add_argument("--nominal", action="store_true",
                    help="fly the nominal quadrotor and sensors: the checkpoint's dynamics randomisation and sensor "
                         "models off, so that policies trained with and without them fly the same episodes")
    ap.add_argument("--no-gif", action="store_true")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    compile_cache.enable()
    try:
        return run(args)
    except (CheckpointError, EvalError, SceneError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def restored_checkpoint(checkpoint, which: str) -> tuple[str, pathlib.Path]:
    """(best | last, step directory) of the checkpoint `restore.load` restores, which is not
    always --which's: a checkpoints/best, checkpoints/last or step directory names its own,
    and a run with no best yet falls back to its last."""
    d, step = ckpt.resolve(checkpoint, which)
    return (d.name if d.name in ("best", "last") else which), d / str(step)


def _default_out(args, scenes_named: str, restored: pathlib.Path | None = None) -> pathlib.Path:
    """<run>/eval/<best|last>-<env steps><suffix> beside the checkpoints (never inside a step
    directory, which rotation deletes), or eval/expert<suffix>; the suffix is
    [-<scenes>][-<N>ep][-seed<S>][-<M>steps][-spread<F>][-<integrator>][-observer<TAU>][-nominal], so that there is one folder per choice
    of checkpoint, scenes, episodes, seed, episode length and starts, and no evaluation
    overwrites another. `restored` is the step directory `restored_checkpoint` picked (looked
    up here when not given)."""
    # Episodes, seed, episode length and starts away from their defaults are in the name as well.
    parts = [scenes_named] if scenes_named else []
    parts += [f"{args.episodes}ep"] if args.episodes != DEFAULTS["episodes"] else []
    parts += [f"seed{args.seed}"] if args.seed != DEFAULTS["seed"] else []
    parts += [f"{args.max_steps}steps"] if args.max_steps is not None else []
    parts += [f"spread{args.spread_starts:g}"] if args.spread_starts != DEFAULTS["spread_starts"] else []
    parts += [args.integrator] if args.integrator is not None else []
    parts += [f"observer{args.observer:g}"] if args.observer is not None else []
    parts += ["nominal"] if args.nominal else []
    parts += [f"perturb-{args.perturb.partition('=')[0].strip()}"] if args.perturb else []
    suffix = "".join(f"-{p}" for p in parts)
    if args.policy == "expert":
        return pathlib.Path("eval") / f"expert{suffix}"
    if restored is None:
        restored = restored_checkpoint(args.checkpoint, args.which)[1]
    d = restored.parent
    name = f"{d.name}-{restored.name}{suffix}"
    return d.parent.parent / "eval" / name if d.parent.name == "checkpoints" else pathlib.Path("eval") / name


def run(args) -> int:
    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes}: expected >= 1")
    if not 0 <= args.seed < 2**31:  # jax.random.PRNGKey keeps 32 bits: a wider seed is another's
        raise ValueError(f"--seed {args.seed}: expected an integer in [0, 2**31)")
    if not 0.0 <= args.spread_starts <= 1.0:
        raise ValueError(f"--spread-starts {args.spread_starts:g}: expected a fraction in [0, 1]")
    if args.policy == "expert" and args.checkpoint:
        raise ValueError(f"--policy expert flies the scripted expert, not a checkpoint: drop {args.checkpoint} "
                         f"(and give the scene with --scene)")
    restored = None
    if args.policy == "agent":
        if not args.checkpoint:
            raise ValueError("a CHECKPOINT is needed unless --policy expert")
        which, restored = restored_checkpoint(args.checkpoint, args.which)
        # The step directory, resolved once, so that a run still training (and saving) cannot
        # have the config, the weights and the summary's name read from different steps.
        agent = restore.load(restored)
        scenes = [agent.scene]  # the run's own, with its text
        env_cfg = agent.env.config
        if which != args.which:
            print(f"note: --which {args.which}: restoring {restored}", file=sys.stderr)
        info = {"checkpoint": str(pathlib.Path(args.checkpoint).absolute()), "which": which,
                "restored": str(restored), "env_steps": agent.meta.get("env_steps"),
                "config": agent.meta.get("config"), "policy": f"{agent.config.net.arch}_{agent.config.algo}"}
    else:
        agent = None
        scenes = ["scenes/env1.toml"]
        env_cfg = E.EnvConfig()
        info = {"policy": "expert"}
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise ValueError(f"--max-steps {args.max_steps}: expected >= 1")
        env_cfg = dataclasses.replace(env_cfg, max_steps=args.max_steps)
    env_cfg = dataclasses.replace(env_cfg, spread_starts=args.spread_starts)
    info["spread_starts"] = args.spread_starts
    if args.nominal:
        env_cfg = sweep.nominal(env_cfg)
        info["nominal"] = True
    if args.integrator is not None:
        env_cfg = dataclasses.replace(env_cfg, integrator=args.integrator)
    info["integrator"] = env_cfg.integrator
    if args.observer is not None:
        try:
            env_cfg = dataclasses.replace(env_cfg, observer=args.observer)
        except ConfigError as e:
            raise ValueError(f"--observer {args.observer:g}: {'; '.join(e.problems)}") from None
    info["observer"] = env_cfg.observer
    scenes, named = _scenes_asked(args, scenes)
    if args.suite:
        suite = sc.suite_path(args.suite)
        info["suite"] = {"name": suite.name, "path": str(suite.absolute())}
    # Every scene read and checked before the output directory exists: a bad one leaves none.
    scenes = [src if isinstance(src, tuple) else sc.load_with_text(src) for src in scenes]
    perturb = sweep.parse(args.perturb, env_cfg) if args.perturb else None
    out = pathlib.Path(args.out) if args.out else _default_out(args, named, restored)
    if out.exists() and not out.is_dir():
        raise EvalError(f"--out {out}: is a file, not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise EvalError(f"cannot write to output dir {out}: {e.strerror}") from None

    if perturb is not None:
        return _sweep(args, perturb, agent, scenes, env_cfg, info, out)

    summary = {"meta": info, "scenes": {}}
    arrays, images = {}, {}
    key = jax.random.PRNGKey(args.seed)
    for src, text in scenes:
        # An agent trained on latents flies every scene through its own frozen encoder.
        env = E.CorridorEnv(src, env_cfg, encoder=agent.env.encoder if agent is not None else None)
        path = env.world.scene.path
        name = env.world.scene.name
        base, k = name, 2
        while name in summary["scenes"]:  # two files of one name: keep both, apart
            name, k = f"{base}-{k}", k + 1
        if args.policy == "agent":
            _check_compatible(agent, env, path)
            policy = deterministic_policy(agent.nets, agent.actor, env.action_limit)
        else:
            policy = expert_policy(env)
        rec = report.fly(env, policy, jax.random.fold_in(key, len(arrays)), args.episodes)
        # The scene's text too: the folder draws its corridor (plots.compare_trajectories)
        # wherever the file has gone since.
        row = {"scene": str(path), **report.summarize(rec, env)}
        summary["scenes"][name] = {**row, "scene_toml": text}
        arrays.update(report.npz_arrays(name, rec))
        images[name] = _figures(env, rec, name, out, gif=not args.no_gif)
    np.savez_compressed(out / "trajectories.npz", **arrays)
    report.write_summary(out / "summary.json", summary)
    _tensorboard(out, summary, images, int(info.get("env_steps") or 0))
    if args.suite:
        _suite_table(summary, out)
    else:
        _table(summary, info.get("policy", ""))
    _endings(summary)
    print(f"wrote {out}/summary.json, {'suite.md, suite.json, ' if args.suite else ''}trajectories.npz and figures")
    return 0


def _scenes_asked(args, own: list) -> tuple[list, str]:
    """The scenes to fly (`own`, the run's or the expert's default, unless --scene,
    --all-scenes or --suite names others) and how the output folder names them ("" for
    `own`)."""
    if args.all_scenes:
        return [str(p) for p in sorted(sc.SCENES_DIR.glob("*.toml"))], "all-scenes"
    if args.suite:
        return [str(p) for p in sc.suite_scenes(args.suite)], f"suite-{sc.suite_path(args.suite).name}"
    if args.scene:
        scenes = [str(sc.scene_path(s)) for s in args.scene]
        return scenes, "-".join(pathlib.Path(s).stem for s in scenes)
    return own, ""


def _sweep(args, perturb, agent, scenes, env_cfg, info, out) -> int:
    """--perturb: the sweep's table, JSON and plot in `out` instead of the evaluation's files."""
    def make_policy(env):
        if agent is None:
            return expert_policy(env)
        _check_compatible(agent, env, env.world.scene.path)
        return deterministic_policy(agent.nets, agent.actor, env.action_limit)

    encoder = agent.env.encoder if agent is not None else None
    envs = [E.CorridorEnv(src, env_cfg, encoder=encoder) for src, _ in scenes]
    result = sweep.sweep(envs, perturb, make_policy, jax.random.PRNGKey(args.seed), args.episodes)
    paths = sweep.write(out, result, info)
    print(f"\n{info.get('policy', '')}: {perturb.name} sweep, {args.episodes} episodes per level\n")
    print(sweep.markdown(result))
    print(f"wrote {', '.join(str(p) for p in paths)}")
    return 0


def _check_compatible(agent, env, path):
    """Refuse a scene whose observations the checkpoint's networks cannot read."""
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    want = agent.env.observation_size
    have = {k: tuple(v.shape) for k, v in obs.items()}
    want = {k: tuple(v) for k, v in want.items()} if isinstance(want, dict) else {"state": (want,)}
    if have != want:
        raise EvalError(f"scene {path}: observations {have} do not match the checkpoint's networks {want}")
    try:
        jax.eval_shape(agent.nets.actor_step, agent.actor, obs, True, agent.nets.actor_init_memory())
    except Exception as e:  # a shape error deep in flax: report what and where
        raise EvalError(f"scene {path}: the checkpoint's actor cannot read its observations: {e}") from None


def _figures(env, rec, name, out, gif: bool) -> dict:
    """The scene's figures in `out`; returns the images TensorBoard gets, by tag: the views
    and, with the GIF, the last camera frame of its episode."""
    tr = report.trajectories(rec)
    world = env.world
    ep = report.episode_arrays(rec)
    plots.views_figure(world, ep, out / f"{name}_views.png", title=f"{name}: {rec['pos'].shape[0]} episodes")
    images = {"views": out / f"{name}_views.png"}
    plots.time_series({"position": tr["pos"]}, plots.POSITION_LABELS, f"{name}: position", out / f"{name}_position.png")
    plots.time_series({"velocity": tr["vel"]}, plots.VELOCITY_LABELS, f"{name}: velocity", out / f"{name}_velocity.png")
    plots.time_series({"attitude": np.rad2deg(tr["euler"])}, plots.EULER_LABELS, f"{name}: attitude",
                      out / f"{name}_attitude.png")
    if gif:
        # The first episode that failed, if one did: the GIF is there to show how.
        outcome = plots.episode_outcomes(ep)
        e = int(np.argmax(outcome != "success")) if (outcome != "success").any() else 0
        lay = jax.tree.map(lambda a: a[e], rec["layouts"])
        pos = tr["pos"][e]
        n = int(np.isfinite(pos[:, 0]).sum())
        quat = np.concatenate([rec["quat0"][e : e + 1], rec["quat"][e]], 0)[:n]
        spec = env.config.camera if env.config.obs == "multimodal" else camera.Camera(height=72, width=128)
        frames = np.asarray(jax.jit(jax.vmap(lambda p, q: camera.render_gray(world, lay, p, q, spec)))(
            jnp.asarray(pos[:n]), jnp.asarray(quat)))
        which = "the first that failed" if outcome[e] != "success" else "none failed"
        plots.episode_gif(world, lay, pos[:n], frames, out / f"{name}_episode.gif", observes=observes(env),
                          max_range=spec.max_range,
                          title=f"{name}: episode {e} of {outcome.size}, {outcome[e]} ({which})")
        images["last_camera_frame"] = frames[-1]
    return images


def _tensorboard(out: pathlib.Path, summary: dict, images: dict, step: int) -> None:
    """The evaluation in TensorBoard, in `out`/tb (a run of its own beside the training's
    under `tensorboard --logdir runs`): per scene its summary's numbers as scalars and its
    images, at the checkpoint's env steps. An evaluation rewrites its folder, so the events of
    an earlier one there are removed first. Nothing without tensorboardX."""
    for old in (out / "tb").glob("events.out.tfevents.*"):
        old.unlink()
    writer = logs.tensorboard(out)
    if writer is None:
        return
    try:
        for name, row in summary["scenes"].items():
            for k, v in row.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    writer.add_scalar(f"{name}/{k}", float(v), step)
            for tag, image in images[name].items():
                if isinstance(image, pathlib.Path):
                    image = np.asarray(Image.open(image).convert("RGB"))
                logs.log_image(writer, f"{name}/{tag}", image, step)
    finally:
        logs.close_tensorboard(writer)


def observes(env) -> str:
    """What the policy flying `env` observes, for the episode GIF's caption."""
    state = "state S1 (position, velocity, attitude)"
    if env.config.obs != "multimodal":
        return f"{state} only; the camera is drawn for reference, the policy never sees it"
    spec = env.config.camera
    if env.encoder is None:
        return f"{state} + this depth image ({spec.height} x {spec.width})"
    return f"{state} + a {env.encoder.latent}-value encoder latent of this depth image ({spec.height} x {spec.width})"


def _table(summary, policy):
    cols = SUMMARY_COLUMNS
    w = max(10, 1 + max(len(n) for n in summary["scenes"]))
    head = f"{'scene':<{w}}" + "".join(f"{c[1]:>10}" for c in cols)
    print(f"\n{policy} — {next(iter(summary['scenes'].values()))['episodes']} episodes per scene")
    print(head)
    for name, s in summary["scenes"].items():
        cells = "".join(f"{(c[2].format(s[c[0]]) if s[c[0]] is not None else '-'):>10}" for c in cols)
        print(f"{name:<{w}}{cells}")


def _suite_table(summary, out):
    """Print the suite's table and write it as suite.md and suite.json."""
    meta = summary["meta"]
    table = report.suite_table(summary["scenes"])
    episodes = next(iter(summary["scenes"].values()))["episodes"]
    suite = meta["suite"]
    title = f"Suite {suite['name']}: {meta['policy']}, {episodes} episodes per corridor"
    text = report.suite_markdown(table, title)
    (out / "suite.md").write_text(text)
    report.write_summary(out / "suite.json", {**suite, "policy": meta["policy"], "episodes": episodes, **table})
    print("\n" + text, end="")


def _endings(summary):
    """Where the failures ended, so that a policy stuck at one obstacle says which and how."""
    for name, s in summary["scenes"].items():
        for e in s["endings"]:
            if e["outcome"] != "success":
                print(report.ending_line(name, e, s["episodes"]))


if __name__ == "__main__":
    sys.exit(main())
