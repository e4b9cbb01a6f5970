"""The jitted training program of GTrXL-SAC / MLP-SAC (paper Algorithm 1, Table 4).

    trainer = make_train(config, devices=0)  # builds env, networks, SAC, the mesh; nothing compiled yet
    state = trainer.init(key)               # TrainState: SAC + env + actor memory + replay
    state, metrics = trainer.run_chunk(state)
    eval_metrics = trainer.evaluate(state.actor, key)

The host loop around it (metrics, evaluation schedule, checkpoints, signals) is
`training.runner.fit`. PPO (`algo = 'ppo'`) has a program of its own with the same `Trainer`,
`training.ppo_program`.

Jit nesting (the one place it is written down):

    run_chunk = jit(scan over `iters_per_chunk` iterations, donate the TrainState;
                    in and out shardings `state_shardings`) of
        iteration = { shard_map over the mesh's devices, each on its share of the drones, of
                    { act:    vmap over drones of actor_step (one GTrXL step with carried
                              memory) -> tanh-Gaussian sample, or uniform random actions
                              while env_steps < random_steps; with `dagger`, the expert's
                              label of its drones (vmap of a plan of each new layout, of
                              the plan's command at each true position) and DAgger's
                              mixture (training/dagger.py);
                      env:    vmap over drones of AutoReset(env).step (K physics substeps
                              under lax.scan inside `flight.fly`);
                      store:  replay.add of the record (with `dagger`, the label) for its
                              drones };
                      learn:  lax.cond(ready: past random_steps and the replay
                              holding as many, scan over G gradient updates of
                              { replay.sample_mixed (burn_in + eta + n_step records per
                                window; with `demos`, demo_batch of them from the expert's;
                                on several devices the windows gathered from the devices
                                holding their drones by a shard_map, `sharding.gather_windows`)
                                -> with_sharding_constraint: the windows split over the
                                   devices (`sharding.split_batch`)
                                -> vmap over windows of the SAC losses (XLA partitions them
                                   and all-reduces the gradients of the replicated parameters)
                                -> optax steps -> soft target update });
                      log:    episodes.append of the drones whose episode ended to the
                              chunk's episode log (replicated; carried beside the state and
                              returned in the chunk's metrics, `EPISODE_LOG`) }
    init      = jit(reset of every drone (shard_map over the devices), network init, an empty
                replay; with `demos`, envs.rollout.rollout of the expert over `demos` episodes
                into `R.Demos`; out shardings `state_shardings`)
    evaluate  = jit(envs.rollout.rollout: vmap over episodes of reset, while_loop of the
                deterministic policy until every episode has ended or env.max_steps;
                replicated: every device flies every episode)
    Sharding (`training.sharding`): a 1-D mesh over `devices` devices, of one process or of
    several (`jax.distributed`). Env states, the actor's memory, DAgger's plans and the replay
    are split along the drones; parameters, optimiser states, key and counters are
    replicated. On one device the shard_maps and the constraint are left out, so the program
    is the unsharded one.
    Python: a loop over chunks only, for logging, evaluation, NaN checks and checkpoints
    (`training.runner.fit`; a checkpoint is written on a background thread, and for one run
    init, run_chunk and evaluate compile on threads of their own before anything runs);
    nothing inside a chunk returns to Python.
    Seeds (`runner.fit_seeds`, one device): run_chunks = jit(vmap over a leading seed axis
    of the TrainState of the same scan; lax.cond becomes a select of both branches); init
    and evaluate stay per seed, called once a seed.
    Every top-level jit here (and each `eval_scenes` corridor's) takes the run's
    `compiler_options` (`gemm = 'cublas'`: XLA's Triton GEMM fusions off).
    Inner jits, for tracing only (XLA inlines them: the same computation, traced once):
    learn (its metrics' shapes and its branch share one trace), each rollout's vmapped step
    (its records' shapes and the loop's body) and the GTrXL's layer (`agents.gtrxl`).

The trainer accepts any brax `Env` whose observation is an array (taken as 'state') or a
dict of arrays; `AutoReset` adds the deferred reset that keeps each episode's last
observation for the replay, so termination (no bootstrap) and truncation (bootstrap) stay
apart from the env through the replay to the critic target.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import pathlib
from typing import Any, Callable, ClassVar

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from flax import struct

from jaxuav import encoder
from jaxuav.encoder import cache as encoder_cache
from jaxuav import fields as F
from jaxuav.agents import policy as P
from jaxuav.agents import sac as S
from jaxuav.agents.networks import make_networks
from jaxuav.envs.corridor import AutoReset, CorridorEnv
from jaxuav.envs.expert import expert_policy
from jaxuav.envs.rollout import rollout
from jaxuav.sim import scene
from jaxuav.training import curriculum as CU
from jaxuav.training import dagger as DG
from jaxuav.training import episodes as EL
from jaxuav.training import replay as R
from jaxuav.training import sharding as SH
from jaxuav.training.config import Derived, TrainConfig, derive

# The image `evaluate` adds to its metrics when the policy observes depth images (uint8 [H, W]).
EVAL_FRAME = "eval/last_frame_seen"

# The chunk's episode log (`training.episodes`) in run_chunk's metrics: one row per episode
# that ended in the chunk, which the runner writes to episodes.jsonl (not a scalar metric).
EPISODE_LOG = "episode_log"

# Each is the mean over the episodes that ended in a chunk (metrics.jsonl); an env without one
# reports 0. `non_finite`: episodes ended by a NaN or infinite action or state.
EPISODE_KEYS = ("return", "success", "collision", "non_finite", "steps", "obstacles_passed", "path_length",
                "min_clearance")


class DictObs(Wrapper):
    """Presents an array observation as {'state': obs} (the agents read dicts)."""

    def reset(self, rng):
        s = self.env.reset(rng)
        return s.replace(obs=self._wrap(s.obs))

    def step(self, state, action):
        inner = state.replace(obs=state.obs["state"])
        s = self.env.step(inner, action)
        return s.replace(obs=self._wrap(s.obs))

    @staticmethod
    def _wrap(obs):
        return obs if isinstance(obs, dict) else {"state": obs}


@struct.dataclass
class TrainState:
    # The key of the learner's state in a checkpoint (`checkpoint.state_tree`): ['sac'].actor.
    AGENT: ClassVar[str] = "sac"
    sac: S.SACState
    env: State  # batched over drones
    memory: Any  # actor memory, batched over drones
    replay: R.Replay
    demos: R.Demos | None  # expert episodes (config `demos`), drawn again by `init`, never saved
    key: jax.Array
    iteration: jax.Array
    env_steps: jax.Array
    teacher: DG.Plans | None = None  # DAgger's expert plans, one per drone (training/dagger.py)

    @property
    def actor(self):
        """The actor's parameters: what evaluation flies and checkpoints keep as the policy."""
        return self.sac.actor


