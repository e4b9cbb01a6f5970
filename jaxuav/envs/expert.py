"""A scripted expert: plan a clear path through any compiled corridor, then track it.

It proves every corridor is passable with the real dynamics and gives evaluation a
baseline row. It knows the layout (a privileged expert), and uses the same action
interface as the agents: a velocity command in m/s (or, with `EnvConfig.unit_actions`,
that command over v_max).

Planning is a dynamic programme over y-slices (Viterbi, min-sum): slice s holds a grid of
(x, z) cells; a cell's cost rewards clearance (signed distance to the nearest geom minus
the drone's radius, capped) and forbids cells closer than `min_clearance`; moving between
neighbouring slices costs squared lateral displacement and is limited to `max_shift` cells.
Slices are 0.25 m apart, closer than any wall is thick plus the drone's diameter, so no
wall hides between two slices. It is pure jnp: jit it, and vmap it over layouts.

Tracking aims at the path a look-ahead distance in front of the drone, slowing down along y
where the path turns sharply.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxuav.sim import flight


@dataclass(frozen=True)
class ExpertConfig:
    dy: float = 0.25
    nx: int = 17
    nz: int = 13
    wall_margin: float = 0.3  # cells this close to side walls/floor/ceiling are not offered
    min_clearance: float = 0.15  # beyond the drone's radius
    clearance_cap: float = 0.6
    clearance_weight: float = 1.0
    move_weight: float = 2.0
    max_shift: int = 2  # cells per slice, each axis
    lookahead: float = 0.8  # m
    # m/s along y on straight stretches: the default v_max. At 1.5 m/s the expert needed
    # 39.7 s of an episode's 40 on a draw of random.toml, and ran out of time in corridors
    # of 44 m and more.
    cruise: float = 2.0
    lateral_gain: float = 2.0  # 1/s
    turn_slowdown: float = 1.0  # v_y = cruise / (1 + turn_slowdown * slope)


@struct.dataclass
class Plan:
    y: jax.Array  # [S] slice positions
    xz: jax.Array  # [S, 2] planned (x, z) per slice
    clearance: jax.Array  # [S] clearance of the planned cell


def plan(world, layout, config: ExpertConfig = ExpertConfig()) -> Plan:
    """The clearest smooth path (x(y), z(y)) from behind the start to past the goal."""
    c = world.corridor
    y0 = max(c.back_y + 0.5, c.start[1] - 1.0)
    y1 = min(c.length, c.goal_y + 1.5)
    n_s = int(np.ceil((y1 - y0) / config.dy)) + 1
    ys = jnp.asarray(y0 + config.dy * np.arange(n_s), jnp.float32)
    m = config.wall_margin
    xs = np.linspace(-c.width / 2 + m, c.width / 2 - m, config.nx)
    zs = np.linspace(m, c.height - m, config.nz)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    cells_np = np.stack([gx.reshape(-1), gz.reshape(-1)], -1)  # [N, 2]
    cells = jnp.asarray(cells_np, jnp.float32)
    pts = jnp.stack([
        jnp.broadcast_to(cells[None, :, 0], (n_s, cells.shape[0])),
        jnp.broadcast_to(ys[:, None], (n_s, cells.shape[0])),
        jnp.broadcast_to(cells[None, :, 1], (n_s, cells.shape[0])),
    ], -1)
    clear = jnp.min(world.sdf(layout, pts), axis=-1) - world.drone_radius  # [S, N]
    node = jnp.where(clear < config.min_clearance, 1e6,
                     -config.clearance_weight * jnp.minimum(clear, config.clearance_cap))

    ix = np.repeat(np.arange(config.nx), config.nz)
    iz = np.tile(np.arange(config.nz), config.nx)
    di = np.abs(ix[:, None] - ix[None, :])
    dj = np.abs(iz[:, None] - iz[None, :])
    d2 = np.sum((cells_np[:, None, :] - cells_np[None, :, :]) ** 2, -1)
    trans = jnp.asarray(np.where((di <= config.max_shift) & (dj <= config.max_shift),
                                 config.move_weight * d2, 1e6), jnp.float32)

    def forward(cost, node_s):
        total = cost[:, None] + trans  # [from, to]
        arg = jnp.argmin(total, axis=0)
        return jnp.min(total, axis=0) + node_s, arg

    cost, args = jax.lax.scan(forward, node[0], node[1:])
    last = jnp.argmin(cost)

    def backward(idx, arg_s):
        prev = arg_s[idx]
        return prev, idx

    first, idxs = jax.lax.scan(backward, last, args, reverse=True)
    path = jnp.concatenate([first[None], idxs])
    return Plan(y=ys, xz=cells[path], clearance=clear[jnp.arange(n_s), path])


def act(plan_: Plan, pos, v_max, config: ExpertConfig = ExpertConfig()):
    """Velocity command [vx, vy, vz] (m/s) following `plan_` from position `pos`."""
    y_t = pos[1] + config.lookahead
    tx = jnp.interp(y_t, plan_.y, plan_.xz[:, 0])
    tz = jnp.interp(y_t, plan_.y, plan_.xz[:, 1])
    # Sharpness of the path just ahead: lateral metres per metre along y.
    ya = pos[1] + jnp.linspace(0.0, 2.0 * config.lookahead, 5)
    xa = jnp.interp(ya, plan_.y, plan_.xz[:, 0])
    za = jnp.interp(ya, plan_.y, plan_.xz[:, 1])
    slope = jnp.max(jnp.hypot(jnp.diff(xa), jnp.diff(za))) / (ya[1] - ya[0])
    err = jnp.hypot(tx - pos[0], tz - pos[2])
    vy = config.cruise / (1.0 + config.turn_slowdown * (slope + err))
    vx = config.lateral_gain * (tx - pos[0])
    vz = config.lateral_gain * (tz - pos[2])
    return jnp.clip(jnp.stack([vx, vy, vz]), -v_max, v_max)


def expert_policy(env, config: ExpertConfig = ExpertConfig()):
    """`(init, act)` for `envs.rollout.rollout`: plan the episode's layout at reset, then track
    the plan from the drone's position. `env` is a `CorridorEnv`."""

    def init(state):
        return plan(env.world, state.info["layout"], config)

    def step(plan_: Plan, state, first):
        # In the env's own units: m/s, or with unit actions the command over v_max.
        command = act(plan_, flight.position(state.pipeline_state), env.v_max, config)
        return command / env.action_scale, plan_

    return init, step
