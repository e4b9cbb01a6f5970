"""Dynamics randomisation and sensor models: their laws, their plumbing, and the default
program unchanged."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav.envs import corridor as E
from jaxuav.fields import ConfigError
from jaxuav.sim import camera as cam
from jaxuav.sim import flight
from jaxuav.sim import quadrotor as Q
from jaxuav.sim import randomize as rnd
from jaxuav.sim import scene as sc
from jaxuav.sim import sensors as sens

SMALL = cam.Camera(height=9, width=16)

# A fixed multimodal rollout (4 drones, 24 AutoReset steps, episodes of 10 decisions, so two
# resets each) as the code before the dynamics and sensor models computed it: jax 0.10.2 on
# the CPU at the suite's XLA optimisation level 0 (tests/conftest.py).
BEFORE = {
    "pos": [[0.237756609916687, 0.28482362627983093, 0.9270053505897522],
            [-0.4420923888683319, 0.15007144212722778, 0.9552413821220398],
            [0.28508681058883667, 0.4956774413585663, 0.8472627401351929],
            [0.08448619395494461, -0.125646710395813, 0.8531453609466553]],
    "returns": [0.9466246999800205, 0.947904946282506, 0.9469523970037699, 0.9475125810131431],
    "ends": 8,
    "state_sums": [10.17637929467842, 1.9108511837366677, 6.84304616686768, 0.13575944230797177],
    "image_sums": [708405, 717069, 708603, 711523],
}
BEFORE_JAX = "0.10.2"


def _fingerprint(env, n=4, steps=24):
    w = E.AutoReset(env)
    t = jnp.arange(steps, dtype=jnp.float32)[:, None, None]
    d = jnp.arange(n, dtype=jnp.float32)[None, :, None]
    acts = jnp.concatenate([0.8 * jnp.sin(0.7 * t + d), 1.5 + 0 * t * d, 0.5 * jnp.cos(0.3 * t - d)], -1)

    @jax.jit
    def run(keys):
        def body(s, a):
            s = jax.vmap(w.step)(s, a)
            return s, (s.reward, s.done, s.obs["state"], jnp.sum(s.obs["image"].astype(jnp.int32), (1, 2)))
        return jax.lax.scan(body, jax.vmap(w.reset)(keys), acts)

    s, (r, done, st, img) = run(jax.random.split(jax.random.PRNGKey(7), n))
    r, st = np.asarray(r, np.float64), np.asarray(st, np.float64)
    return s, {"pos": np.asarray(flight.position(s.pipeline_state)).tolist(), "returns": r.sum(0).tolist(),
               "ends": int(np.asarray(done).sum()), "state_sums": st.sum((0, 2)).tolist(),
               "image_sums": np.asarray(img).sum(0).tolist()}


def test_default_flies_as_before():
    """Zero sections add nothing: no info keys, and the rollout's numbers are those of the
    code before the models: the episode ends and the images' integer sums exactly, the floats
    to float32 rounding. The floats match the recording bit for bit on the machine that
    made it, and move in their last bits with XLA's CPU code generation (2 ulps of a
    position on an AMD EPYC at the same jax and XLA level), as any float32 program does."""
    cfg = E.EnvConfig(obs="multimodal", camera=SMALL, max_steps=10)
    assert cfg.dynamics == rnd.DynamicsNoise() and not cfg.dynamics.active and not cfg.sensors.active
    s, got = _fingerprint(E.CorridorEnv("env1", cfg))
    assert not {"dynamics", "gust", "noise_key", "obs_delay", "action_delay"} & set(s.info)
    assert got["ends"] == BEFORE["ends"] and got["image_sums"] == BEFORE["image_sums"]
    same_program = (jax.__version__ == BEFORE_JAX
                    and "--xla_backend_optimization_level=0" in os.environ.get("XLA_FLAGS", ""))
    rtol = 2e-6 if same_program else 1e-5
    for k in ("pos", "returns", "state_sums"):
        np.testing.assert_allclose(got[k], BEFORE[k], rtol=rtol, atol=rtol / 10, err_msg=k)


def test_dynamics_draws_follow_their_ranges():
    """4096 draws: each factor uniform on 1 + [lo, hi] (mean, std (hi - lo) / sqrt 12,
    bounds), the wind's speed uniform, its heading uniform, horizontal; the OU gust keeps its
    stationary std and correlates exp(-K dt / tau) over a decision."""
    noise = rnd.DynamicsNoise(mass=(-0.3, 0.1), inertia=(-0.2, 0.2), thrust=(0.0, 0.2), torque=(-0.1, 0.1),
                              motor_tau=(-0.5, 0.5), drag=(-0.5, 1.0), wind=(1.0, 3.0), gust=0.4, gust_tau=0.5)
    n = 4096
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    d = jax.vmap(lambda k: rnd.draw(k, noise))(keys)
    for name in rnd.FACTORS:
        lo, hi = getattr(noise, name)
        x = np.asarray(getattr(d, name)).reshape(n, -1)
        sd = (hi - lo) / math.sqrt(12.0)
        assert abs(x.mean() - (1.0 + 0.5 * (lo + hi))) < 4 * sd / math.sqrt(x.size), name
        assert abs(x.std() / sd - 1.0) < 0.05, name
        assert x.min() >= 1.0 + lo and x.max() <= 1.0 + hi, name
    w = np.asarray(d.wind)
    speed = np.hypot(w[:, 0], w[:, 1])
    assert np.all(w[:, 2] == 0.0)
    assert abs(speed.mean() - 2.0) < 4 * (2 / math.sqrt(12)) / math.sqrt(n)
    assert abs(speed.std() / (2 / math.sqrt(12)) - 1.0) < 0.05
    # uniform heading: each horizontal component has mean 0, and E[cos^2] = 1/2
    assert np.all(np.abs(w[:, :2].mean(0)) < 4 * 2.1 / math.sqrt(2 * n))
    assert abs(np.mean(w[:, 0] ** 2) / np.mean(speed ** 2) - 0.5) < 0.03

    g0 = jax.vmap(lambda k: rnd.initial_gust(k, noise))(jax.random.split(jax.random.PRNGKey(4), n))
    force, g1 = jax.vmap(lambda dd, g, k: rnd.wind_forces(noise, dd, g, k, 0.01, 20))(
        d, g0, jax.random.split(jax.random.PRNGKey(5), n))
    g0, g1 = np.asarray(g0).ravel(), np.asarray(g1).ravel()
    assert abs(g0.std() / 0.4 - 1) < 0.03 and abs(g1.std() / 0.4 - 1) < 0.03
    assert abs(np.corrcoef(g0, g1)[0, 1] - math.exp(-0.2 / 0.5)) < 0.03
    # the force of the first substep: wind_drag (wind + the gust at its start)
    np.testing.assert_allclose(np.asarray(force)[:, 0], 0.3 * (w + g0.reshape(n, 3)), rtol=1e-5, atol=1e-6)


def test_bad_ranges_are_refused_by_name():
    with pytest.raises(ConfigError, match=r"mass = \[0.2, -0.2\]: expected lo <= hi"):
        rnd.DynamicsNoise(mass=(0.2, -0.2))
    with pytest.raises(ConfigError, match=r"thrust = \[-1.0, 0.0\]: expected lo > -1"):
        rnd.DynamicsNoise(thrust=(-1.0, 0.0))
    with pytest.raises(ConfigError, match=r"dropout = 1.5: expected a probability"):
        sens.SensorNoise(dropout=1.5)
    with pytest.raises(ConfigError, match=r"obs_latency = -1: expected an integer >= 0"):
        sens.SensorNoise(obs_latency=-1)


def test_the_physics_flies_the_drawn_drone():
    """Constant hover commands for one decision (0.2 s), by hand: a drone 1.25x as heavy
    sinks at a = g (1/1.25 - 1), 1.25x the thrust climbs at 0.25 g (each less the top drag's
    exp decay, v = a tau (1 - exp(-t / tau)), tau = m / k); a wind force of 0.6 N pushes
    the 1 kg drone at 0.6 m/s^2; twice the roll inertia halves the roll rate a roll torque
    builds. The identity draw hovers."""
    world = sc.load_world(sc.scene_path("env1"))
    fp = flight.flight_params(world, integrator="Euler")  # compiles in a fraction of RK4's time
    layout = world.nominal
    s0 = flight.init_drone_state(world, layout, jnp.array([0.0, 1.0, 1.5]), params=fp)
    h = float(Q.hover_command(fp.airframe, fp.rotor))
    one = jnp.float32(1.0)

    def draw(mass=1.0, inertia=(1.0, 1.0, 1.0), thrust=1.0):
        return rnd.DynamicsDraw(mass=one * mass, inertia=jnp.array(inertia, jnp.float32), thrust=one * thrust,
                                torque=one, motor_tau=one, drag=one, wind=jnp.zeros(3))

    cases = [draw(), draw(mass=1.25), draw(thrust=1.25), draw(), draw(), draw(inertia=(2.0, 1.0, 1.0))]
    winds = [jnp.zeros(3)] * 3 + [jnp.array([0.6, 0.0, 0.0])] + [jnp.zeros(3)] * 2
    roll = jnp.asarray(Q.ROTOR_SIGN_Y) * 0.02  # a pure roll torque about body x
    us = [jnp.full(4, h)] * 4 + [h + roll] * 2
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731

    @jax.jit
    def fly(d, wind, u):
        plant = jax.vmap(lambda dd, w: rnd.as_flown(fp, dd, w))(d, wind)
        return jax.vmap(lambda u, p: flight.fly_motors(world, layout, s0, u, fp, plant=p))(u, plant).data.qvel

    qvel = np.asarray(fly(stack(cases), jnp.stack(winds), jnp.stack(us)), np.float64)
    g, t, k_top, k_side = 9.81, 0.2, fp.airframe.linear_drag[2], fp.airframe.linear_drag[0]

    def v(a, m, k):
        tau = m / k
        return a * tau * (1.0 - math.exp(-t / tau))

    np.testing.assert_allclose(qvel[0], 0.0, atol=1e-5)  # the identity draw hovers
    np.testing.assert_allclose(qvel[1, 2], v(g * (1 / 1.25 - 1), 1.25, k_top), rtol=2e-3)
    np.testing.assert_allclose(qvel[2, 2], v(0.25 * g, 1.0, k_top), rtol=2e-3)
    np.testing.assert_allclose(qvel[3, 0], v(0.6, 1.0, k_side), rtol=2e-3)
    assert qvel[4, 3] > 0.5  # the roll torque turned the nominal drone
    np.testing.assert_allclose(qvel[5, 3] / qvel[4, 3], 0.5, rtol=1e-4)


def test_latency_delays_by_exactly_k_decisions_and_draws_last_an_episode():
    """AutoReset, episodes of 4 decisions, obs latency 2 and action latency 1, dynamics on:
    the observation at step t is the true S1 of step max(t - 2, the episode's first), the
    command flown is the action chosen one decision before (zero at an episode's first
    decision), and each episode keeps one draw, a fresh one per episode and per drone."""
    cfg = E.EnvConfig(max_steps=4, dynamics=rnd.DynamicsNoise(mass=(-0.2, 0.2), wind=(0.5, 1.0), gust=0.3),
                      sensors=sens.SensorNoise(obs_latency=2, action_latency=1))
    world = sc.load_world(sc.scene_path("env1"))
    env = E.CorridorEnv(world, cfg, flight.flight_params(world, integrator="Euler"))  # a cheaper compile
    w = E.AutoReset(env)
    n, steps = 3, 10
    acts = jax.random.uniform(jax.random.PRNGKey(1), (steps, n, 3), minval=-1.0, maxval=1.0) + jnp.array([0, 1, 0])

    @jax.jit
    def run(keys):
        def rec(s):
            return (s.obs["state"], jax.vmap(env.state_obs)(s.pipeline_state), s.info["command"], s.info["first"],
                    s.info["dynamics"].mass, s.info["gust"])

        def body(s, a):
            s = jax.vmap(w.step)(s, a)
            return s, rec(s)

        s0 = jax.vmap(w.reset)(keys)
        _, out = jax.lax.scan(body, s0, acts)
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), rec(s0), out)

    obs, true, command, first, mass, gust = (np.asarray(x) for x in run(jax.random.split(jax.random.PRNGKey(2), n)))
    acts = np.asarray(acts)
    assert first[0].tolist() == [1] * n and first[5].tolist() == [1] * n  # 4 decisions, then the reset
    for i in range(n):
        starts = np.flatnonzero(first[:, i])
        for t in range(steps + 1):
            e = starts[starts <= t].max()
            np.testing.assert_array_equal(obs[t, i], true[max(t - 2, e), i])
            if t > e:  # a decision flown: from state t - 1 with the action a[t - 1]
                want = acts[t - 2, i] if t - 1 > e else np.zeros(3)
                np.testing.assert_array_equal(command[t, i], want)
            assert mass[t, i] == mass[e, i] and 0.8 <= mass[t, i] <= 1.2
        assert mass[0, i] != mass[5, i]
        assert np.all(gust[1:6, i] != gust[:5, i])  # the gust moves every decision
    assert len(set(mass[0].tolist())) == n


class _Mean:
    """A frozen 'encoder': (mean, max) of the image."""

    latent = 2

    @staticmethod
    def encode(image):
        return jnp.stack([jnp.mean(image.astype(jnp.float32)), jnp.max(image).astype(jnp.float32)])


def test_sensor_noise_is_seeded_per_drone():
    """Keys (k0, k1, k0): the same noise for the same key, another for another key, on the
    state estimate and on the depth."""
    noise = sens.SensorNoise(depth_noise=0.5, dropout=0.2, pos_noise=0.1, vel_noise=0.1, att_noise=0.05)
    k0, k1 = jax.random.split(jax.random.PRNGKey(11))
    keys = jnp.stack([k0, k1, k0])
    p, v, q = jnp.array([0.5, 3.0, 1.0]), jnp.array([0.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0, 0.0])
    ps, vs, qs = (np.asarray(x) for x in jax.vmap(lambda k: sens.noisy_state(k, p, v, q, noise))(keys))
    depth = jnp.linspace(1.0, 19.0, 64).reshape(8, 8)
    ds = np.asarray(jax.vmap(lambda k: sens.noisy_depth(k, depth, noise, 20.0))(keys))
    for x, x0 in ((ps, p), (vs, v), (qs, q), (ds, depth)):
        assert np.array_equal(x[0], x[2])  # the same key, the same noise
        assert np.any(x[0] != x[1])  # another key, other noise
        assert np.any(x[0] != np.asarray(x0))
    np.testing.assert_allclose(np.linalg.norm(qs, axis=-1), 1.0, rtol=1e-6)
    assert 0 < np.mean(ds == 20.0) < 0.5  # holes read max_range, about a fifth of them


def test_env_noise_reaches_the_image_and_the_latent_per_drone():
    """With every pixel missing the frozen encoder's latent is that of a black image (noise
    on the depth, before the grayscale and the encoder), and the observed position is the
    true one plus noise that is the drone key's own."""
    noise = sens.SensorNoise(dropout=1.0, pos_noise=0.1)
    k0, k1 = jax.random.split(jax.random.PRNGKey(11))
    env = E.CorridorEnv("env1", E.EnvConfig(obs="multimodal", camera=SMALL, sensors=noise), encoder=_Mean)
    s = jax.jit(jax.vmap(env.reset))(jnp.stack([k0, k1, k0]))
    obs = np.asarray(s.obs["state"])
    np.testing.assert_array_equal(obs[:, 10:], 0.0)
    d = s.pipeline_state
    ideal = cam.render_gray(env.world, jax.tree.map(lambda a: a[0], s.info["layout"]), flight.position(d)[0],
                            flight.quaternion(d)[0], SMALL)
    assert np.asarray(_Mean.encode(ideal))[1] > 0  # without the holes the frame is not black
    offset, scale = env.state_scaling()
    seen = obs[:, :3] * scale[:3] + offset[:3]
    err = seen - np.asarray(flight.position(s.pipeline_state))
    assert np.all(np.abs(err) > 0) and np.all(np.abs(err) < 0.5)
    assert np.all(err[0] != err[1]) and np.allclose(err[0], err[2], atol=1e-6)
    np.testing.assert_array_equal(obs[:, 3:10], np.asarray(jax.vmap(env.state_obs)(s.pipeline_state))[:, 3:])


