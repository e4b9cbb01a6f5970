"""Acting from actor parameters: the sampled actions of training and the deterministic policy
of evaluation, for any `Networks` (GTrXL with its carried memory, or the memoryless MLP)."""

from __future__ import annotations

from jaxuav.agents.networks import Networks


def act(nets: Networks, v_max, actor, obs, first, memory, key, deterministic: bool):
    """One drone's action and new memory: a tanh-Gaussian sample in [-v_max, v_max] m/s, or
    with `deterministic` its squashed mean (`key` unused)."""
    (mean, log_std), memory = nets.actor_step(actor, obs, first, memory)
    if deterministic:
        return nets.deterministic_action(mean, v_max), memory
    action, _ = nets.sample_action(key, mean, log_std, v_max)
    return action, memory


def deterministic_policy(nets: Networks, actor, v_max):
    """`(init, act)` for `envs.rollout.rollout`: the squashed mean, the actor's memory carried."""

    def init(state):
        return nets.actor_init_memory()

    def step(memory, state, first):
        return act(nets, v_max, actor, state.obs, first, memory, None, True)

    return init, step
