"""Proximal policy optimisation: GAE, the clipped losses and one update, pure functions.

The paper's on-policy baseline (sections 3.2 and 5.1; its parameters are Table 3: lr 4e-4,
epsilon 0.2, gamma 0.995, lambda 0.97, batch 256, value and entropy coefficients 0.5 and
0.01). With `net.arch` it gives the paper's PPO (MLP) and GTrXL-PPO.

Over a rollout of records t = 0..T-1 of one drone (training/ppo_program.py), each with its
observation s_t, the action's pre-squash sample u_t, its log-probability under the acting
policy log pi_old(a_t | s_t), V_old(s_t), the reward r_t and whether the step from t
terminated or truncated, and V_old(s_T) of the state after the rollout:

    GAE (Schulman et al. 2016, eqs. 11-16):
        delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t)
        A_t     = delta_t + gamma lambda (1 - terminated_t)(1 - truncated_t) A_{t+1},  A_T = 0
        R_t     = A_t + V(s_t)                                         (the value target)
    A termination cuts the bootstrap; a truncation bootstraps from V of the episode's final
    observation (the env's deferred reset keeps it as the next record, a `last` record whose
    action is void, envs/corridor.py `AutoReset`) and cuts only the recursion. `last`
    records carry no transition: A = 0 there and they are out of every loss.

    clipped surrogate (Schulman et al. 2017, eq. 7), rho_t = pi(a_t|s_t) / pi_old(a_t|s_t):
        L_clip = -E[min(rho_t A_t, clip(rho_t, 1 - eps, 1 + eps) A_t)]
    value (PPO's eq. 9 term), optionally clipped around V_old as in OpenAI's PPO2:
        L_V = 1/2 E[(V(s_t) - R_t)^2]   or   1/2 E[max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)]
    entropy bonus: L = L_clip + c_V L_V - c_H E[H(pi(.|s_t))]

A is normalised per minibatch (mean 0, std 1 over its transitions) when
`normalize_advantages` is set. E[.] is a mean over the minibatch's transitions.

The policy is the actor of agents/networks.py (a tanh-squashed Gaussian scaled to v_max,
so evaluation, `agents.policy` and eval.py act on a PPO checkpoint as on a SAC one), its
log-density that of the command in m/s: log pi(a) = log N(u) - sum log(v_max (1 -
tanh(u)^2)). The rollout stores u, so a new policy's log-probability of the stored action
needs no atanh. The squashed density has no closed-form entropy: H is estimated from one
fresh reparameterised sample per transition, H ~ sum(log std + 1/2 log(2 pi e)) + sum
log(v_max (1 - tanh(u~)^2)) (the Gaussian's entropy exactly, the Jacobian's expectation
from the sample, as brax's tanh distribution does).

Table 3's "EPS" (the paper calls it an exploration factor, 1e-10) has no counterpart here.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxuav.agents.networks import Networks, ValueNetwork, squashed_gaussian
from jaxuav.fields import check, dynamic, static


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO's config section (`ppo`): Table 3, and what the paper leaves open."""

    # Leaf names differ from SAC's (learning_rate, gamma, batch_size, max_grad_norm): every
    # field of the tree has a name of its own.
    lr: float = dynamic(4e-4, "Adam step size of the actor and the value network (Table 3)")
    clip_eps: float = dynamic(0.2, "epsilon of the clipped surrogate (Table 3)")
    discount: float = dynamic(0.995, "discount gamma (Table 3)")
    gae_lambda: float = dynamic(0.97, "lambda of generalised advantage estimation (Table 3)")
    minibatch_size: int = static(256, "transitions per minibatch (Table 3: batch_size); GTrXL: whole "
                                      "rollouts of drones, a multiple of rollout_steps")
    value_coef: float = dynamic(0.5, "weight of the value loss (Table 3: Loss_coeff_value)")
    entropy_coef: float = dynamic(0.01, "weight of the entropy bonus (Table 3: Loss_coeff_entropy)")
    # The paper samples 10 episodes an iteration, one drone at a time; here every drone flies
    # rollout_steps decisions between updates, crossing episode ends.
    rollout_steps: int = static(64, "T: decisions each drone flies between updates")
    epochs: int = static(4, "passes over each rollout, each in minibatches of minibatch_size transitions")
    grad_clip: float = static(0.5, "global-norm gradient clipping; 0 turns it off")
    normalize_advantages: bool = static(True, "normalise the advantages per minibatch (mean 0, std 1)")
    clip_value: bool = static(False, "clip the value's change to clip_eps around its rollout value (PPO2's)")
    memory: int = static(16, "GTrXL-PPO: steps back each GTrXL layer attends, its memory length (paper 5.1: 16)")

    def __post_init__(self):
        check(self)

    def problems(self) -> list[str]:
        checks = (
            ("lr", self.lr > 0.0, "> 0"),
            ("clip_eps", self.clip_eps > 0.0, "> 0"),
            ("discount", 0.0 <= self.discount < 1.0, "in [0, 1)"),
            ("gae_lambda", 0.0 <= self.gae_lambda <= 1.0, "in [0, 1]"),
            ("minibatch_size", self.minibatch_size >= 1, ">= 1"),
            ("value_coef", self.value_coef >= 0.0, ">= 0"),
            ("entropy_coef", self.entropy_coef >= 0.0, ">= 0"),
            ("rollout_steps", self.rollout_steps >= 1, ">= 1"),
            ("epochs", self.epochs >= 1, ">= 1"),
            ("grad_clip", self.grad_clip >= 0.0, ">= 0 (0: no clipping)"),
            ("memory", self.memory >= 1, ">= 1"),
        )
        return [f"{name} = {getattr(self, name)!r}: expected {want}" for name, ok, want in checks if not ok]