@dataclasses.dataclass(frozen=True)
class Trainer:
    config: TrainConfig
    sizes: Derived  # the run's derived sizes
    env: Env  # AutoReset-wrapped, per drone
    eval_env: Env  # per episode, no auto reset
    nets: Any
    v_max: float  # the action bound of every axis (the env's `action_limit`)
    init: Callable
    run_chunk: Callable
    evaluate: Callable
    act: Callable  # (actor params, obs, first, memory, key, deterministic) per drone
    mesh: jax.sharding.Mesh  # the devices the drones are split over (`training.sharding`)
    shardings: TrainState  # of each part of the TrainState (`state_shardings`)
    # run_chunk vmapped over a leading seed axis of the state: several seeds' chunks in one
    # program (`runner.fit_seeds`), on one device; jitted, compiled at its first call.
    run_chunks: Callable | None = None


def state_shardings(mesh, with_demos: bool, with_teacher: bool = False) -> TrainState:
    """Where each part of a TrainState lies on `mesh`, as a pytree prefix of the state (jit's
    in/out shardings, `jax.device_put`): env states, the actor's memory and DAgger's plans
    split along their leading drone axis, the replay (DAgger's labels in it) along its second
    (`[capacity, num_drones, ...]`), the rest replicated."""
    rep, drones = SH.replicated(mesh), SH.along(mesh)
    return TrainState(sac=rep, env=drones, memory=drones,
                      replay=R.Replay(data=SH.along(mesh, 1), ptr=rep, size=rep),
                      demos=rep if with_demos else None, key=rep, iteration=rep, env_steps=rep,
                      teacher=drones if with_teacher else None)