def test_depth_draws_are_sound_statistics():
    """4 frames of 256 x 256 at 5 m (sigma = depth_noise = 1 m there), each its drone's key:
    the noise's mean, std and kurtosis those of N(0, 1) as the 16-bit inverse CDF gives them
    (std 0.99999), within 4 standard errors; holes at round(p 2^16) / 2^16 within binomial
    4-sigma bounds; no correlation within 4 / sqrt(n) between two drones' noise, a pixel's
    and its right or lower neighbour's, nor a pixel's noise bits and its hole bits."""
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    depth = jnp.full((256, 256), 5.0, jnp.float32)

    @jax.jit
    def frames(keys):
        draw = lambda noise: jax.vmap(lambda k: sens.noisy_depth(k, depth, noise, 20.0))(keys)  # noqa: E731
        return (draw(sens.SensorNoise(depth_noise=1.0)), draw(sens.SensorNoise(dropout=0.01)),
                draw(sens.SensorNoise(dropout=0.2)), jax.vmap(lambda k: sens.pixel_bits(k, depth.shape))(keys))

    noisy, holes1, holes20, bits = (np.asarray(x) for x in frames(keys))
    n = noisy.astype(np.float64) - 5.0
    size = n.size
    assert abs(n.mean()) < 4 / math.sqrt(size)
    assert abs(n.std() - 0.99999) < 4 / math.sqrt(2 * size)
    assert abs(np.mean(n ** 4) / n.var() ** 2 - 3.0) < 4 * math.sqrt(24 / size)
    for holes, p in ((holes1, 0.01), (holes20, 0.2)):
        q = round(p * 65536) / 65536
        assert np.all((holes == 20.0) | (holes == 5.0))
        assert abs(np.mean(holes == 20.0) - q) < 4 * math.sqrt(q * (1 - q) / size), p
    bound = lambda a: 4 / math.sqrt(a.size)  # noqa: E731
    corr = lambda a, b: np.corrcoef(a.ravel(), b.ravel())[0, 1]  # noqa: E731
    assert abs(corr(n[0], n[1])) < bound(n[0])
    assert abs(corr(n[:, :, 1:], n[:, :, :-1])) < bound(n[:, :, 1:])
    assert abs(corr(n[:, 1:], n[:, :-1])) < bound(n[:, 1:])
    assert abs(corr(bits & 0xFFFF, bits >> 16)) < bound(bits)


