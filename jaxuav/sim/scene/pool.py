"""A pool of obstacles (a scene's `[pool]` table): which of them a layout holds, in what
order, and where along y.

Every obstacle of a pool keeps its geom slots in every layout (a compiled world's shapes are
static). A layout draws a count n in `count`, n of the pool without replacement (each draw in
proportion to its `weight`), an order (`order`: shuffled, or the file's), the first one's
near edge in `first_y` and each free gap in `gap`, and moves each drawn obstacle rigidly
along y so that its near edge lies there: its own y extent (the bounds of its drawn
primitives, `layout.prim_aabb`) sets where the next one starts. An obstacle not drawn is
parked: moved along y until its far edge lies `PARK_GAP` m behind the back wall. No ray from
inside the corridor reaches it (the back wall, an infinite plane, is nearer along every ray
that goes back), no point of the corridor is nearer to it than to the back wall, so neither
the camera, nor a collision, nor the expert's clearance sees it; `Layout.obstacle_present`
says which obstacles are in the corridor, and the passes and reward r1 count those alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxuav.sim import geometry as G
from jaxuav.sim.scene.layout import EXPAND, NUM_WALLS, Layout, host, prim_aabb
from jaxuav.sim.scene.schema import Corridor, Obstacle, Pool

PARK_GAP = 100.0  # m from the back wall to a parked obstacle's far edge


def line_up(present, rank, obstacle_y, first_y, gaps, back_y: float):
    """The y shift [N] that moves each obstacle to its place: those `present` in the order of
    `rank` (lowest first), the first's near edge at `first_y`, `gaps[j]` free metres after the
    j-th; the others parked (`PARK_GAP` behind the back wall). `obstacle_y` [N, 2] are the
    obstacles' near and far edges before the move."""
    extent = obstacle_y[:, 1] - obstacle_y[:, 0]
    order = jnp.argsort(jnp.where(present, rank, jnp.inf))  # the present ones first
    step = extent[order] + gaps
    near_in_order = first_y + jnp.concatenate([jnp.zeros(1, step.dtype), jnp.cumsum(step)[:-1]])
    near = jnp.zeros_like(extent).at[order].set(near_in_order)
    near = jnp.where(present, near, back_y - PARK_GAP - extent)
    return near - obstacle_y[:, 0]


def draw(pool: Pool, key, obstacle_y, back_y: float, most=None):
    """One layout's draw: (present [N] bool, y shift [N]) for obstacles whose edges before
    the move are `obstacle_y` [N, 2] (pure, jittable, vmappable over keys). `most` (an
    integer, traced or not; a curriculum's level) caps the count: n uniform in
    [count[0], min(count[1], max(most, count[0]))]; None draws over the whole range."""
    n_obs = obstacle_y.shape[0]
    k_n, k_pick, k_order, k_first, k_gap = jax.random.split(key, 5)
    hi = pool.count[1] if most is None else jnp.clip(most, pool.count[0], pool.count[1])
    n = jax.random.randint(k_n, (), pool.count[0], hi + 1)
    # n of the pool without replacement, each in proportion to its weight: the n largest of
    # log(weight) + Gumbel noise (with equal weights, every n-subset equally likely).
    score = jnp.log(jnp.asarray(pool.weights, jnp.float32)) + jax.random.gumbel(k_pick, (n_obs,))
    present = jnp.argsort(jnp.argsort(-score)) < n
    if pool.order == "shuffle":
        rank = jax.random.uniform(k_order, (n_obs,))
    else:
        rank = jnp.arange(n_obs, dtype=jnp.float32)
    first_y = jax.random.uniform(k_first, (), minval=pool.first_y[0], maxval=pool.first_y[1])
    gaps = jax.random.uniform(k_gap, (n_obs,), minval=pool.gap[0], maxval=pool.gap[1])
    return present, line_up(present, rank, obstacle_y, first_y, gaps, back_y)