def load_scene(cfg: TrainConfig, scene_text: str | None = None):
    """The run's scene, parsed and checked, with the TOML text the run keeps (scene.toml,
    checkpoint metadata): from the file `cfg.scene` names, or from `scene_text`, the copy a run
    saved, so that resuming or evaluating a run flies its own corridor whatever became of that
    file. Raises SceneError naming which."""
    if scene_text is None:
        scene.check_trainable(cfg.scene)
        return scene.load_with_text(cfg.scene)
    # An error in the copy is the copy's, not the file's, which may have changed since.
    return scene.loads(scene_text, f"{cfg.scene} (the copy saved with the run)",
                       default_name=pathlib.Path(cfg.scene).stem), scene_text


def load_eval_scenes(cfg: TrainConfig, texts: dict[str, str] | None = None) -> dict[str, tuple]:
    """`cfg.eval_scenes` as {name: (Scene, TOML text)}, in order: each entry a scene file, a
    name in scenes/ or a suite (`scene.suite_scenes`: its files in name order), named by its
    file's stem; or the copies a run saved (`texts`, checkpoint metadata `eval_scenes_toml`),
    so that a resumed run evaluates on the corridors it began with. Raises SceneError naming
    the entry: a missing or bad file, two scenes of one name, or, with `best_on =
    'eval_scenes'`, a scene for evaluation only (choosing checkpoints on it is tuning on it)."""
    if texts is not None:
        return {name: (scene.loads(text, f"eval_scenes: {name} (the copy saved with the run)", default_name=name), text)
                for name, text in texts.items()}
    paths = []
    for entry in cfg.eval_scenes:
        paths += [(entry, f) for f in scene.entry_scenes(entry)[1]]
    out = {}
    for entry, path in paths:
        name = path.stem
        if name in out:
            raise scene.SceneError(f"eval_scenes = {list(cfg.eval_scenes)}: two scenes named {name!r} "
                                   f"({entry!r} gives {path}); rename one")
        if cfg.best_on == "eval_scenes" and scene.evaluation_only(path) is not None:
            folder = scene.evaluation_only(path)
            raise scene.SceneError(f"best_on = 'eval_scenes' with eval_scenes entry {entry!r}: {path} is in {folder}, "
                                   "a suite for evaluation only, and choosing checkpoints on it tunes on it; choose "
                                   "on other corridors (e.g. a family of scenes/families/) or set best_on = 'scene'")
        out[name] = scene.load_with_text(path)
    return out


def load_encoder(cfg: TrainConfig):
    """The frozen depth encoder `cfg.encoder` names, checked against the run's camera; None
    without one. Raises ValueError (an unreadable checkpoint: EncoderCheckpointError) naming
    the path."""
    if cfg.encoder is None:
        return None
    if cfg.encoder == encoder_cache.AUTO:
        raise ValueError("encoder = 'auto' names no encoder until a run resolves it (training.runner.fit does; "
                         "jaxuav.encoder.cache.resolve for a config of your own)")
    frozen = encoder.frozen(cfg.encoder)
    if frozen.camera != cfg.env.camera:
        raise ValueError(f"encoder = {cfg.encoder!r}: trained on {frozen.camera.height} x {frozen.camera.width} frames "
                         f"of camera {F.to_dict(frozen.camera)}, but env.camera is {F.to_dict(cfg.env.camera)}")
    return frozen