def test_depth_noise_grows_as_range_squared_on_a_flat_wall():
    """The back wall of env1 seen head-on from 2.5 m and 10 m (a 10-degree camera, clear of
    the cylinder): (noisy - ideal) / d^2 has std sigma_5m / 25 at both ranges, so the std
    itself is 16x at 4x the range."""
    world = sc.load_world(sc.scene_path("env1"))
    spec = cam.Camera(height=8, width=8, fov_deg=10.0)
    back = jnp.array([0.0, 0.0, 0.0, 1.0])  # yaw 180 degrees: looking along -y
    noise = sens.SensorNoise(depth_noise=0.05)
    keys = jax.random.split(jax.random.PRNGKey(0), 256)

    @jax.jit
    def frames(pos):
        depth = cam.render_depth(world, world.nominal, pos, back, spec)
        return depth, jax.vmap(lambda k: sens.noisy_depth(k, depth, noise, spec.max_range))(keys)

    stds = []
    for y, dist in ((0.5, 2.5), (8.0, 10.0)):
        depth, noisy = (np.asarray(x, np.float64) for x in frames(jnp.array([1.0, y, 1.5])))
        assert np.all(np.abs(depth - dist) < 0.02 * dist)  # the wall fills the frame
        r = (noisy - depth) / depth ** 2
        assert abs(r.std() / (0.05 / 25.0) - 1.0) < 0.03
        stds.append((noisy - depth).std())
    assert abs(stds[1] / stds[0] / 16.0 - 1.0) < 0.05