@struct.dataclass
class PPOState:
    actor: Any
    value: Any
    opt: Any  # one Adam over {'actor': ..., 'value': ...}: the losses are one sum (Table 3's coefficients)
    updates: jax.Array  # gradient steps taken


def optimizer(cfg: PPOConfig):
    adam = optax.adam(cfg.lr)
    if cfg.grad_clip:
        return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adam)
    return adam


def gae(reward, value, terminated, truncated, last, gamma, lam):
    """(advantages A [T, ...], value targets R [T, ...]) of a rollout (module docstring), by a
    backward `lax.scan` over its leading time axis; any trailing axes (drones) ride along.

    reward, terminated, truncated: of the step from record t; last: record t is an episode's
    final observation (its action void: A = 0); value [T + 1, ...]: V(s_0) .. V(s_T), s_T the
    state after the rollout. Selects, not products, so a non-finite V that no target reads
    (after a termination) stays out."""
    reward = jnp.asarray(reward, jnp.float32)

    def body(next_adv, x):
        r, v, v_next, term, trunc, void = x
        delta = r + jnp.where(term > 0, 0.0, gamma * v_next) - v
        going = (term <= 0) & (trunc <= 0)
        adv = delta + jnp.where(going, gamma * lam * next_adv, 0.0)
        adv = jnp.where(void, 0.0, adv)
        return adv, adv

    xs = (reward, value[:-1], value[1:], terminated, truncated, last)
    _, adv = jax.lax.scan(body, jnp.zeros_like(reward[0]), xs, reverse=True)
    return adv, adv + value[:-1]