def nominal(pool: Pool, obstacle_y, back_y: float):
    """The nominal layout's (present, y shift): the first `count`[1] obstacles of the file, in
    its order, at the middle of `first_y` and of `gap` (what a pool scene's MJCF and a figure
    without samples show)."""
    n_obs = obstacle_y.shape[0]
    present = jnp.arange(n_obs) < pool.count[1]
    gaps = jnp.full((n_obs,), 0.5 * (pool.gap[0] + pool.gap[1]), jnp.float32)
    return present, line_up(present, jnp.arange(n_obs, dtype=jnp.float32), obstacle_y,
                            jnp.float32(0.5 * (pool.first_y[0] + pool.first_y[1])), gaps, back_y)


def geom_obstacle(spans) -> np.ndarray:
    """[G - NUM_WALLS] the obstacle (file index) each obstacle geom slot belongs to."""
    return np.concatenate([np.full(b - a, i) for i, (a, b) in enumerate(spans)]).astype(np.int32) if spans \
        else np.zeros(0, np.int32)


def place(layout: Layout, present, shift, spans) -> Layout:
    """`layout` with each obstacle moved along y by `shift` [N] and `present` recorded."""
    owner = geom_obstacle(spans)
    geom_shift = jnp.concatenate([jnp.zeros(NUM_WALLS, jnp.float32), jnp.asarray(shift, jnp.float32)[owner]])
    return layout.replace(
        geom_pos=layout.geom_pos.at[:, 1].add(geom_shift),
        obstacle_y=layout.obstacle_y + jnp.asarray(shift, jnp.float32)[:, None],
        obstacle_present=jnp.asarray(present, bool),
    )


def y_bounds(prims) -> np.ndarray:
    """[..., 2] the near and far y of an obstacle's primitives whose numpy arrays carry leading
    batch axes (`prim_aabb`'s y bounds, for many draws at once on the host)."""
    near, far = [], []
    for q in prims:
        if q.type == G.SPHERE:
            ext = q.size[..., 0]
        elif q.type == G.CAPSULE:
            ext = np.abs(G.quat_rotate(q.quat, np.array([0.0, 0.0, 1.0]), np)[..., 1]) * q.size[..., 1] + q.size[..., 0]
        else:  # a box: |R| s along y
            ext = sum(np.abs(G.quat_rotate(q.quat, e, np)[..., 1]) * q.size[..., i] for i, e in enumerate(np.eye(3)))
        near.append(q.pos[..., 1] - ext)
        far.append(q.pos[..., 1] + ext)
    return np.stack([np.min(near, axis=0), np.max(far, axis=0)], axis=-1).astype(np.float32)


def max_y_extent(o: Obstacle, c: Corridor) -> float:
    """An upper bound (m) of obstacle `o`'s y extent over every draw of its ranges.

    A y extent grows with each size field (depth, length, radius, thickness), so it is
    largest at the high end of the ranges, except where an angle or two y coordinates are
    drawn: a box turned by a drawn angle spans at most its diagonal, a capsule at most its
    largest y difference between ends plus its diameter."""
    hi = o.hi
    if o.kind == "capsule":
        dy = max(abs(hi["to"][1] - o.lo["from"][1]), abs(hi["from"][1] - o.lo["to"][1]))
        return float(dy + 2 * hi["radius"])
    if o.kind == "box" and not np.array_equal(o.lo["euler"], hi["euler"]):
        return float(np.linalg.norm(hi["size"]))
    prims = [host(q) for q in EXPAND[o.kind]({k: jnp.asarray(v, jnp.float32) for k, v in hi.items()}, c)]
    return float(max(prim_aabb(q, np)[1][1] for q in prims) - min(prim_aabb(q, np)[0][1] for q in prims))


def longest(pool: Pool, extents) -> float:
    """The far edge (y) of the longest draw: `count`[1] of the largest extents after
    `first_y`'s high end, each gap at its high end."""
    n = pool.count[1]
    return float(pool.first_y[1] + sum(sorted(extents, reverse=True)[:n]) + max(n - 1, 0) * pool.gap[1])