def make_env(cfg: TrainConfig, source=None, privileged: bool | None = None):
    """The corridor environment of a config (observation mode, episode length, rewards, the
    frozen encoder) in its scene: `source` is a parsed `Scene`, or the TOML a run saved (or
    None) as `load_scene` reads it. Its episodes start at the paper's start (`spread_starts`
    is for training episodes alone: `make_train` applies it). Its observations hold the
    privileged entry where `privileged` says, by default where the critics read it
    (`net.critic_obs`); a policy flown alone needs none."""
    parsed = source if isinstance(source, scene.Scene) else load_scene(cfg, source)[0]
    if privileged is None:
        privileged = cfg.net.critic_obs == "privileged"
    return CorridorEnv(parsed, dataclasses.replace(cfg.env, spread_starts=0.0), encoder=load_encoder(cfg),
                       privileged=privileged)


def check_critic_obs(cfg: TrainConfig, env: Env) -> None:
    """A privileged critic needs an env whose observation holds 'privileged' (make_env's
    CorridorEnv does); ConfigError naming the field otherwise."""
    size = env.observation_size
    if cfg.net.critic_obs == "privileged" and not (isinstance(size, dict) and "privileged" in size):
        held = f"it holds {', '.join(size)}" if isinstance(size, dict) else f"it is one array of {size}"
        raise F.ConfigError([f"net.critic_obs = 'privileged': the env's observation has no 'privileged' entry "
                             f"({held}); build the CorridorEnv with privileged=True, or set net.critic_obs = 'actor'"])


def dict_obs(env: Env) -> Env:
    """`env`, its observation a dict (`DictObs` around an array one)."""
    return env if isinstance(env.observation_size, dict) else DictObs(env)


def evaluation_env(env: Env) -> Env:
    """The env that evaluations fly: `dict_obs(env)`, and for a CorridorEnv without the
    privileged entry, which the actor never reads (the critics are not flown) and which
    costs the clearance at every probe each decision."""
    env = dict_obs(env)
    return env.with_privileged(False) if isinstance(env, CorridorEnv) else env


