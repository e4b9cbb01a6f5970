"""CorridorEnv under brax's own training wrappers (`ForBrax`), environments by name, unit actions."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs import training as brax_training
from brax.envs.base import Wrapper
from brax.training import acting

from jaxuav import envs
from jaxuav.envs import corridor as E
from jaxuav.envs import expert as X
from jaxuav.fields import ConfigError
from jaxuav.sim import camera as cam
from jaxuav.training import config as C
from jaxuav.training import program as T

from probe_envs import SHORT_SCENE

EPISODE_LENGTH = 6
STEPS = 14
# Unit actions, one drone each: hover, forward at 0.6 m/s (both fly to the step limit), and
# two descents into the floor 0.75 m below the start (terminations before it).
COMMANDS = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, -1.0], [0.0, 0.5, -0.6]], jnp.float32)


@pytest.fixture(scope="module")
def short_scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "short.toml"
    path.write_text(SHORT_SCENE)
    return str(path)


class Tagged(Wrapper):
    """A wrapper's own metric: its step count, which the env's steps and resets must keep."""

    def reset(self, rng):
        s = self.env.reset(rng)
        return s.replace(metrics={**s.metrics, "tag": jnp.float32(0.0)})

    def step(self, state, action):
        s = self.env.step(state, action)
        return s.replace(metrics={**s.metrics, "tag": s.metrics["tag"] + 1.0})


@pytest.fixture(scope="module")
def unrolled(short_scene):
    """A rollout as brax's PPO collects one (`acting.generate_unroll`, its extra fields) through
    `brax.envs.training.wrap`, of an env whose own `max_steps` (3) is below the wrapper's
    episode length (6)."""
    env = envs.make(short_scene, unit_actions=True, max_steps=3)
    benv = brax_training.wrap(Tagged(E.ForBrax(env)), episode_length=EPISODE_LENGTH, action_repeat=1)

    def run(keys, key):
        s0 = benv.reset(keys)
        final, data = acting.generate_unroll(benv, s0, lambda obs, k: (COMMANDS, {}), key, STEPS,
                                             extra_fields=("truncation", "steps", "episode_done", "episode_metrics"))
        return s0, final, data

    s0, final, data = jax.jit(run)(jax.random.split(jax.random.PRNGKey(0), len(COMMANDS)), jax.random.PRNGKey(1))
    return benv, s0, final, jax.tree.map(np.asarray, data)


def test_brax_wrap_ends_truncates_and_restarts_episodes(unrolled):
    benv, s0, final, data = unrolled
    extras = data.extras["state_extras"]
    done, trunc, steps = 1.0 - data.discount, extras["truncation"], extras["steps"]
    collided = extras["episode_metrics"]["episode/collision"]
    t = np.arange(STEPS)
    for i in range(len(COMMANDS)):
        # Each episode restarts from the drone's first state, so with a constant action every
        # episode is the first one again, to the bit: hovering and slow drones run to the
        # wrapper's step limit (not the env's max_steps), the descents end at the floor.
        n = int(np.argmax(done[:, i] > 0)) + 1
        assert n == EPISODE_LENGTH if i < 2 else 2 <= n < EPISODE_LENGTH
        np.testing.assert_array_equal(done[:, i], ((t + 1) % n == 0).astype(np.float32))
        np.testing.assert_array_equal(steps[:, i], t % n + 1)  # from 1 again on the step after an end
        np.testing.assert_array_equal(data.reward[:, i], data.reward[t % n, i])
        ends = done[:, i] > 0
        # Truncation exactly at episode_length for the drones that fly on; a termination has none.
        np.testing.assert_array_equal(trunc[:, i], ends.astype(np.float32) if i < 2 else np.zeros(STEPS))
        np.testing.assert_array_equal(collided[ends, i], 0.0 if i < 2 else 1.0)
        # The state where done is set already holds the first observation (brax's reset).
        first_obs = np.asarray(s0.obs["state"][i])
        np.testing.assert_array_equal(data.next_observation["state"][ends, i],
                                      np.broadcast_to(first_obs, (ends.sum(),) + first_obs.shape))
    # The env's own episode statistics restarted with brax's reset and count what the wrapper does.
    np.testing.assert_array_equal(np.asarray(final.pipeline_state.info["episode"].steps), steps[-1])
    # The command flown is v_max times the unit action (a done state holds the first state's zeros).
    flying = steps[-1] < EPISODE_LENGTH
    np.testing.assert_array_equal(np.asarray(final.pipeline_state.info["command"])[flying],
                                  np.asarray(COMMANDS * jnp.float32(benv.v_max))[flying])


def test_brax_wrap_merges_metrics_and_sums_episodes(unrolled):
    benv, _, final, data = unrolled
    em = data.extras["state_extras"]["episode_metrics"]
    done = 1.0 - data.discount
    # The wrapper's metric survives every env step and reset: it counts the whole rollout.
    assert float(np.asarray(final.metrics["tag"]).min()) == STEPS
    assert set(final.metrics) == {"tag", *jax.eval_shape(benv.unwrapped.reset, jax.random.PRNGKey(0)).metrics}
    for i in range(len(COMMANDS)):
        start = 0
        for end in np.flatnonzero(done[:, i]):
            n = end - start + 1
            assert em["length"][end, i] == n
            np.testing.assert_allclose(em["sum_reward"][end, i], data.reward[start:end + 1, i].sum(), rtol=1e-6)
            # Sums of the running metrics over the episode: 1 + ... + n steps (the env's count
            # restarted at 0), and the tag of each global step start + 1 .. end + 1.
            assert em["episode/steps"][end, i] == n * (n + 1) / 2
            assert em["tag"][end, i] == sum(range(start + 1, end + 2))
            assert em["episode/timeout"][end, i] == 0.0  # a timeout is the wrapper's truncation
            start = end + 1


def test_a_step_from_a_done_state_holds_it(unrolled):
    """What keeps a crashed drone still through EpisodeWrapper's further action repeats."""
    _, s0, final, _ = unrolled
    hold = jax.jit(jax.vmap(E.ForBrax.hold_done))
    done = s0.replace(done=jnp.ones_like(s0.done), reward=jnp.full_like(s0.reward, 3.0))
    held = hold(done, final)
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)),
                                     held, done.replace(reward=jnp.zeros_like(s0.reward))))
    on = hold(final.replace(done=jnp.zeros_like(final.done)), s0)
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), on, s0))


