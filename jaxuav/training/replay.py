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

`Demos` holds fixed demonstration episodes in the same record layout, one per column;
`sample_mixed` draws a share of each batch from them beside the online replay (RLPD's
symmetric sampling, Ball et al. 2023).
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


def sample(buf: Replay, key, batch: int, length: int, fetch=None):
    """`batch` windows of `length` consecutive records: leaves `[batch, length, ...]`.

    Start offsets are uniform over the windows that lie wholly inside the written rows
    (oldest row = ptr - size), drones uniform. Call only when `can_sample`. `fetch(data, rows,
    drones)` gathers them (default `take`; a replay split over devices passes
    `sharding.gather_windows`'s, which returns the same windows)."""
    k_start, k_drone = jax.random.split(key)
    span = jnp.maximum(buf.size - length + 1, 1)
    offset = jax.random.randint(k_start, (batch,), 0, span)
    start = (buf.ptr - buf.size + offset) % buf.capacity
    rows = (start[:, None] + jnp.arange(length)[None, :]) % buf.capacity  # [B, L]
    drones = jax.random.randint(k_drone, (batch,), 0, buf.num_drones)
    return (fetch or take)(buf.data, rows, drones)


def take(data: dict, rows, drones):
    """The records at `rows` [B, L] of columns `drones` [B]: leaves `[B, L, ...]`."""
    return jax.tree.map(lambda a: a[rows, drones[:, None]], data)


@struct.dataclass
class Demos:
    """A fixed set of demonstration episodes, one per column: `data` holds records as the
    replay does (`[rows, episodes, ...]`), each episode from its first record at row 0 to its
    final observation (a `last` record) at row `ends[e] + 1`; the rows after it repeat that
    record, void as every `last` record is, so a window reaching past an episode's end carries
    no transition there. `success` [episodes] says which reached the goal."""

    data: dict
    ends: jax.Array  # [episodes] int: row of each episode's last transition
    success: jax.Array  # [episodes] float

    @property
    def episodes(self) -> int:
        return self.ends.shape[0]


def demos_from_rollout(records: dict, final_obs, end_step, success, length: int) -> Demos:
    """`Demos` from `envs.rollout.rollout`'s per-step records (`[episodes, steps, ...]`, one
    record per decision as `add` takes them) and each episode's final observation
    (`final_obs` leaves `[episodes, ...]`, the state its done step reached), padded with
    `length` void rows so that a window of `length` may start at any transition."""
    steps = jax.tree.leaves(records)[0].shape[1]
    t = jnp.arange(steps + 1 + length)

    def pad(x, close):
        # [episodes, steps, ...] -> [rows, episodes, ...]: the episode's records up to its
        # end, then its closing record.
        padded = jnp.concatenate([x, jnp.zeros((x.shape[0], t.shape[0] - steps) + x.shape[2:], x.dtype)], 1)
        keep = (t[None, :] <= end_step[:, None]).reshape(padded.shape[:2] + (1,) * (x.ndim - 2))
        return jnp.swapaxes(jnp.where(keep, padded, close[:, None].astype(x.dtype)), 0, 1)

    data = {}
    for name, x in records.items():
        if name == "obs":
            data[name] = jax.tree.map(pad, x, final_obs)
        else:
            # The record of an episode's final observation: no action or reward follows it.
            fill = 1 if name == "last" else 0
            data[name] = pad(x, jnp.full(x.shape[:1] + x.shape[2:], fill, x.dtype))
    return Demos(data=data, ends=end_step.astype(jnp.int32), success=jnp.asarray(success, jnp.float32))


def sample_demos(demos: Demos, key, batch: int, length: int):
    """`batch` windows of `length` records from the demonstrations: each window starts at a
    transition drawn uniformly over all of them (an episode in proportion to its length, a
    start uniform within it), so every demonstrated transition leads a window equally often."""
    k_ep, k_start = jax.random.split(key)
    counts = (demos.ends + 1).astype(jnp.float32)
    episode = jax.random.categorical(k_ep, jnp.log(counts), shape=(batch,))
    start = jax.random.randint(k_start, (batch,), 0, demos.ends[episode] + 1)
    rows = start[:, None] + jnp.arange(length)[None, :]
    return jax.tree.map(lambda a: a[rows, episode[:, None]], demos.data)


def sample_mixed(buf: Replay, demos: Demos | None, key, batch: int, demo_batch: int, length: int, fetch=None):
    """RLPD's symmetric sampling (Ball et al. 2023): `batch` windows, the last `demo_batch` of
    them from `demos` and the rest from the online replay; the online replay alone when
    `demos` is None. `fetch` gathers the online windows (`sample`)."""
    if demos is None:
        return sample(buf, key, batch, length, fetch)
    k_online, k_demo = jax.random.split(key)
    online = sample(buf, k_online, batch - demo_batch, length, fetch)
    shown = sample_demos(demos, k_demo, demo_batch, length)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b], 0), online, shown)