def test_depth_quantum_edges_and_holes_by_hand():
    d = jnp.array([[1.234, 1.0, 3.0, 3.0], [1.0, 1.0, 3.0, 20.0]])
    np.testing.assert_array_equal(np.asarray(sens.edges(d, 0.5)),
                                  [[False, True, True, True], [False, True, True, True]])
    q = sens.noisy_depth(jax.random.PRNGKey(0), d, sens.SensorNoise(depth_quantum=0.25), 20.0)
    np.testing.assert_allclose(np.asarray(q), [[1.25, 1.0, 3.0, 3.0], [1.0, 1.0, 3.0, 20.0]])
    # every edge pixel missing, no other: dropout 0, edge_dropout 1
    e = sens.noisy_depth(jax.random.PRNGKey(0), d, sens.SensorNoise(edge_dropout=1.0), 20.0)
    np.testing.assert_array_equal(np.asarray(e), np.where(np.asarray(sens.edges(d, 0.5)), 20.0, np.asarray(d)))
    line = sens.delay_line(jnp.float32(0.0), 2)
    out = []
    for x in (1.0, 2.0, 3.0, 4.0):
        y, line = sens.delay(line, jnp.float32(x))
        out.append(float(y))
    assert out == [0.0, 0.0, 1.0, 2.0]


