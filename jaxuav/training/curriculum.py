"""A curriculum on a pool family's obstacle count: few obstacles first, one more each time the
training episodes at the current level succeed.

A pool family (`[pool]` in the scene file, docs/scenes.md) draws each layout's obstacle
count n uniformly in its `count` = [lo, hi]. With `curriculum.on` the training env draws n
in [lo, level] instead, where the level starts at lo and, at the end of every chunk,

    level <- min(level + 1, hi)   if the chunk ended >= `min_episodes` training episodes
                                  drawn under the level, and their success rate is
                                  >= `promote_at`
    level <- level                otherwise

so the difficulty rises with the success rate and never falls. An episode counts only
where its layout was drawn under the level now in force (`info['drawn_under']`, set at its
reset): the episodes that end just after a promotion were mostly drawn under the one
before, and counting them could raise the level again before any episode at the new one
was judged. So a chunk shorter than an episode may judge nothing and keep the level.

The level lives in each drone's env state (`info['most_obstacles']`, all drones alike),
which `AutoReset` hands to every reset, so a checkpoint and a resume keep it and the seeds
of one program (`runner.fit_seeds`) each have their own. A new level takes effect at each
drone's next reset; no episode is cut short. Evaluation and demonstrations fly the whole
family: the success the run reports is the task's, not the curriculum's. DAgger's teacher
labels, and in its turns flies, the training drones on their capped layouts, so while its
share `beta` is high the training success it promotes on is partly the teacher's.

The chunk's metrics row holds `curriculum/most_obstacles`, the level its episodes after the
update will draw under, and `curriculum/judged` and `curriculum/judged_success`, the
episodes at the level that the rule read and their success rate (0 where it read none;
TensorBoard and W&B are not given that 0). Training success counts episodes from
`env.spread_starts`' starts too, which pass fewer obstacles: a run that spreads its starts
rises sooner.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jaxuav import fields as F
from jaxuav.envs.corridor import DRAWN_UNDER, MOST_OBSTACLES, CorridorEnv
from jaxuav.fields import check, dynamic, static

METRIC = "curriculum/most_obstacles"
JUDGED, JUDGED_SUCCESS = "curriculum/judged", "curriculum/judged_success"
COUNTS = ("judged", "judged_success")  # `judged`'s outputs, which a program sums for `advance`


@dataclass(frozen=True)
class CurriculumConfig:
    """The `curriculum` config section (module docstring)."""

    on: bool = static(False, "raise a pool family's obstacle count with the training success rate, from its low end")
    promote_at: float = dynamic(0.8, "success rate of a chunk's training episodes drawn under the level that adds "
                                     "one obstacle")
    min_episodes: int = dynamic(32, "training episodes drawn under the level a chunk must end for their success "
                                    "rate to count")

    def __post_init__(self):
        check(self)

    def problems(self) -> list[str]:
        out = []
        if not 0.0 <= self.promote_at <= 1.0:
            out.append(f"promote_at = {self.promote_at}: expected a rate in [0, 1]")
        if self.min_episodes < 1:
            out.append(f"min_episodes = {self.min_episodes}: expected >= 1")
        return out


def levels(cfg: CurriculumConfig, env) -> tuple[int, int] | None:
    """(lo, hi) of the env's pool count where the curriculum is on, None where it is off;
    ConfigError naming `curriculum.on` where the env has no pool to draw from."""
    if not cfg.on:
        return None
    world = getattr(env, "world", None)
    # Not hasattr: a brax Wrapper forwards attribute lookups, and only the env itself takes a cap.
    if world is None or not isinstance(env, CorridorEnv):
        raise F.ConfigError([f"curriculum.on = true: the env is a {type(env).__name__}, and only a corridor "
                             "env draws layouts"])
    if not world.is_pool:
        raise F.ConfigError([f"curriculum.on = true: scene {world.scene.name!r} draws no pool ([pool] table), so "
                             "there is no obstacle count to raise (e.g. scenes/families/pool_family.toml)"])
    return tuple(int(c) for c in world.scene.pool.count)


def batched_reset(env, span: tuple[int, int] | None):
    """`reset(keys) -> states`, vmapped over drones: each drone's first layout drawn at the
    curriculum's first level where `span` (`levels`) is given."""
    if span is None:
        return jax.vmap(env.reset)
    return jax.vmap(lambda k: env.reset(k, most_obstacles=jnp.int32(span[0])))


def judged(state, ended) -> dict:
    """{'judged': counted, 'judged_success': succeeded} (`COUNTS`), f32 like `ended`: 1 where
    a drone's episode ended (`ended`, from `state`, the step's states before AutoReset's next
    reset) and its layout was drawn under the level now in force, and of those the ones that
    reached the goal. A program keeps them among its per-step outputs, summed as it likes;
    `advance` sums the rest."""
    at_level = ended & (state.info[DRAWN_UNDER] == state.info[MOST_OBSTACLES])
    succeeded = jnp.where(at_level, state.metrics["episode/success"], 0.0)
    return dict(zip(COUNTS, (at_level.astype(jnp.float32), succeeded)))


def advance(cfg: CurriculumConfig, env_state, outs: dict, span: tuple[int, int]):
    """(env_state with the next level, the row's metrics): the module docstring's rule for a
    chunk whose outputs `outs` hold its `judged` counts (any shape: they are summed)."""
    counted, succeeded = (jnp.sum(outs[k]) for k in COUNTS)
    level = env_state.info[MOST_OBSTACLES]
    success = succeeded / jnp.maximum(counted, 1.0)
    up = (counted >= cfg.min_episodes) & (success >= cfg.promote_at)
    nxt = jnp.where(up, jnp.minimum(level + 1, span[1]), level).astype(jnp.int32)
    row = {METRIC: jnp.max(nxt).astype(jnp.float32), JUDGED: jnp.asarray(counted, jnp.float32),
           JUDGED_SUCCESS: jnp.asarray(success, jnp.float32)}
    return env_state.replace(info={**env_state.info, MOST_OBSTACLES: nxt}), row
