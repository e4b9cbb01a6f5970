"""One rollout of a batch of episodes under a policy: training's evaluation and eval.py's.

    out = rollout(env, policy, key, episodes, max_steps)                 # metrics at each end
    out = rollout(env, policy, key, episodes, max_steps, record=fn)      # and per-step records

`policy` is a pair of pure functions for one episode (vmapped here):

    init(state) -> carry                           e.g. the GTrXL's empty memory, an expert plan
    act(carry, state, first) -> (action, carry)    first: True at the episode's first decision

The episodes run in parallel under one `lax.while_loop` that stops at the decision where the
last of them ends (at most `max_steps`): on a GPU a decision of 64 drones costs about what one
of 2,048 does, so a rollout's time is its number of decisions, and a corridor flown to the goal
or a crash ends well before the step limit. An episode's state is held once it has ended (no
auto reset): its metrics are those of its first `done` step.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def rollout(env, policy, key, episodes: int, max_steps: int, record: Callable | None = None) -> dict:
    """Run `episodes` episodes of `env` (a brax Env, one episode per call) under `policy`.

    Returns a dict of arrays:
        final      the env's `metrics` at each episode's first done step (its last step if none) [E]
        ended      bool [E]: the episode ended within `max_steps`
        return     [E] the sum of its rewards up to and including its done step
        end_step   [E] int: the index of its done step (the last decision run if none)
        decisions  scalar int: decisions run (the loop stops when every episode has ended)
        initial    the reset states [E]
        last       the states [E] each episode acted from last: before its done step (an
                   ended episode is held there), else its state at the limit
    and with `record(state, action, next_state) -> dict of arrays`, `records`: each of them
    [E, max_steps, ...], with `valid` [E, max_steps] False at the steps after an episode's end
    and past `decisions` (their records are not the episode's).
    """
    init, act = policy

    def start(k):
        s0 = env.reset(k)
        return s0, init(s0)

    s0, carry0 = jax.vmap(start)(jax.random.split(key, episodes))
    metrics0 = jax.tree.map(jnp.zeros_like, s0.metrics)

    def one(s, carry, first, alive):
        a, carry = act(carry, s, first)
        s2 = env.step(s, a)
        rec = record(s, a, s2) if record is not None else {}
        # An ended episode is held, so that it is never stepped from a terminal state.
        held = jax.tree.map(lambda x, y: jnp.where(alive & (s2.done == 0), x, y), s2, s)
        return held, carry, s2, rec

    # Jitted, the step is traced once for the records' shapes and the loop's body both.
    step = jax.jit(jax.vmap(one))
    rec_shapes = jax.eval_shape(lambda: step(s0, carry0, jnp.ones(episodes, bool), jnp.ones(episodes, bool))[3])
    buffers0 = jax.tree.map(lambda x: jnp.zeros((max_steps,) + x.shape, x.dtype), rec_shapes)

    def body(c):
        t, s, carry, alive, final, ret, end_step, buffers, valid = c
        first = jnp.broadcast_to(t == 0, (episodes,))
        held, carry, s2, rec = step(s, carry, first, alive)
        ret = ret + jnp.where(alive, s2.reward, 0.0)
        new = alive & (s2.done > 0)
        final = jax.tree.map(lambda f, v: jnp.where(new, v, f), final, s2.metrics)
        end_step = jnp.where(new, t, end_step)
        buffers = jax.tree.map(lambda b, r: b.at[t].set(r), buffers, rec)
        valid = valid.at[t].set(alive)
        return t + 1, held, carry, alive & ~new, final, ret, end_step, buffers, valid

    def running(c):
        t, alive = c[0], c[3]
        return (t < max_steps) & jnp.any(alive)

    init_c = (jnp.int32(0), s0, carry0, jnp.ones(episodes, bool), metrics0, jnp.zeros(episodes),
              jnp.zeros(episodes, jnp.int32), buffers0, jnp.zeros((max_steps, episodes), bool))
    t, s, _, alive, final, ret, end_step, buffers, valid = jax.lax.while_loop(running, body, init_c)
    # An episode still running at the limit reports its last state's metrics.
    final = jax.tree.map(lambda f, v: jnp.where(alive, v, f), final, s.metrics)
    out = {"final": final, "ended": ~alive, "return": ret, "end_step": jnp.where(alive, t - 1, end_step),
           "decisions": t, "initial": s0, "last": s}
    if record is not None:
        out["records"] = jax.tree.map(lambda b: jnp.swapaxes(b, 0, 1), buffers)
        out["valid"] = valid.T
    return out