def test_the_normal_by_table_is_the_inverse_cdf():
    # every one of the 2^16 levels: the float32 erf_inv path within its rounding of the
    # float64 quantile, the table that quantile rounded once; the extremes are the
    # inverse CDF at 2^-17 and 1 - 2^-17, +-4.3249 (|n| <= 4.325 in the module docstring)
    k = jnp.arange(65536, dtype=jnp.uint32)
    by_erf = np.asarray(jax.jit(sens.normal16_erf)(k | jnp.uint32(0xABCD0000)), np.float64)
    by_table = np.asarray(jax.jit(sens.normal16)(k | jnp.uint32(0xABCD0000)), np.float64)
    np.testing.assert_allclose(by_table, by_erf, rtol=2e-5, atol=2e-6)
    assert by_table[0] == -by_table[-1] and abs(by_table[-1] - 4.324919) < 1e-5
    assert np.all(np.diff(by_table) > 0) and abs(by_table.mean()) < 1e-6 and abs(by_table.std() - 1.0) < 2e-5


def test_the_observer_trims_mass_and_wind_the_pid_does_not_know():
    """Holding a zero command for 6 s (Euler): a drone 1.2x as heavy as its PID believes
    sinks at 0.2 g / vel_p = 0.785 m/s (its steady error is outside the integrator's band,
    which trims nothing), 0.8x climbs at as much, and 3 m/s of wind (0.9 N at 0.3 N s/m)
    drifts it at 0.9 / vel_p = 0.36 m/s. With the disturbance observer (0.3 s) each is
    under 2 cm/s after 3 s, and 1 m/s steps on the nominal drone, horizontal and vertical,
    reach 90% within a substep of the time they take without it (0.71 s and 0.91 s under
    RK4), overshooting by under 2.5%."""
    world = sc.load_world(sc.scene_path("env1"))
    base = flight.flight_params(world, integrator="Euler")
    layout = world.nominal
    one = jnp.float32(1.0)
    masses = jnp.array([1.2, 0.8, 1.0, 1.0, 1.0], jnp.float32)
    winds = jnp.zeros((5, 3), jnp.float32).at[2, 0].set(0.9)
    cmds = jnp.zeros((5, 3), jnp.float32).at[3, 1].set(1.0).at[4, 2].set(1.0)

    def rollout(tau):
        fp = flight.with_observer(base, tau)

        @jax.jit
        def run(mass, wind, cmd):
            d = rnd.DynamicsDraw(mass=mass, inertia=jnp.ones(3), thrust=one, torque=one, motor_tau=one, drag=one,
                                 wind=jnp.zeros(3))
            plant = rnd.as_flown(fp, d, jnp.broadcast_to(wind, (fp.substeps, 3)))
            s0 = flight.init_drone_state(world, layout, jnp.array([0.0, 1.0, 1.5]), params=fp)

            def decision(s, _):
                s, tr = flight.fly_substeps(world, layout, s, cmd, fp, plant)
                return s, tr.vel
            return jax.lax.scan(decision, s0, None, length=30)[1].reshape(-1, 3)  # 6 s at 0.01 s
        return np.asarray(jax.vmap(run)(masses, winds, cmds))

    off, on = rollout(0.0), rollout(0.3)
    late = slice(300, None)  # from 3 s on
    np.testing.assert_allclose(off[0, late, 2], -0.2 * 9.81 / 2.5, rtol=0.01)
    np.testing.assert_allclose(off[1, late, 2], 0.2 * 9.81 / 2.5, rtol=0.01)
    np.testing.assert_allclose(off[2, late, 0], 0.9 / 2.5, rtol=0.01)
    assert np.abs(on[0, late, 2]).max() < 0.02 and np.abs(on[1, late, 2]).max() < 0.02
    assert np.abs(on[2, late, 0]).max() < 0.02
    for row, axis, t90_s in ((3, 1, 0.71), (4, 2, 0.91)):
        reached = [v[row, :, axis] >= 0.9 for v in (off, on)]
        assert all(r.any() for r in reached), (row, "never reached 90%")
        t90 = [int(np.argmax(r)) + 1 for r in reached]  # substeps of 0.01 s
        assert abs(t90[1] - t90[0]) <= 1 and abs(t90[0] - 100 * t90_s) <= 3, (row, t90)
        assert on[row, :, axis].max() < 1.025, (row, on[row, :, axis].max())