def make_train(config: TrainConfig, env: Env | None = None, devices: int = 0) -> Trainer:
    """Build the pure functions of training; `env` defaults to the config's corridor (any
    brax Env with a dict or array observation will do). The drones are split over the first
    `devices` devices (0: all, `sharding.make_mesh`); a drone count that does not divide over
    them is refused (ConfigError). A config with `algo = 'ppo'` gets
    `training.ppo_program`'s trainer, of the same interface."""
    cfg = config
    if cfg.algo == "ppo":
        # Imported here: ppo_program builds on this module's env, evaluation and Trainer.
        from jaxuav.training import ppo_program
        return ppo_program.make_train(cfg, env, devices)
    mesh = SH.make_mesh(devices)
    refused = SH.refusal(cfg.num_drones, mesh.size)
    if refused:
        raise F.ConfigError([refused])
    base = make_env(cfg) if env is None else env
    # The bound the actor's tanh scales to: the env's `action_limit` (v_max m/s for a
    # CorridorEnv, 1 with its unit actions), 1 for a brax env that has none.
    v_max = float(getattr(base, "action_limit", 1.0))
    eval_env = evaluation_env(base)
    train_env = AutoReset(dict_obs(base))
    spread = cfg.env.spread_starts
    if (spread > 0.0 or cfg.demos) and not isinstance(base, CorridorEnv):
        what = f"env.spread_starts = {spread}" if spread > 0.0 else f"demos = {cfg.demos}"
        raise ValueError(f"{what}: only a CorridorEnv can start along its corridor or be flown by the expert")
    # Training episodes may start along the corridor; evaluation keeps the paper's start.
    episode_env = base.replace_config(spread_starts=spread) if spread > 0.0 else base
    if spread > 0.0:
        train_env = AutoReset(episode_env)
    sizes = derive(cfg, base.observation_size, base.action_size)
    check_critic_obs(cfg, base)
    nets = make_networks(sizes.network)
    init_sac, update = S.make_sac(nets, cfg.sac, base.action_size, v_max, rl=not cfg.dagger.imitation_only)
    n = cfg.num_drones
    # DAgger's labeller (training/dagger.py); step_drones runs it on each device's drones.
    teacher = DG.teacher(episode_env, cfg.dagger, n) if cfg.dagger.on else None
    length = sizes.sequence_length
    vstep = jax.vmap(train_env.step)
    D, SHARED = jax.sharding.PartitionSpec(SH.DRONES), jax.sharding.PartitionSpec()
    span = CU.levels(cfg.curriculum, base)
    vreset = SH.spread(mesh, CU.batched_reset(train_env, span), D, D)
    fetch = SH.gather_windows(mesh)
    split_batch = SH.split_batch(mesh, cfg.sac.batch_size)
    shardings = state_shardings(mesh, bool(cfg.demos), teacher is not None)

    def batch_memory(m, count):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (count,) + x.shape), m)

    def record_of(s: State, action, nxt: State):
        trunc = nxt.info["truncation"].astype(jnp.float32)
        return {
            "obs": s.obs,
            "first": s.info["first"] > 0,
            "last": s.done > 0,
            "action": action,
            "reward": nxt.reward.astype(jnp.float32),
            "terminated": nxt.done.astype(jnp.float32) * (1.0 - trunc),
            "truncated": trunc,
        }

    def act(actor, obs, first, memory, key, deterministic: bool):
        return P.act(nets, v_max, actor, obs, first, memory, key, deterministic)

    def fly_demos(key) -> R.Demos | None:
        """`cfg.demos` expert episodes from training's starts, as replay records."""
        if not cfg.demos:
            return None
        out = rollout(episode_env, expert_policy(episode_env), key, cfg.demos, cfg.env.max_steps,
                      record=lambda s, a, nxt: {**labelled(record_of(s, a, nxt), a, True), "next_obs": nxt.obs})
        recs = dict(out["records"])
        next_obs = recs.pop("next_obs")
        end = out["end_step"]
        final_obs = jax.tree.map(lambda x: x[jnp.arange(cfg.demos), end], next_obs)
        return R.demos_from_rollout(recs, final_obs, end, out["final"]["episode/success"], length)

    def labelled(record, expert_action, known):
        """The record with DAgger's label (the expert's action, and whether the drone had its
        plan), or as it is without DAgger."""
        if teacher is None:
            return record
        return {**record, "expert_action": expert_action, "expert_valid": jnp.asarray(known)}

    def init(key) -> TrainState:
        k_env, k_sac, k_run = jax.random.split(key, 3)
        env_state = vreset(jax.random.split(k_env, n))
        one = jax.tree.map(lambda x: x[0], env_state)
        no_action = jnp.zeros(base.action_size, jnp.float32)
        example = labelled(record_of(one, no_action, one), no_action, True)
        window = jax.tree.map(lambda x: jnp.broadcast_to(x, (length,) + jnp.shape(x)), example)
        return TrainState(
            sac=init_sac(k_sac, window),
            env=env_state,
            memory=batch_memory(nets.actor_init_memory(), n),
            replay=R.init(example, sizes.replay_capacity, n),
            # Its own stream, so that a run with demos keeps the same env, networks and actions.
            demos=fly_demos(jax.random.fold_in(key, 0x64656D6F)),
            key=k_run,
            iteration=jnp.int32(0),
            env_steps=jnp.int32(0),
            teacher=teacher.init(env_state) if teacher is not None else None,
        )

    def learn(sac_state, buf, demos, key, bc_weight):
        def one(c, k):
            ks, ku = jax.random.split(k)
            batch = split_batch(R.sample_mixed(buf, demos, ks, cfg.sac.batch_size, sizes.demo_batch, length, fetch))
            c, m = update(c, batch, ku, bc_weight)
            return c, m

        sac_state, ms = jax.lax.scan(one, sac_state, jax.random.split(key, cfg.sac.grad_updates_per_step))
        # The mean of the G updates' metrics, not the last update's alone.
        return sac_state, jax.tree.map(lambda x: jnp.mean(x, axis=0), ms)

    def step_drones(actor, s: State, memory, keys, a_rand, exploring, buf: R.Replay, plans, take):
        """Act, step and store for a share of the drones (all of them on one device); with
        DAgger, label them first (each device plans its own drones) and fly the mixture."""
        first = s.info["first"] > 0
        a_pi, memory = jax.vmap(lambda o, f, m, k: act(actor, o, f, m, k, cfg.dagger.imitation_only))(
            s.obs, first, memory, keys)
        a_expert = known = None
        if teacher is not None:
            # From the true state (the layout, the physics' position), not the observation.
            plans, a_expert, known = teacher.label(plans, s)
            a_pi = DG.mix(take, a_pi, a_expert, known)
        action = jnp.where(exploring, a_rand, a_pi)
        nxt = vstep(s, action)
        return nxt, memory, R.add(buf, labelled(record_of(s, action, nxt), a_expert, known)), plans

    replay_spec = R.Replay(data=jax.sharding.PartitionSpec(None, SH.DRONES), ptr=SHARED, size=SHARED)
    step_drones = SH.spread(mesh, step_drones, (SHARED, D, D, D, D, SHARED, replay_spec, D, D),
                            (D, D, replay_spec, D))

    def iteration(carry, _):
        ts, log = carry
        key, k_act, k_rand, k_learn = jax.random.split(ts.key, 4)
        exploring = ts.env_steps < cfg.random_steps
        a_rand = jax.random.uniform(k_rand, (n, base.action_size), minval=-v_max, maxval=v_max)
        bc_weight, beta, take = 0.0, None, None
        if teacher is not None:
            bc_weight, beta = DG.schedule(cfg.dagger, ts.env_steps)
            # Drawn for every drone here, as a_rand is, so that any device count flies the same mixture.
            take = DG.turns(jax.random.fold_in(k_act, 1), beta, n)
        nxt, memory, buf, plans = step_drones(ts.sac.actor, ts.env, ts.memory, jax.random.split(k_act, n), a_rand,
                                              exploring, ts.replay, ts.teacher, take)
        # Table 4's training start: updates begin once the replay holds random_steps
        # transitions. A fresh run has them when exploring ends; a resume whose checkpoint
        # left the replay out refills it with the policy's own flights before learning again.
        filled = buf.size * n >= min(cfg.random_steps, sizes.replay_capacity * n)
        ready = (~exploring) & filled & R.can_sample(buf, length) & (cfg.sac.grad_updates_per_step > 0)
        if cfg.sac.grad_updates_per_step > 0:
            # The skipped branch's zeros need the metrics' shapes: jitted, `learn` is traced
            # once for both, where tracing it again costs seconds of every start-up.
            learn_once = jax.jit(learn)
            shapes = jax.eval_shape(learn_once, ts.sac, buf, ts.demos, k_learn, bc_weight)[1]
            skip = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
            sac_state, losses = jax.lax.cond(ready, lambda: learn_once(ts.sac, buf, ts.demos, k_learn, bc_weight),
                                             lambda: (ts.sac, skip))
        else:
            sac_state, losses = ts.sac, {}
        ended = nxt.done > 0
        # Read from the env's states alone, after the learner: the log changes nothing it computes.
        log = EL.append(log, ended, EL.columns(nxt.metrics, nxt.done, nxt.info["truncation"], ts.env_steps + n,
                                               jnp.arange(n, dtype=jnp.int32)))
        ep = {f"episode/{k}": jnp.sum(jnp.where(ended, nxt.metrics.get(f"episode/{k}", jnp.zeros_like(nxt.reward)), 0.0))
              for k in EPISODE_KEYS}
        out = {
            "episodes": jnp.sum(ended.astype(jnp.float32)),
            # A step that only resets (AutoReset: reward 0, its action ignored) is not a flight step.
            "flown": jnp.sum(1.0 - nxt.info["first"]),
            "reward": jnp.sum(jnp.where(nxt.info["first"] > 0, 0.0, nxt.reward)),
            "learning": ready.astype(jnp.float32),
            **ep,
            **losses,
            **({"train/dagger_beta": beta} if teacher is not None else {}),
        }
        if span is not None:
            out.update(jax.tree.map(jnp.sum, CU.judged(nxt, ended)))
        ts = ts.replace(sac=sac_state, env=nxt, memory=memory, replay=buf, key=key,
                        iteration=ts.iteration + 1, env_steps=ts.env_steps + n, teacher=plans)
        return (ts, log), out

    def run_chunk(ts: TrainState):
        log = EL.empty(sizes.episode_capacity, ts.env.metrics)
        (ts, log), outs = jax.lax.scan(iteration, (ts, log), None, length=cfg.iters_per_chunk)
        episodes = jnp.sum(outs["episodes"])
        m = {
            EPISODE_LOG: log,
            "chunk/episodes": episodes,
            "chunk/reward_per_step": jnp.sum(outs["reward"]) / jnp.maximum(jnp.sum(outs["flown"]), 1.0),
            "chunk/learning_fraction": jnp.mean(outs["learning"]),
        }
        for k in EPISODE_KEYS:
            m[f"episode/{k}"] = jnp.sum(outs[f"episode/{k}"]) / jnp.maximum(episodes, 1.0)
        learned = jnp.maximum(jnp.sum(outs["learning"]), 1.0)
        for k, v in outs.items():
            if k.startswith("train/"):
                m[k] = jnp.sum(v * outs["learning"]) / learned
        if span is not None:
            env, level = CU.advance(cfg.curriculum, ts.env, outs, span)
            ts, m = ts.replace(env=env), {**m, **level}
        return ts, m

    return jitted_trainer(cfg, sizes, train_env, eval_env, nets, v_max, init, run_chunk, act, mesh, shardings)


