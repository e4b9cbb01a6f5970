"""On-device sequence replay: a time-major ring buffer per drone (paper Table 4's pool).

Every field is its own array `[capacity, num_drones, ...]` in its own dtype (images stay
uint8: 37 KB a frame at 144 x 256 instead of 147 KB as float32), written one time step for
all drones at once, so consecutive rows of a column are consecutive decisions of one drone.
The write pointer and fill level are device scalars: no Python-side counters, so `add` and
`sample` live inside the jitted training loop.

A record at time t holds what the agent saw and did there and what followed:

    obs_t, first_t (obs_t starts an episode), last_t (obs_t ended one: its action is void),
    action_t, reward_t, terminated_t, truncated_t (of the step from obs_t to obs_{t+1})

`sample` draws windows of `length` consecutive records (burn_in + eta + n_step for GTrXL-SAC)
that never wrap past the write pointer. Windows may span an episode boundary: the agent's
attention is masked at `first`, and a transition t -> t+1 counts only where `last_t` is 0.
The obs at a `last` record is the episode's true final observation (the environment resets
one step later), so a truncated transition bootstraps from it and a terminated one does not.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Replay:
    data: dict  # field -> [capacity, num_drones, ...]
    ptr: jax.Array  # next row to write
    size: jax.Array  # rows written, at most capacity

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]

    @property
    def num_drones(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[1]


def init(example, capacity: int, num_drones: int) -> Replay:
    """An empty buffer shaped like `example` (one drone's record; shapes and dtypes kept)."""
    if capacity < 2:
        raise ValueError(f"replay capacity per drone = {capacity}: need at least 2 rows")
    data = jax.tree.map(lambda x: jnp.zeros((capacity, num_drones) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return Replay(data=data, ptr=jnp.int32(0), size=jnp.int32(0))


def add(buf: Replay, record) -> Replay:
    """Write one time step for all drones (`record` leaves `[num_drones, ...]`)."""
    data = jax.tree.map(lambda a, x: a.at[buf.ptr].set(x.astype(a.dtype)), buf.data, record)
    return Replay(data=data, ptr=(buf.ptr + 1) % buf.capacity, size=jnp.minimum(buf.size + 1, buf.capacity))


def can_sample(buf: Replay, length: int):
    return buf.size >= length


def sample(buf: Replay, key, batch: int, length: int):
    """`batch` windows of `length` consecutive records: leaves `[batch, length, ...]`.

    Start offsets are uniform over the windows that lie wholly inside the written rows
    (oldest row = ptr - size), drones uniform. Call only when `can_sample`.
    """
    k_start, k_drone = jax.random.split(key)
    span = jnp.maximum(buf.size - length + 1, 1)
    offset = jax.random.randint(k_start, (batch,), 0, span)
    start = (buf.ptr - buf.size + offset) % buf.capacity
    rows = (start[:, None] + jnp.arange(length)[None, :]) % buf.capacity  # [B, L]
    drones = jax.random.randint(k_drone, (batch,), 0, buf.num_drones)
    return jax.tree.map(lambda a: a[rows, drones[:, None]], buf.data)
