"""Replay ring buffer: dtypes, wrap-around, windows inside written rows and in order."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav.training import replay


def rec(t, n=3):
    """Record of time t for n drones; values encode (t, drone) so samples can be decoded."""
    d = jnp.arange(n)
    return {
        "obs": {"state": jnp.stack([jnp.full(n, t, jnp.float32), d.astype(jnp.float32)], -1),
                "image": jnp.full((n, 2, 3), t % 256, jnp.uint8)},
        "action": jnp.zeros((n, 3), jnp.float32),
        "first": (jnp.full(n, t) % 5 == 0),
        "reward": jnp.full(n, t, jnp.float32),
    }


def example():
    return jax.tree.map(lambda x: x[0], rec(0))


def test_dtypes_and_shapes_kept():
    buf = replay.init(example(), capacity=8, num_drones=3)
    assert buf.data["obs"]["image"].dtype == jnp.uint8 and buf.data["obs"]["image"].shape == (8, 3, 2, 3)
    assert buf.data["first"].dtype == jnp.bool_ and buf.data["reward"].dtype == jnp.float32
    buf = replay.add(buf, rec(1))
    assert buf.data["obs"]["image"].dtype == jnp.uint8
    w = replay.sample(buf, jax.random.PRNGKey(0), 4, 1)
    assert w["obs"]["image"].dtype == jnp.uint8 and w["obs"]["image"].shape == (4, 1, 2, 3)


def test_wrap_around_keeps_the_newest_rows():
    buf = replay.init(example(), capacity=5, num_drones=3)
    add = jax.jit(replay.add)
    for t in range(12):
        buf = add(buf, rec(t))
    assert int(buf.ptr) == 12 % 5 and int(buf.size) == 5
    times = sorted(np.asarray(buf.data["reward"][:, 0]).tolist())
    assert times == [7.0, 8.0, 9.0, 10.0, 11.0]


@pytest.mark.parametrize("steps", [6, 23])
def test_windows_are_consecutive_one_drone_and_never_cross_the_write_pointer(steps):
    cap, length = 10, 4
    buf = replay.init(example(), capacity=cap, num_drones=3)
    for t in range(steps):
        buf = replay.add(buf, rec(t))
    w = jax.jit(replay.sample, static_argnums=(2, 3))(buf, jax.random.PRNGKey(1), 512, length)
    t = np.asarray(w["obs"]["state"][..., 0])
    drone = np.asarray(w["obs"]["state"][..., 1])
    np.testing.assert_array_equal(np.diff(t, axis=1), 1.0)  # consecutive, in time order
    assert (drone == drone[:, :1]).all()  # one drone per window
    oldest = max(0, steps - cap)
    assert t.min() >= oldest and t.max() <= steps - 1  # only written, still-held rows
    # Every admissible start is drawn (uniform over the windows inside the data).
    assert set(t[:, 0].astype(int)) == set(range(oldest, steps - length + 1))
    assert set(drone[:, 0].astype(int)) == {0, 1, 2}
    np.testing.assert_array_equal(np.asarray(w["obs"]["image"][:, :, 0, 0]), t.astype(np.uint8))


def test_can_sample_and_bad_capacity():
    buf = replay.init(example(), capacity=4, num_drones=1)
    assert not bool(replay.can_sample(buf, 2))
    buf = replay.add(buf, jax.tree.map(lambda x: x[:1], rec(0)))
    buf = replay.add(buf, jax.tree.map(lambda x: x[:1], rec(1)))
    assert bool(replay.can_sample(buf, 2))
    with pytest.raises(ValueError, match="capacity"):
        replay.init(example(), capacity=1, num_drones=1)