def jitted_trainer(cfg: TrainConfig, sizes: Derived, env: Env, eval_env: Env, nets, v_max: float, init: Callable,
                   run_chunk: Callable, act: Callable, mesh, shardings) -> Trainer:
    """The Trainer of a learner's pure `init` and `run_chunk` (SAC's here, PPO's in
    ppo_program.py), jitted once each: the state placed by `shardings` and donated to the
    chunk, the chunk's metrics replicated, and the evaluation's rollouts; and on one device
    `run_chunks`, run_chunk vmapped over seeds (its `lax.cond`s then compute both branches
    and select, so each seed's values are its own run's)."""
    jit = functools.partial(jax.jit, compiler_options=compiler_options(cfg))
    return Trainer(
        config=cfg, sizes=sizes, env=env, eval_env=eval_env, nets=nets, v_max=v_max,
        init=jit(init, out_shardings=shardings),
        run_chunk=jit(run_chunk, donate_argnums=0, in_shardings=(shardings,),
                      out_shardings=(shardings, SH.replicated(mesh))),
        evaluate=jit(make_evaluate(cfg, nets, v_max, eval_env)),
        act=act,
        mesh=mesh,
        shardings=shardings,
        run_chunks=jit(jax.vmap(run_chunk), donate_argnums=0) if mesh.size == 1 else None,
    )


