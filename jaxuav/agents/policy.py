"""Acting from actor parameters: the sampled actions of training and the deterministic policy
of evaluation, for any `Networks` (GTrXL with its carried memory, or the memoryless MLP), as
`(init, act)` for `envs.rollout.rollout` or as one pure step `(memory, obs) -> (memory,
action)` for flying or exporting the policy outside the env."""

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


def policy_step(nets: Networks, actor, v_max):
    """The deterministic policy as one pure step `(memory, obs) -> (memory, action)`, from the
    memory `nets.actor_init_memory()` at an episode's start: the squashed mean in m/s, the
    actor's parameters closed over (constants of a jitted or exported step).

    It takes no `first` flag: the actor forgets its memory on an episode's first step, and the
    initial memory holds nothing to forget (GTrXL: no valid slot), so a step from it acts as
    `deterministic_policy`'s first step does; a new episode starts from the initial memory."""

    def step(memory, obs):
        action, memory = act(nets, v_max, actor, obs, False, memory, None, True)
        return memory, action

    return step