def _masked_mean(x, valid):
    return jnp.sum(jnp.where(valid, x, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def normalize(adv, valid):
    """Advantages with mean 0 and standard deviation 1 over the valid transitions."""
    mean = _masked_mean(adv, valid)
    std = jnp.sqrt(_masked_mean((adv - mean) ** 2, valid))
    return jnp.where(valid, (adv - mean) / (std + 1e-8), 0.0)


def log_prob(u, mean, log_std, v_max):
    """log pi(a) of the squashed action a = v_max tanh(u), from its pre-squash sample u: the
    density in m/s with the tanh and v_max Jacobian (`networks.squashed_gaussian`)."""
    eps = (u - mean) * jnp.exp(-log_std)
    return squashed_gaussian(eps, mean, log_std, v_max)[1]


def entropy(eps, mean, log_std, v_max):
    """The squashed Gaussian's entropy in m/s, estimated at u = mean + std eps (module
    docstring): -log pi(a) with the Gaussian part's sample noise replaced by its mean."""
    logp = squashed_gaussian(eps, mean, log_std, v_max)[1]
    return -logp - 0.5 * jnp.sum(eps * eps - 1.0, axis=-1)


def ppo_loss(cfg: PPOConfig, logp, logp_old, adv, value, value_old, returns, ent, valid):
    """L = L_clip + c_V L_V - c_H H over the valid transitions (any shape, all alike);
    returns (loss, metrics). The inputs are zeroed at void records before any arithmetic,
    so a non-finite value there reaches neither the loss nor its gradient (a `where` after
    the arithmetic would still pass NaN into the gradient)."""
    logp, logp_old, adv, value, value_old, returns, ent = (
        jnp.where(valid, x, 0.0) for x in (logp, logp_old, adv, value, value_old, returns, ent))
    if cfg.normalize_advantages:
        adv = normalize(adv, valid)
    log_ratio = logp - logp_old
    ratio = jnp.exp(log_ratio)
    clipped = jnp.clip(ratio, 1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps)
    policy_loss = -_masked_mean(jnp.minimum(ratio * adv, clipped * adv), valid)
    err = (value - returns) ** 2
    if cfg.clip_value:
        v_clip = value_old + jnp.clip(value - value_old, -cfg.clip_eps, cfg.clip_eps)
        err = jnp.maximum(err, (v_clip - returns) ** 2)
    value_loss = 0.5 * _masked_mean(err, valid)
    mean_entropy = _masked_mean(ent, valid)
    loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * mean_entropy
    metrics = {
        "train/policy_loss": policy_loss,
        "train/value_loss": value_loss,
        "train/entropy": mean_entropy,
        # Schulman's low-variance estimator of KL(pi_old || pi): E[(rho - 1) - log rho].
        "train/approx_kl": _masked_mean((ratio - 1.0) - log_ratio, valid),
        "train/clip_fraction": _masked_mean((jnp.abs(ratio - 1.0) > cfg.clip_eps).astype(jnp.float32), valid),
    }
    return loss, metrics


def make_ppo(nets: Networks, vnet: ValueNetwork, cfg: PPOConfig, v_max, minibatches: int):
    """-> (init(key, example_obs_window) -> PPOState,
           update(state, batch, key) -> (state, metrics)).

    `batch` holds S sequences of L records, leaves [S, L, ...]: 'obs', 'first', 'last',
    'pre_tanh' (u), 'logp', 'value' (V_old), 'advantage', 'return'; and the memories each
    sequence starts from, 'actor_memory' and 'value_memory' (leaves [S, ...]; () for the
    MLP, whose sequences may be single transitions). `update` runs `cfg.epochs` passes, each
    over a fresh permutation of the sequences in `minibatches` minibatches (S must divide),
    one gradient step each, all under `lax.scan`; the metrics are the means over those steps.
    """
    opt = optimizer(cfg)

    def init(key, example_obs_window) -> PPOState:
        k_actor, k_value = jax.random.split(key)
        params = {"actor": nets.actor_init(k_actor, example_obs_window),
                  "value": vnet.init(k_value, example_obs_window)}
        return PPOState(actor=params["actor"], value=params["value"], opt=opt.init(params), updates=jnp.int32(0))

    def sequence_terms(params, seq, key):
        """The new policy's log-probabilities, entropies and values over one sequence, replayed
        from the memories it starts with."""
        mean, log_std = nets.actor_window_from(params["actor"], seq["obs"], seq["first"], seq["actor_memory"])
        logp = log_prob(seq["pre_tanh"], mean, log_std, v_max)
        ent = entropy(jax.random.normal(key, mean.shape, jnp.float32), mean, log_std, v_max)
        value = vnet.window_from(params["value"], seq["obs"], seq["first"], seq["value_memory"])
        return logp, ent, value

    def minibatch_loss(params, mb, key):
        keys = jax.random.split(key, jax.tree.leaves(mb)[0].shape[0])
        logp, ent, value = jax.vmap(sequence_terms, in_axes=(None, 0, 0))(params, mb, keys)
        return ppo_loss(cfg, logp, mb["logp"], mb["advantage"], value, mb["value"], mb["return"], ent,
                        mb["last"] == 0)

    def step(carry, xs):
        params, opt_state = carry
        mb, key = xs
        (loss, metrics), grad = jax.value_and_grad(minibatch_loss, has_aux=True)(params, mb, key)
        upd, opt_state = opt.update(grad, opt_state, params)
        params = optax.apply_updates(params, upd)
        return (params, opt_state), {**metrics, "train/loss": loss, "train/grad_norm": optax.tree.norm(grad)}

    def update(state: PPOState, batch, key):
        size = jax.tree.leaves(batch)[0].shape[0]

        def epoch(carry, k):
            k_perm, k_steps = jax.random.split(k)
            order = jax.random.permutation(k_perm, size)
            mbs = jax.tree.map(lambda x: x[order].reshape((minibatches, size // minibatches) + x.shape[1:]), batch)
            return jax.lax.scan(step, carry, (mbs, jax.random.split(k_steps, minibatches)))

        params = {"actor": state.actor, "value": state.value}
        (params, opt_state), metrics = jax.lax.scan(epoch, (params, state.opt), jax.random.split(key, cfg.epochs))
        new = state.replace(actor=params["actor"], value=params["value"], opt=opt_state,
                            updates=state.updates + cfg.epochs * minibatches)
        return new, jax.tree.map(jnp.mean, metrics)

    return init, update


__all__ = ["PPOConfig", "PPOState", "entropy", "gae", "log_prob", "make_ppo", "normalize", "optimizer", "ppo_loss"]