def compiler_options(cfg: TrainConfig) -> dict | None:
    """XLA's options for the run's programs (jax.jit's `compiler_options`), from `cfg.gemm`:
    'cublas' turns the GPU compiler's Triton GEMM fusions off, which the CPU's compiler
    accepts and ignores. None: XLA's defaults."""
    return {"xla_gpu_enable_triton_gemm": False} if cfg.gemm == "cublas" else None


def make_evaluate(cfg: TrainConfig, nets, v_max: float, eval_env: Env) -> Callable:
    """`evaluate(actor, key) -> metrics`, not jitted: the deterministic policy of `nets`
    flies `cfg.eval_episodes` episodes of `eval_env` in parallel, metrics at each one's first
    done (`envs.rollout.rollout`, which stops when the last episode ends). `make_train` jits
    it for the training scene, `scene_evaluations` for each of `cfg.eval_scenes`."""

    def evaluate(actor, key):
        out = rollout(eval_env, P.deterministic_policy(nets, actor, v_max), key, cfg.eval_episodes,
                      cfg.env.max_steps)
        final = out["final"]
        m = {f"eval/{k.split('/', 1)[1]}": jnp.mean(v) for k, v in final.items() if k.startswith("episode/")}
        # The return of the first episode, whatever metrics the env reports (brax envs too).
        m["eval/return"] = jnp.mean(out["return"])
        if "episode/success" in final:
            m["eval/success_rate"] = jnp.mean(final["episode/success"])
        if "episode/obstacles_passed" in final:
            m["eval/first_obstacle_rate"] = jnp.mean((final["episode/obstacles_passed"] >= 1).astype(jnp.float32))
        if "episode/time_to_goal" in final and "episode/success" in final:
            # Over the episodes that reached the goal (failures hold 0); `fit` drops it when none did.
            won = final["episode/success"]
            m["eval/time_to_goal"] = jnp.sum(final["episode/time_to_goal"] * won) / jnp.maximum(jnp.sum(won), 1.0)
        m["eval/ended_fraction"] = jnp.mean(out["ended"].astype(jnp.float32))
        m["eval/decisions"] = out["decisions"].astype(jnp.float32)
        image = out["last"].obs.get("image")
        if image is not None:
            # The last frame the first failed episode (else the first episode) acted on: what the
            # policy saw before it crashed, at no cost (a slice of the rollout's final states).
            failed = final["episode/success"] == 0 if "episode/success" in final else jnp.ones(image.shape[0], bool)
            m[EVAL_FRAME] = image[jnp.argmax(failed)]
        return m

    return evaluate


