"""The jitted training program of PPO and GTrXL-PPO (config `algo = 'ppo'`; agents/ppo.py).

    trainer = make_train(config)            # program.make_train hands a PPO config here
    state = trainer.init(key)               # PPOTrainState: PPO + env + actor and value memories
    state, metrics = trainer.run_chunk(state)
    eval_metrics = trainer.evaluate(state.actor, key)

The `Trainer` is program.py's, so `training.runner.fit`, checkpoints, metrics and eval.py take
a PPO run as they take a SAC one; the actor is the same network, so `agents.policy` and
`evaluation.restore` act on its checkpoints unchanged.

Jit nesting (the one place it is written down for PPO):

    run_chunk = jit(scan over iters_per_chunk / T PPO iterations, donate the state;
                    in and out shardings `ppo_state_shardings`) of
        iteration = { rollout: shard_map over the devices, each on its share of the drones, of
                        scan over T = ppo.rollout_steps decisions of
                        { vmap over drones of actor_step and the value's step (GTrXL: one
                          step each with its carried memory, forgotten at an episode's
                          `first`) -> tanh-Gaussian sample (u kept, log pi with the
                          Jacobian);
                          vmap over drones of AutoReset(env).step };
                      V of the state after the rollout (the value's step, its memory not kept);
                      GAE: backward scan over the T records (agents/ppo.gae);
                      update: scan over epochs of scan over minibatches of
                        { vmap over sequences of the actor's and the value's window path
                          replayed from the memories stored at the rollout's start -> the
                          clipped losses -> one optax step };
                      log: episodes.append of the T decisions' ended episodes (program.py's
                        episode log, in the chunk's metrics) }
    init      = jit(reset of every drone, network init, empty memories)
    evaluate  = program.make_evaluate's, jitted: the deterministic actor, as for SAC

GTrXL-PPO's update replays each drone's rollout as one sequence of T records from the actor's
and the value's memories at its first record (`GTrXL.window_from`), so the new policy's
log-probabilities at the update's first step are the acting policy's (the ratio starts at 1)
and an episode that began in an earlier rollout keeps its context. The memories are what the
acting parameters computed then; only the T steps inside the rollout are recomputed by the
parameters being trained (Transformer-XL's stop-gradient memory). A minibatch is
`ppo.minibatch_size / T` whole rollouts. The MLP has no memory: its rollout is cut into single
transitions, shuffled as in the usual PPO.

Sharding: env states and memories split along the drones as in program.py, parameters and
optimiser states replicated; the rollout runs per device (shard_map), and XLA partitions the
update (its minibatches gather drones from every device). Only one device has been run.
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct

from jaxuav import fields as F
from jaxuav.agents import policy as P
from jaxuav.agents import ppo as PPO
from jaxuav.agents.networks import make_networks, make_value_network, squashed_gaussian
from jaxuav.envs.corridor import AutoReset, CorridorEnv
from jaxuav.training import curriculum as CU
from jaxuav.training import episodes as EL
from jaxuav.training import sharding as SH
from jaxuav.training.config import TrainConfig, derive
from jaxuav.training.program import (EPISODE_KEYS, EPISODE_LOG, Trainer, check_critic_obs, dict_obs,
                                     evaluation_env, jitted_trainer, make_env)


@struct.dataclass
class PPOTrainState:
    # The key of the learner's state in a checkpoint (`checkpoint.state_tree`): ['ppo'].actor.
    AGENT: ClassVar[str] = "ppo"
    ppo: PPO.PPOState
    env: State  # batched over drones
    memory: Any  # the actor's memory, batched over drones
    value_memory: Any  # the value network's, batched over drones
    key: jax.Array
    iteration: jax.Array  # vectorised env steps taken
    env_steps: jax.Array

    @property
    def actor(self):
        return self.ppo.actor


def ppo_state_shardings(mesh) -> PPOTrainState:
    """Where each part of a PPOTrainState lies on `mesh` (a pytree prefix of the state)."""
    rep, drones = SH.replicated(mesh), SH.along(mesh)
    return PPOTrainState(ppo=rep, env=drones, memory=drones, value_memory=drones, key=rep, iteration=rep,
                         env_steps=rep)


def make_train(config: TrainConfig, env: Env | None = None, devices: int = 0) -> Trainer:
    """The pure functions of PPO training (see the module docstring); arguments as
    `program.make_train`'s."""
    cfg = config
    if cfg.algo != "ppo":
        raise F.ConfigError([f"algo = {cfg.algo!r}: ppo_program trains algo = 'ppo'"])
    mesh = SH.make_mesh(devices)
    refused = SH.refusal(cfg.num_drones, mesh.size)
    if refused:
        raise F.ConfigError([refused])
    base = make_env(cfg) if env is None else env
    v_max = float(getattr(base, "action_limit", 1.0))
    eval_env = evaluation_env(base)
    spread = cfg.env.spread_starts
    if spread > 0.0 and not isinstance(base, CorridorEnv):
        raise ValueError(f"env.spread_starts = {spread}: only a CorridorEnv can start along its corridor")
    train_env = AutoReset(base.replace_config(spread_starts=spread) if spread > 0.0 else dict_obs(base))
    sizes = derive(cfg, base.observation_size, base.action_size)
    check_critic_obs(cfg, base)
    nets = make_networks(sizes.network)
    vnet = make_value_network(sizes.network)
    init_ppo, update = PPO.make_ppo(nets, vnet, cfg.ppo, v_max, sizes.ppo_minibatches)
    n, t_len = cfg.num_drones, cfg.ppo.rollout_steps
    vstep = jax.vmap(train_env.step)
    D, SHARED, TD = (jax.sharding.PartitionSpec(SH.DRONES), jax.sharding.PartitionSpec(),
                     jax.sharding.PartitionSpec(None, SH.DRONES))
    span = CU.levels(cfg.curriculum, base)
    vreset = SH.spread(mesh, CU.batched_reset(train_env, span), D, D)
    shardings = ppo_state_shardings(mesh)

    def batch_memory(m, count):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (count,) + x.shape), m)

    def act(actor, obs, first, memory, key, deterministic: bool):
        return P.act(nets, v_max, actor, obs, first, memory, key, deterministic)

    def init(key) -> PPOTrainState:
        k_env, k_ppo, k_run = jax.random.split(key, 3)
        env_state = vreset(jax.random.split(k_env, n))
        obs = jax.tree.map(lambda x: jnp.broadcast_to(x[0], (t_len,) + x.shape[1:]), env_state.obs)
        return PPOTrainState(ppo=init_ppo(k_ppo, obs), env=env_state, memory=batch_memory(nets.actor_init_memory(), n),
                             value_memory=batch_memory(vnet.init_memory(), n), key=k_run, iteration=jnp.int32(0),
                             env_steps=jnp.int32(0))

    def rollout(actor, value, s: State, memory, value_memory, eps):
        """T decisions of a share of the drones; eps [T, drones, A] the policy's noise.
        -> (the state after them, both memories, records [T, drones, ...])."""

        def one(carry, e):
            s, memory, value_memory = carry
            first = s.info["first"] > 0
            (mean, log_std), memory = jax.vmap(nets.actor_step, in_axes=(None, 0, 0, 0))(actor, s.obs, first, memory)
            v, value_memory = jax.vmap(vnet.step, in_axes=(None, 0, 0, 0))(value, s.obs, first, value_memory)
            action, logp = squashed_gaussian(e, mean, log_std, v_max)
            nxt = vstep(s, action)
            trunc = nxt.info["truncation"].astype(jnp.float32)
            ended = nxt.done > 0
            record = {
                "obs": s.obs, "first": first, "last": s.done > 0,
                "pre_tanh": mean + jnp.exp(log_std) * e, "logp": logp, "value": v,
                "reward": nxt.reward.astype(jnp.float32),
                "terminated": nxt.done.astype(jnp.float32) * (1.0 - trunc), "truncated": trunc,
                # What the chunk's metrics read, as program.py's iteration reports them.
                "ended": ended.astype(jnp.float32), "flown": 1.0 - nxt.info["first"],
                "flown_reward": jnp.where(nxt.info["first"] > 0, 0.0, nxt.reward),
                **{f"episode/{k}": jnp.where(ended, nxt.metrics.get(f"episode/{k}", jnp.zeros_like(nxt.reward)), 0.0)
                   for k in EPISODE_KEYS},
            }
            if span is not None:
                record.update(CU.judged(nxt, ended))
            return (nxt, memory, value_memory), record

        (s, memory, value_memory), records = jax.lax.scan(one, (s, memory, value_memory), eps)
        return s, memory, value_memory, records

    rollout = SH.spread(mesh, rollout, (SHARED, SHARED, D, D, D, TD), (D, D, D, TD))

    def sequences(records, advantage, returns, actor_memory, value_memory):
        """The update's batch: one sequence of T records a drone, starting from its memories;
        for the memoryless MLP, N T sequences of one transition each."""
        keep = ("obs", "first", "last", "pre_tanh", "logp", "value")
        seq = {k: records[k] for k in keep}
        seq = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), {**seq, "advantage": advantage, "return": returns})
        if nets.memoryless:
            return {**jax.tree.map(lambda x: x.reshape((n * t_len, 1) + x.shape[2:]), seq),
                    "actor_memory": (), "value_memory": ()}
        return {**seq, "actor_memory": actor_memory, "value_memory": value_memory}

    def iteration(carry, _):
        ts, log = carry
        key, k_noise, k_update = jax.random.split(ts.key, 3)
        p = ts.ppo
        eps = jax.random.normal(k_noise, (t_len, n, base.action_size), jnp.float32)
        s, memory, value_memory, recs = rollout(p.actor, p.value, ts.env, ts.memory, ts.value_memory, eps)
        # V(s_T) for the rollout's last bootstrap; the next rollout steps s_T with these memories.
        v_last, _ = jax.vmap(vnet.step, in_axes=(None, 0, 0, 0))(p.value, s.obs, s.info["first"] > 0, value_memory)
        values = jnp.concatenate([recs["value"], v_last[None]], axis=0)
        advantage, returns = PPO.gae(recs["reward"], values, recs["terminated"], recs["truncated"], recs["last"],
                                     cfg.ppo.discount, cfg.ppo.gae_lambda)
        batch = sequences(recs, advantage, returns, ts.memory, ts.value_memory)
        ppo_state, losses = update(p, batch, k_update)
        # The rollout's ended episodes, decision by decision and within one by drone; from the
        # records the metrics read (`episode/` values where an episode ended), of the metrics
        # the env reports.
        reported = {f"episode/{k}": recs[f"episode/{k}"] for k in EPISODE_KEYS if f"episode/{k}" in ts.env.metrics}
        log = EL.append(log, recs["ended"] > 0, EL.columns(
            reported, recs["ended"], recs["truncated"],
            (ts.env_steps + n * (jnp.arange(t_len, dtype=jnp.int32) + 1))[:, None], jnp.arange(n, dtype=jnp.int32)))
        out = {
            "episodes": jnp.sum(recs["ended"]),
            "flown": jnp.sum(recs["flown"]),
            "reward": jnp.sum(recs["flown_reward"]),
            **{f"episode/{k}": jnp.sum(recs[f"episode/{k}"]) for k in EPISODE_KEYS},
            **{k: jnp.sum(recs[k]) for k in CU.COUNTS if k in recs},
            **losses,
        }
        ts = ts.replace(ppo=ppo_state, env=s, memory=memory, value_memory=value_memory, key=key,
                        iteration=ts.iteration + t_len, env_steps=ts.env_steps + n * t_len)
        return (ts, log), out

    def run_chunk(ts: PPOTrainState):
        log = EL.empty(sizes.episode_capacity, ts.env.metrics)
        (ts, log), outs = jax.lax.scan(iteration, (ts, log), None, length=cfg.iters_per_chunk // t_len)
        episodes = jnp.sum(outs["episodes"])
        m = {
            EPISODE_LOG: log,
            "chunk/episodes": episodes,
            "chunk/reward_per_step": jnp.sum(outs["reward"]) / jnp.maximum(jnp.sum(outs["flown"]), 1.0),
            "chunk/learning_fraction": jnp.float32(1.0),
        }
        for k in EPISODE_KEYS:
            m[f"episode/{k}"] = jnp.sum(outs[f"episode/{k}"]) / jnp.maximum(episodes, 1.0)
        for k, v in outs.items():
            if k.startswith("train/"):
                m[k] = jnp.mean(v)
        if span is not None:
            env, level = CU.advance(cfg.curriculum, ts.env, outs, span)
            ts, m = ts.replace(env=env), {**m, **level}
        return ts, m

    return jitted_trainer(cfg, sizes, train_env, eval_env, nets, v_max, init, run_chunk, act, mesh, shardings)
