"""A trained policy from a checkpoint: the actor's parameters alone, with the config and the
scene it was trained on, and no trainer, replay or optimiser state built or read.

    policy = load("runs/env1-gtrxl-sensor-s0")          # best checkpoint, or which="last"
    out = rollout(policy.env, policy.policy(), key, 16, policy.env.config.max_steps)
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

import jax

from jaxuav.agents.networks import Networks, make_networks
from jaxuav.agents.policy import deterministic_policy
from jaxuav.envs.corridor import CorridorEnv
from jaxuav.training import checkpoint as ckpt
from jaxuav.training.config import TrainConfig, derive
from jaxuav.training.program import load_scene, make_env

ACTOR = "['sac'].actor"  # the actor's key path in a checkpoint's saved state


@dataclasses.dataclass(frozen=True)
class Policy:
    """A restored actor and what it needs to fly: its networks, config, scene and env."""

    config: TrainConfig
    nets: Networks
    actor: Any  # the actor's parameters
    env: CorridorEnv  # the run's own scene and env config, starting at the paper's start
    scene: tuple  # (Scene, TOML text) as the run saved it
    meta: dict  # the checkpoint's metadata: chunk, env steps, evaluation
    step_dir: pathlib.Path

    @property
    def v_max(self) -> float:
        """The bound the actor's actions are scaled to (`CorridorEnv.action_limit`)."""
        return self.env.action_limit

    def policy(self):
        """`(init, act)` of the deterministic policy, for `envs.rollout.rollout`."""
        return deterministic_policy(self.nets, self.actor, self.v_max)


def load(checkpoint, which: str = "best") -> Policy:
    """The policy of a run directory, a checkpoints/{best,last} directory or a step directory
    (`which` picks for a run directory). Raises CheckpointError naming what is wrong."""
    d, step = ckpt.resolve(checkpoint, which)
    step_dir = d / str(step)
    cfg, meta = ckpt.read_config(step_dir)
    # The run's own scene and its text (older checkpoints hold none: the file cfg.scene names).
    scene = load_scene(cfg, meta.get("scene_toml"))
    env = make_env(cfg, scene[0])
    sizes = derive(cfg, env.observation_size, env.action_size)
    nets = make_networks(sizes.network)
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    window = jax.tree.map(lambda x: jax.ShapeDtypeStruct((sizes.window,) + x.shape, x.dtype), obs)
    abstract = jax.eval_shape(nets.actor_init, jax.random.PRNGKey(0), window)
    actor, meta = ckpt.restore_part(step_dir, ACTOR, abstract)
    return Policy(config=cfg, nets=nets, actor=actor, env=env, scene=scene, meta=meta, step_dir=step_dir)