def scene_evaluations(trainer: Trainer, scenes: dict[str, tuple]) -> Callable:
    """`evaluate(actor, key) -> metrics` over `scenes` (`load_eval_scenes`): each corridor
    flown by `make_evaluate`'s rollout with the run's env config and evaluation episodes, in a
    program of its own (a world's geoms are constants of its program), all compiled at the
    first evaluation. Per corridor NAME,
    `eval_scenes/NAME/success_rate`, `.../obstacles_passed`, `.../collision` and, where an
    episode reached the goal, `.../time_to_goal`; and over the corridors, the means
    `eval_scenes/success_rate`, `eval_scenes/collision` and `eval_scenes/obstacles_passed_share`
    (each corridor's obstacles passed over its obstacle count, so that corridors of 4 and 8
    obstacles weigh alike). Host side: a loop over the corridors between chunks."""
    cfg = trainer.config
    flights = {}
    for name, (parsed, _) in scenes.items():
        env = evaluation_env(make_env(cfg, parsed))
        obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
        want = jax.eval_shape(trainer.eval_env.reset, jax.random.PRNGKey(0)).obs
        shapes = jax.tree.map(lambda x: x.shape, obs)
        if shapes != jax.tree.map(lambda x: x.shape, want):
            raise ValueError(f"eval_scenes: {name} gives observations {shapes}, the policy reads "
                             f"{jax.tree.map(lambda x: x.shape, want)}")
        flights[name] = (jax.jit(make_evaluate(cfg, trainer.nets, trainer.v_max, env),
                                 compiler_options=compiler_options(cfg)), len(parsed.obstacles))
    compiled = {}

    def evaluate(actor, key) -> dict:
        if not compiled:
            # Every corridor's program at the first evaluation, XLA's compiles in threads: they
            # run outside the GIL, so a host of many cores compiles the corridors side by side.
            with concurrent.futures.ThreadPoolExecutor(min(len(flights), os.cpu_count() or 1)) as pool:
                lowered = {name: fly.lower(actor, key) for name, (fly, _) in flights.items()}
                compiled.update(zip(lowered, pool.map(lambda low: low.compile(), lowered.values())))
        m, shares = {}, []
        for name, (_, obstacles) in flights.items():
            e = jax.device_get(compiled[name](actor, key))
            for k in ("success_rate", "obstacles_passed", "collision"):
                m[f"eval_scenes/{name}/{k}"] = float(e[f"eval/{k}"])
            if float(e["eval/success_rate"]) > 0.0:
                m[f"eval_scenes/{name}/time_to_goal"] = float(e["eval/time_to_goal"])
            shares.append(float(e["eval/obstacles_passed"]) / obstacles if obstacles else 1.0)
        for k in ("success_rate", "collision"):
            m[f"eval_scenes/{k}"] = sum(m[f"eval_scenes/{n}/{k}"] for n in flights) / len(flights)
        m["eval_scenes/obstacles_passed_share"] = sum(shares) / len(shares)
        return m

    return evaluate