def test_render_draws_the_depth_camera_of_a_trajectory(unrolled):
    benv, s0, _, _ = unrolled
    one_pixel = cam.Camera(height=1, width=1, max_range=20.0)  # the ray straight ahead
    p = np.asarray(s0.pipeline_state.drone.data.qpos[:, :3])
    # The drones start level, looking along +y at the cylinder (x = 0.3, r = 0.4, y = 3.5)
    # where it stands in front of them, and down the open corridor (a miss: max_range) elsewhere.
    ahead = np.abs(p[:, 0] - 0.3) < 0.4
    assert ahead.any() and not ahead.all()
    depth = np.where(ahead, 3.5 - np.sqrt(np.maximum(0.16 - (p[:, 0] - 0.3) ** 2, 0.0)) - p[:, 1], 20.0)
    trajectory = [jax.tree.map(lambda x, i=i: x[i], s0.pipeline_state) for i in range(len(COMMANDS))]
    frames = benv.render(trajectory, camera=one_pixel)
    assert [f.shape for f in frames] == [(1, 1)] * len(COMMANDS) and frames[0].dtype == np.uint8
    np.testing.assert_allclose([int(f[0, 0]) for f in frames], 255.0 * (1.0 - depth / 20.0), atol=1.0)


def test_a_bare_corridor_env_under_brax_wrappers_is_refused(short_scene):
    benv = brax_training.wrap(envs.make(short_scene), episode_length=4)
    s0 = jax.eval_shape(benv.reset, jax.random.split(jax.random.PRNGKey(0), 2))
    with pytest.raises(ValueError, match=r"wrap ForBrax\(env\) instead"):
        jax.eval_shape(benv.step, s0, jnp.zeros((2, 3)))
    with pytest.raises(TypeError, match="adapts a CorridorEnv"):
        E.ForBrax(Tagged(envs.make(short_scene)))


def test_unit_actions_fly_exactly_the_m_s_command(short_scene):
    """With unit actions the step is the m/s env's step of v_max * action: one program."""
    unit = envs.make(short_scene, unit_actions=True)
    ms = unit.replace_config(unit_actions=False)
    assert (unit.action_limit, unit.action_scale, ms.action_limit, ms.action_scale) == (1.0, 2.0, 2.0, 1.0)
    assert unit.v_max == ms.v_max == 2.0 and unit.dt == ms.dt == unit.decision_dt == pytest.approx(0.2)
    s = jax.eval_shape(unit.reset, jax.random.PRNGKey(0))
    a = jax.ShapeDtypeStruct((3,), jnp.float32)
    scaled = jax.make_jaxpr(lambda s, a: ms.step(s, a * jnp.float32(ms.v_max)))(s, a)
    assert str(jax.make_jaxpr(unit.step)(s, a)) == str(scaled)
    # The expert and the agents act in the env's units.
    plan = X.Plan(y=jnp.linspace(-1.0, 8.0, 10), xz=jnp.tile(jnp.array([0.8, 1.5]), (10, 1)), clearance=jnp.ones(10))

    def expert_actions(plan, qpos):  # of a drone at qpos: the expert reads its position alone
        state = types.SimpleNamespace(pipeline_state=types.SimpleNamespace(data=types.SimpleNamespace(qpos=qpos)))
        return [X.expert_policy(e)[1](plan, state, True)[0] for e in (unit, ms)]

    a_unit, a_ms = map(np.asarray, jax.jit(expert_actions)(plan, jnp.array([0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0])))
    assert np.abs(a_ms).max() > 0.5
    np.testing.assert_array_equal(a_unit * 2.0, a_ms)
    assert T.make_train(C.preset("cpu", env={"unit_actions": True})).v_max == 1.0
    assert T.make_train(C.preset("cpu")).v_max == 2.0


def test_registry_names_the_shipped_scenes_and_refuses_others(short_scene):
    assert envs.registered() == ("env1", "env2", "env3", "random")
    env = envs.make("env1", obs="multimodal", camera={"height": 8, "width": 16})
    assert isinstance(env, E.CorridorEnv) and env.world.scene.name == "env1"
    assert env.config == E.EnvConfig(obs="multimodal", camera=cam.Camera(height=8, width=16))
    assert env.observation_size == {"state": (10,), "image": (8, 16)}
    assert envs.make("env3", camera=cam.Camera(height=4)).config.camera.height == 4
    assert envs.make(short_scene).world.corridor.goal_y == 7.0
    with pytest.raises(ValueError, match=r"^unknown environment 'env9': expected one of env1, env2, env3, random or"):
        envs.make("env9")
    with pytest.raises(ConfigError, match=r"unknown field 'ob' \(did you mean obs\?\)"):
        envs.make("env1", ob="multimodal")
    with pytest.raises(ConfigError, match="unit_actions = 1: expected true or false"):
        envs.make("env1", unit_actions=1)
