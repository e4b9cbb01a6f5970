"""GTrXL-SAC / MLP-SAC training loop, entirely under jit (paper Algorithm 1, Table 4).

    trainer = make_train(config)            # builds env, networks, SAC; nothing compiled yet
    state = trainer.init(key)               # TrainState: SAC + env + actor memory + replay
    state, metrics = trainer.run_chunk(state)
    eval_metrics = trainer.evaluate(state.sac.actor, key)

Jit nesting (the one place it is written down):

    run_chunk = jit(scan over `iters_per_chunk` iterations, donate the TrainState) of
        iteration = { act:    vmap over drones of actor_step (one GTrXL step with carried
                              memory) -> tanh-Gaussian sample, or uniform random actions
                              while env_steps < random_steps;
                      env:    vmap over drones of AutoReset(env).step (K physics substeps
                              under lax.scan inside `flight.fly`);
                      store:  replay.add of the record for all drones;
                      learn:  lax.cond(ready: past random_steps and the replay
                              holding as many, scan over G gradient updates of
                              { replay.sample (burn_in + eta + n_step records per window)
                                -> vmap over windows of the SAC losses
                                -> optax steps -> soft target update }) }
    evaluate  = jit(vmap over episodes of reset, while_loop of the deterministic policy
                until every episode has ended or max_episode_steps)
    Python: a loop over chunks only, for logging, evaluation, NaN checks and checkpoints
    (`fit`; a checkpoint is written on a background thread); nothing inside a chunk returns
    to Python.

The trainer accepts any brax `Env` whose observation is an array (taken as 'state') or a
dict of arrays; `AutoReset` adds the deferred reset that keeps each episode's last
observation for the replay, so termination (no bootstrap) and truncation (bootstrap) stay
apart from the env through the replay to the critic target.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import pathlib
import signal
import sys
import threading
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from flax import struct

from jaxuav import replay as R
from jaxuav import sac as S
from jaxuav.config import TrainConfig
from jaxuav.networks import NetworkConfig, make_networks

EPISODE_KEYS = ("return", "success", "collision", "steps", "obstacles_passed", "path_length", "min_clearance")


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
    sac: S.SACState
    env: State  # batched over drones
    memory: Any  # actor memory, batched over drones
    replay: R.Replay
    key: jax.Array
    iteration: jax.Array
    env_steps: jax.Array


@dataclasses.dataclass(frozen=True)
class Trainer:
    config: TrainConfig
    env: Env  # AutoReset-wrapped, per drone
    eval_env: Env  # per episode, no auto reset
    nets: Any
    v_max: float
    init: Callable
    run_chunk: Callable
    evaluate: Callable
    act: Callable  # (actor params, obs, first, memory, key, deterministic) per drone


def network_config(cfg: TrainConfig, env: Env) -> NetworkConfig:
    """The agent's static sizes for `env`; the GTrXL's feed-forward width is 4 d_model (gtrxl.py)."""
    size = env.observation_size
    hw = tuple(size["image"]) if isinstance(size, dict) and "image" in size else tuple(cfg.image_hw)
    return NetworkConfig(
        agent=cfg.agent, obs=cfg.obs, image_hw=hw, d_model=cfg.d_model, num_heads=cfg.num_heads,
        num_layers=cfg.num_layers, mem_len=cfg.window, ff_dim=4 * cfg.d_model, action_dim=env.action_size,
        mlp_hidden=cfg.mlp_hidden, dtype=cfg.dtype, scan_layers=cfg.scan_layers, cnn_chunk=cfg.cnn_chunk,
        cnn_conv=cfg.cnn_conv, share_critic_cnn=cfg.share_critic_cnn, actor_reads_critic_cnn=cfg.actor_reads_critic_cnn,
    )


def load_scene(cfg: TrainConfig, scene_text: str | None = None):
    """The run's scene, parsed and checked, with the TOML text the run keeps (scene.toml,
    checkpoint metadata): from the file `cfg.scene` names, or from `scene_text`, the copy a run
    saved, so that resuming or evaluating a run flies its own corridor whatever became of that
    file. Raises SceneError naming which."""
    from jaxuav import scene

    if scene_text is None:
        return scene.load_with_text(cfg.scene)
    # An error in the copy is the copy's, not the file's, which may have changed since.
    return scene.loads(scene_text, f"{cfg.scene} (the copy saved with the run)",
                       default_name=pathlib.Path(cfg.scene).stem), scene_text


def make_env(cfg: TrainConfig, source=None):
    """The corridor environment of a config (observation mode, episode length, rewards) in
    its scene: `source` is a parsed `Scene`, or the TOML a run saved (or None) as
    `load_scene` reads it."""
    from jaxuav import camera
    from jaxuav import env as E
    from jaxuav import scene

    cam = camera.Camera(height=cfg.image_hw[0], width=cfg.image_hw[1])
    parsed = source if isinstance(source, scene.Scene) else load_scene(cfg, source)[0]
    return E.CorridorEnv(parsed, E.EnvConfig(obs=cfg.obs, camera=cam, max_steps=cfg.max_episode_steps, rewards=cfg.rewards))


def make_train(config: TrainConfig, env: Env | None = None) -> Trainer:
    """Build the pure functions of training; `env` defaults to the config's corridor."""
    from jaxuav.env import AutoReset

    cfg = config
    base = make_env(cfg) if env is None else env
    v_max = float(getattr(base, "v_max", 1.0))
    eval_env = base if isinstance(base.observation_size, dict) else DictObs(base)
    train_env = AutoReset(eval_env)
    if cfg.spread_starts > 0.0:
        from jaxuav.env import CorridorEnv

        if not isinstance(base, CorridorEnv):
            raise ValueError(f"spread_starts = {cfg.spread_starts}: only a CorridorEnv can start along its corridor")
        # Training episodes may start along the corridor; evaluation keeps the paper's start.
        train_env = AutoReset(base.replace_config(spread_starts=cfg.spread_starts))
    nets = make_networks(network_config(cfg, base))
    init_sac, update = S.make_sac(nets, cfg.sac, base.action_size, v_max)
    n = cfg.num_drones
    length = cfg.sequence_length
    vstep = jax.vmap(train_env.step)
    vreset = jax.vmap(train_env.reset)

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
        (mean, log_std), memory = nets.actor_step(actor, obs, first, memory)
        if deterministic:
            return nets.deterministic_action(mean, v_max), memory
        a, _ = nets.sample_action(key, mean, log_std, v_max)
        return a, memory

    def init(key) -> TrainState:
        k_env, k_sac, k_run = jax.random.split(key, 3)
        env_state = vreset(jax.random.split(k_env, n))
        one = jax.tree.map(lambda x: x[0], env_state)
        example = record_of(one, jnp.zeros(base.action_size, jnp.float32), one)
        window = jax.tree.map(lambda x: jnp.broadcast_to(x, (length,) + jnp.shape(x)), example)
        return TrainState(
            sac=init_sac(k_sac, window),
            env=env_state,
            memory=batch_memory(nets.actor_init_memory(), n),
            replay=R.init(example, cfg.replay_capacity, n),
            key=k_run,
            iteration=jnp.int32(0),
            env_steps=jnp.int32(0),
        )

    def learn(sac_state, buf, key):
        def one(c, k):
            ks, ku = jax.random.split(k)
            batch = R.sample(buf, ks, cfg.sac.batch_size, length)
            c, m = update(c, batch, ku)
            return c, m

        sac_state, ms = jax.lax.scan(one, sac_state, jax.random.split(key, cfg.sac.grad_updates_per_step))
        # The mean of the G updates' metrics, not the last update's alone.
        return sac_state, jax.tree.map(lambda x: jnp.mean(x, axis=0), ms)

    def iteration(ts: TrainState, _):
        key, k_act, k_rand, k_learn = jax.random.split(ts.key, 4)
        s = ts.env
        first = s.info["first"] > 0
        a_pi, memory = jax.vmap(lambda o, f, m, k: act(ts.sac.actor, o, f, m, k, False))(
            s.obs, first, ts.memory, jax.random.split(k_act, n))
        a_rand = jax.random.uniform(k_rand, a_pi.shape, minval=-v_max, maxval=v_max)
        exploring = ts.env_steps < cfg.random_steps
        action = jnp.where(exploring, a_rand, a_pi)
        nxt = vstep(s, action)
        buf = R.add(ts.replay, record_of(s, action, nxt))
        # Table 4's training start: updates begin once the replay holds random_steps
        # transitions. A fresh run has them when exploring ends; a resume whose checkpoint
        # left the replay out refills it with the policy's own flights before learning again.
        filled = buf.size * n >= min(cfg.random_steps, cfg.replay_capacity * n)
        ready = (~exploring) & filled & R.can_sample(buf, length) & (cfg.sac.grad_updates_per_step > 0)
        if cfg.sac.grad_updates_per_step > 0:
            shapes = jax.eval_shape(learn, ts.sac, buf, k_learn)[1]
            skip = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
            sac_state, losses = jax.lax.cond(ready, lambda: learn(ts.sac, buf, k_learn), lambda: (ts.sac, skip))
        else:
            sac_state, losses = ts.sac, {}
        ended = nxt.done > 0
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
        }
        ts = ts.replace(sac=sac_state, env=nxt, memory=memory, replay=buf, key=key,
                        iteration=ts.iteration + 1, env_steps=ts.env_steps + n)
        return ts, out

    def run_chunk(ts: TrainState):
        ts, outs = jax.lax.scan(iteration, ts, None, length=cfg.iters_per_chunk)
        episodes = jnp.sum(outs["episodes"])
        m = {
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
        return ts, m

    def evaluate(actor, key):
        """Deterministic policy, `eval_episodes` episodes in parallel, metrics at first done.

        The rollout stops at the decision where the last of its episodes ends (at most
        `max_episode_steps`): on the GPU a decision of 64 drones costs about what one of 2,048
        does, so the evaluation's time is its number of decisions, and a corridor flown to the
        goal or a crash ends well before the step limit."""
        e = cfg.eval_episodes
        s0 = jax.vmap(eval_env.reset)(jax.random.split(key, e))
        mem0 = batch_memory(nets.actor_init_memory(), e)
        first0 = jnp.ones(e, bool)

        def body(c):
            t, s, mem, first, ended, final, ret = c
            a, mem = jax.vmap(lambda o, f, m: act(actor, o, f, m, None, True))(s.obs, first, mem)
            s2 = jax.vmap(eval_env.step)(s, a)
            ret = ret + jnp.where(ended, 0.0, s2.reward)
            new = (s2.done > 0) & ~ended
            final = jax.tree.map(lambda f, v: jnp.where(new, v, f), final, s2.metrics)
            return t + 1, s2, mem, jnp.zeros(e, bool), ended | new, final, ret

        def running(c):
            t, ended = c[0], c[4]
            return (t < cfg.max_episode_steps) & ~jnp.all(ended)

        init_final = jax.tree.map(jnp.zeros_like, s0.metrics)
        carry = (jnp.int32(0), s0, mem0, first0, jnp.zeros(e, bool), init_final, jnp.zeros(e))
        t, s, _, _, ended, final, ret = jax.lax.while_loop(running, body, carry)
        final = jax.tree.map(lambda f, v: jnp.where(ended, f, v), final, s.metrics)
        out = {f"eval/{k.split('/', 1)[1]}": jnp.mean(v) for k, v in final.items() if k.startswith("episode/")}
        # The return of the first episode, whatever metrics the env reports (brax envs too).
        out["eval/return"] = jnp.mean(ret)
        if "episode/success" in final:
            out["eval/success_rate"] = jnp.mean(final["episode/success"])
        if "episode/obstacles_passed" in final:
            out["eval/first_obstacle_rate"] = jnp.mean((final["episode/obstacles_passed"] >= 1).astype(jnp.float32))
        if "episode/time_to_goal" in final and "episode/success" in final:
            # Over the episodes that reached the goal (failures hold 0); `fit` drops it when none did.
            won = final["episode/success"]
            out["eval/time_to_goal"] = jnp.sum(final["episode/time_to_goal"] * won) / jnp.maximum(jnp.sum(won), 1.0)
        out["eval/ended_fraction"] = jnp.mean(ended.astype(jnp.float32))
        out["eval/decisions"] = t.astype(jnp.float32)
        return out

    return Trainer(
        config=cfg, env=train_env, eval_env=eval_env, nets=nets, v_max=v_max,
        init=jax.jit(init),
        run_chunk=jax.jit(run_chunk, donate_argnums=0),
        evaluate=jax.jit(evaluate),
        act=act,
    )


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is kept."""


def check_finite(metrics: dict, where: str) -> None:
    bad = [k for k, v in metrics.items() if k.startswith("train/") and not math.isfinite(float(v))]
    if bad:
        raise TrainingDiverged(
            f"non-finite {', '.join(bad)} at {where}; training stopped, the last good checkpoint is kept"
        )


def _eval_key(cfg: TrainConfig, chunk: int):
    # Evaluation draws are a function of seed and chunk alone, so a resumed run evaluates
    # on the same episodes as an uninterrupted one.
    return jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1_000_003), chunk)


def resume_config(out, total_steps: int | None = None) -> tuple[TrainConfig, dict]:
    """The config and metadata a resume of the run in `out` continues from (its last
    checkpoint's), with `total_steps` when given: no fewer than the run has done."""
    from jaxuav import checkpoint as ckpt

    cfg, meta = ckpt.read_config(out, "last")
    # Here so that a resume blocked by an unfinished step fails before minutes of compile;
    # the Checkpointer checks again just before the first write, for fresh runs too.
    ckpt.check_finished(out)
    if total_steps is None:
        return cfg, meta
    if total_steps < int(meta["env_steps"]):
        raise ValueError(f"total_steps = {total_steps}: the run in {out} is already at {meta['env_steps']} env steps")
    return dataclasses.replace(cfg, total_steps=total_steps), meta


def read_metrics(path) -> list[dict]:
    """The rows of a run's metrics.jsonl ([] when there is none). An unfinished last line (a
    run killed while writing it) is dropped with a warning; any other bad line is refused with
    its file and line number."""
    import json

    path = pathlib.Path(path)
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if not isinstance(row, dict) or not isinstance(row.get("chunk"), int):
                raise ValueError("not a row of a chunk")
        except ValueError as e:
            if i == len(lines) - 1 and not text.endswith("\n"):
                print(f"warning: {path}: line {i + 1} was cut off mid-write; dropped", file=sys.stderr)
                break
            raise ValueError(f"{path}: line {i + 1} is not a metrics row ({e})") from None
        rows.append(row)
    return rows


def fit(cfg: TrainConfig, out, resume: bool = False, progress: Callable | None = None, env: Env | None = None,
        time_limit_s: float | None = None, total_steps: int | None = None, scene=None):
    """Train `cfg` into run directory `out` (config.json, metrics.jsonl, checkpoints, curves.png).

    With `resume`, the config and state come from the run's last checkpoint and training
    continues where it stopped; the same seed then gives the same metrics as a run that was
    never interrupted when the replay is part of the checkpoint (`checkpoint.includes_replay`).
    `total_steps` with `resume` trains on to that many env steps instead of the run's own
    total (the one config field a resume may change: it shapes nothing). `wall_s` in the
    metrics counts on from the resumed run's last row, so it is the run's time over all its
    sessions, up to the end of the row's evaluation; `env_steps_per_s` is the chunk's env steps
    over the wall-clock since the previous row (its evaluation, checkpoint and logging
    included; the first chunk's includes the compile). `time/chunk_s` and `time/eval_s` are
    the training chunk's and the evaluation's own seconds, for where the time goes.

    Training stops early, with an evaluation and a checkpoint at the chunk where it stops and
    `stopped` in that chunk's row, at the first chunk that ends `time_limit_s` seconds into
    this call (compiling included) or after an interrupt (Ctrl-C: the chunk on the device
    finishes first, since a running XLA program cannot be stopped; a Ctrl-C after that raises
    KeyboardInterrupt, keeping the checkpoints saved so far). `resume` continues it. Raises
    TrainingDiverged on a non-finite loss, before that state is saved.

    `scene` is the run's `(Scene, text)` as `load_scene` returns it, for a caller that has
    read and checked it already (train.py does, before its banner); without `env`, fit reads it.
    """
    import json

    from jaxuav import checkpoint as ckpt
    from jaxuav import config as C

    out = pathlib.Path(out)
    start_chunk = 0
    scene_text = None
    if resume:
        cfg, meta = resume_config(out, total_steps)
        start_chunk = int(meta["chunk"]) + 1
        scene_text = meta.get("scene_toml")
    if env is None:
        # The run keeps its scene's text (scene.toml, checkpoint metadata): an edited or moved
        # file changes nothing for its resume or its evaluation.
        parsed, scene_text = scene if scene is not None else load_scene(cfg, scene_text)
        env = make_env(cfg, parsed)
    trainer = make_train(cfg, env)  # a bad scene or config fails here, before the run directory is touched
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{out}: cannot create the run directory ({e.strerror or e})") from None
    key = jax.random.PRNGKey(cfg.seed)
    ts = trainer.init(key)
    (device,) = jax.tree.leaves(ts)[0].devices()  # where init put it: JAX's default device
    with_replay = ckpt.includes_replay(cfg, ts)
    metrics_path = out / "metrics.jsonl"
    rows = []
    if resume:
        try:
            tree, _ = ckpt.restore(out, ckpt.abstract_target(cfg, ts), "last")
        except ckpt.CheckpointError as e:
            d, step = ckpt.resolve(out, "last")
            older = [s for s in ckpt.checkpoint_steps(d) if s < step]
            if not older:
                raise
            raise ckpt.CheckpointError(f"{e}; to resume from the one before, move {d / str(step)} aside "
                                       f"(the run then goes on from env step {older[-1]})") from None
        ts = ts.replace(**tree)
        rows = [r for r in read_metrics(metrics_path) if r["chunk"] < start_chunk]
    # Every leaf committed to one device, fresh or restored. Orbax commits what it restores
    # but leaves the MJX state's empty arrays uncommitted, and that mix made the second chunk
    # compile run_chunk again; and committed inputs lower to another program than the
    # uncommitted ones of a fresh init, so a resume compiled run_chunk anew where the
    # persistent cache holds the fresh run's (14 of a resume's 24 s on the 2-core CPU).
    ts = jax.device_put(ts, device)
    saver = ckpt.Checkpointer(out, cfg.keep_checkpoints)
    # Only now, with the checkpoint restored and the run's files readable, is anything of the
    # run directory written: a refused resume leaves it as it was.
    (out / "config.json").write_text(C.to_json(cfg))
    if scene_text is not None:
        (out / "scene.toml").write_text(scene_text)
    n_chunks = cfg.iterations // cfg.iters_per_chunk
    metrics_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    steps0 = int(ts.env_steps)
    writer = _tensorboard(out, purge_after=steps0 if resume else None)
    wall0 = rows[-1]["wall_s"] if rows else 0.0
    t0 = t_prev = time.perf_counter()
    try:
        with _interruptible() as interrupt:
            for c in range(start_chunk, n_chunks):
                t_chunk = time.perf_counter()
                ts, m = trainer.run_chunk(ts)
                m = {k: float(v) for k, v in jax.device_get(m).items()}
                check_finite(m, f"chunk {c} (env step {int(ts.env_steps)})")
                if m["chunk/learning_fraction"] == 0.0:  # random actions: no update, so no losses to report
                    m = {k: v for k, v in m.items() if not k.startswith("train/")}
                env_steps = int(ts.env_steps)
                now = time.perf_counter()
                stopped = ("time_limit" if time_limit_s is not None and now - t0 >= time_limit_s
                           else "interrupt" if interrupt.requested else None)
                row = {"chunk": c, "env_steps": env_steps, **m, "time/chunk_s": now - t_chunk}
                meta = None
                if (c + 1) % cfg.eval_every == 0 or c == n_chunks - 1 or stopped:
                    e = {k: float(v) for k, v in jax.device_get(trainer.evaluate(ts.sac.actor, _eval_key(cfg, c))).items()}
                    if e.get("eval/success_rate") == 0.0:
                        e.pop("eval/time_to_goal", None)
                    row.update(e)
                    row["time/eval_s"] = time.perf_counter() - now
                    meta = {"config": C.to_dict(cfg), "chunk": c, "env_steps": env_steps, "eval": e,
                            "replay": with_replay}
                    if scene_text is not None:
                        meta["scene_toml"] = scene_text
                    row["best"] = saver.beats_best(ckpt.eval_score(e))
                if stopped and c < n_chunks - 1:
                    row["stopped"] = stopped
                # The wall-clock after the evaluation, and the rate over everything since the
                # previous row (its checkpoint and logging too): what a user waits for.
                now = time.perf_counter()
                row["wall_s"] = round(wall0 + now - t0, 3)
                row["env_steps_per_s"] = cfg.env_steps_per_chunk / max(now - t_prev, 1e-9)
                t_prev = now
                rows.append(row)
                # The row before its checkpoint: a run killed in between resumes from the
                # previous checkpoint and drops this row, where the other order would leave a
                # checkpoint whose row was never written.
                with metrics_path.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                if meta is not None:
                    saver.save(env_steps, ckpt.state_tree(ts, with_replay), meta, ckpt.eval_score(e))
                if writer is not None:
                    for k, v in row.items():
                        if isinstance(v, float) and "/" in k:
                            writer.add_scalar(k, v, env_steps)
                if progress is not None:
                    progress(row, n_chunks)
                if stopped:
                    break
    finally:
        saver.close()
        if writer is not None:
            writer.close()
    return ts, rows


class _Interrupt:
    requested = False


@contextlib.contextmanager
def _interruptible():
    """The first SIGINT asks the loop to stop at the end of the chunk (with a checkpoint); the
    handler then steps aside, so a second one raises KeyboardInterrupt as usual. Outside the
    main thread, where no handler can be set, SIGINT keeps its usual meaning."""
    flag = _Interrupt()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        flag.requested = True
        signal.signal(signal.SIGINT, previous)
        print("\ninterrupt: stopping after this chunk, with an evaluation and a checkpoint "
              "(Ctrl-C again to stop without them)", file=sys.stderr, flush=True)

    signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def _tensorboard(out, purge_after: int | None = None):
    """A TensorBoard writer when tensorboardX is installed. A resumed run hides the events its
    first run wrote after the checkpoint it resumes from, as metrics.jsonl drops those rows."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"), purge_step=None if purge_after is None else purge_after + 1)
