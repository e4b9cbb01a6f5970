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


def _episodes():
    """Two hand-made episodes in rollout's layout [episodes, steps]: episode 0 ends at step 1,
    episode 1 at step 3 (of 4). Rewards encode (episode, step); final observations are 90 + e."""
    steps = 4
    e = jnp.arange(2)[:, None]
    t = jnp.arange(steps)[None, :]
    records = {
        "obs": {"state": (10.0 * e + t).astype(jnp.float32)[..., None]},
        "first": jnp.broadcast_to(t == 0, (2, steps)),
        "last": jnp.zeros((2, steps), bool),
        "action": jnp.ones((2, steps, 3), jnp.float32),
        "reward": (100.0 * (e + 1) + t).astype(jnp.float32),
        "terminated": jnp.zeros((2, steps), jnp.float32).at[0, 1].set(1.0),
        "truncated": jnp.zeros((2, steps), jnp.float32).at[1, 3].set(1.0),
    }
    final_obs = {"state": jnp.array([[90.0], [91.0]], jnp.float32)}
    return replay.demos_from_rollout(records, final_obs, jnp.array([1, 3]), jnp.array([0.0, 1.0]), length=2)


def test_demos_hold_each_episode_then_its_final_observation_then_void_rows():
    d = _episodes()
    assert d.data["reward"].shape == (4 + 1 + 2, 2)  # steps + final observation + window padding
    np.testing.assert_array_equal(d.data["obs"]["state"][:, 0, 0], [0, 1, 90, 90, 90, 90, 90])
    np.testing.assert_array_equal(d.data["obs"]["state"][:, 1, 0], [10, 11, 12, 13, 91, 91, 91])
    np.testing.assert_array_equal(d.data["last"][:, 0], [0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(d.data["last"][:, 1], [0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(d.data["reward"][:, 0], [100, 101, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(d.data["terminated"][:, 0], [0, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(d.data["truncated"][:, 1], [0, 0, 0, 1, 0, 0, 0])
    np.testing.assert_array_equal(d.data["action"][2:, 0], 0.0)  # no action follows the end
    np.testing.assert_array_equal(d.data["first"][:, 1], [1, 0, 0, 0, 0, 0, 0])
    assert d.episodes == 2 and list(np.asarray(d.success)) == [0.0, 1.0]


def test_demo_windows_start_at_every_transition_equally_often():
    d = _episodes()
    w = jax.jit(lambda k: replay.sample_demos(d, k, 40_000, 2))(jax.random.PRNGKey(0))
    starts = np.asarray(w["reward"][:, 0])
    # 2 transitions of episode 0 and 4 of episode 1: each leads 1/6 of the windows.
    values, counts = np.unique(starts, return_counts=True)
    np.testing.assert_array_equal(values, [100, 101, 200, 201, 202, 203])
    np.testing.assert_allclose(counts / counts.sum(), 1 / 6, atol=0.01)
    # Consecutive records of one episode: the window after episode 0's last transition is void.
    np.testing.assert_array_equal(np.asarray(w["last"][starts == 101, 1]), True)
    np.testing.assert_array_equal(np.asarray(w["reward"][starts == 202, 1]), 203)


def test_mixed_batches_take_the_stated_share_from_the_demos():
    d = _episodes()
    online_example = jax.tree.map(lambda x: x[0, 0], d.data)
    buf = replay.init(online_example, capacity=8, num_drones=3)
    for _ in range(8):
        buf = replay.add(buf, jax.tree.map(lambda x: jnp.full((3,) + x.shape, -1, x.dtype), online_example))
    w = replay.sample_mixed(buf, d, jax.random.PRNGKey(1), batch=10, demo_batch=4, length=2)
    from_demos = np.asarray(w["reward"][:, 0]) >= 0
    np.testing.assert_array_equal(from_demos, [False] * 6 + [True] * 4)
    alone = replay.sample_mixed(buf, None, jax.random.PRNGKey(1), batch=10, demo_batch=4, length=2)
    assert np.all(np.asarray(alone["reward"]) == -1.0)
