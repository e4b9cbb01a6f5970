"""PID cascade unit tests: clipping, attitude construction, hover, mixer priorities, anti-windup.

Closed-loop numbers (hover, step responses, tilt limit over 1,000 random sequences) are in
tests/test_flight.py, which flies the cascade through MJX.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav.sim import control as C
from jaxuav.sim import geometry as G
from jaxuav.sim import quadrotor as Q

AF, RO, GA, LI = Q.Airframe(), Q.Rotor(), C.Gains(), C.Limits()
ID = jnp.array([1.0, 0.0, 0.0, 0.0])
Z3 = jnp.zeros(3)


def _pid(command, vel, quat, rates, state, gains, limits):
    return C.pid(gains, limits, AF, RO, state, command, vel, quat, rates, 0.01)


_pid_jit = jax.jit(_pid)


def run_pid(command, vel=Z3, quat=ID, rates=Z3, state=None, gains=GA, limits=LI, jit=True):
    state = C.PIDState.zeros() if state is None else state
    f = _pid_jit if jit else _pid
    return f(jnp.asarray(command, jnp.float32), jnp.asarray(vel, jnp.float32), quat, rates, state, gains, limits)


def test_command_clipped_per_axis():
    np.testing.assert_allclose(np.asarray(C.clip_command(jnp.array([2.0, 2.0, 2.0]), 2.0)), [2, 2, 2])
    np.testing.assert_allclose(np.asarray(C.clip_command(jnp.array([3.0, -5.0, 0.5]), 2.0)), [2, -2, 0.5])
    _, _, info = run_pid([3.0, 3.0, -3.0])
    np.testing.assert_allclose(np.asarray(info.command), [2, 2, -2])


def test_attitude_from_z_keeps_the_nose_facing_plus_y():
    @jax.jit
    def f(key):
        b3 = jax.random.normal(key, (256, 3)) * jnp.array([0.6, 0.6, 0.2]) + jnp.array([0, 0, 1.0])
        b3 = b3 / jnp.linalg.norm(b3, axis=-1, keepdims=True)
        q = C.attitude_from_z(b3)
        axes = [G.quat_rotate(q, jnp.broadcast_to(e, b3.shape)) for e in jnp.eye(3)]
        return b3, q, G.body_euler(q), axes

    b3, q, eul, (_, nose, z) = f(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(jnp.linalg.norm(q, axis=-1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(z), np.asarray(b3), atol=1e-5)
    # the nose (body +y) stays in the vertical plane through world +y, pointing forward
    np.testing.assert_allclose(np.asarray(nose[:, 0]), 0.0, atol=1e-5)
    assert float(jnp.min(nose[:, 1])) > 0
    np.testing.assert_allclose(np.asarray(eul[:, 2]), 0.0, atol=1e-5)
    # a 35 deg tilt toward 45 deg azimuth: the old R_y R_x order turned the nose 11.1 deg
    t = np.radians(35.0)
    q45 = C.attitude_from_z(jnp.array([np.sin(t) / np.sqrt(2), np.sin(t) / np.sqrt(2), np.cos(t)], jnp.float32))
    assert abs(float(G.body_euler(q45)[2])) < 1e-6


@pytest.mark.parametrize("axis, expect", [(1, (10.0, 0.0, 0.0)), (0, (0.0, 10.0, 0.0)), (2, (0.0, 0.0, -10.0))])
def test_body_euler_has_airsims_signs(axis, expect):
    """+10 deg about body y (right wing down) is roll +10, about x (nose up) pitch +10, and
    about +z (counter-clockwise from above: a left turn) yaw -10, as AirSim's NED yaw."""
    h = math.radians(10.0) / 2
    q = np.zeros(4, np.float32)
    q[0], q[1 + axis] = math.cos(h), math.sin(h)
    np.testing.assert_allclose(np.degrees(np.asarray(G.body_euler(jnp.asarray(q)))), expect, atol=1e-4)


def test_hover_command_at_rest():
    u, st, info = run_pid([0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(u), Q.hover_command(AF, RO), rtol=1e-6)
    assert float(info.thrust) == pytest.approx(9.81, rel=1e-6)
    np.testing.assert_allclose(np.asarray(st.vel_int), 0.0)


def test_responses_have_the_right_sign():
    # +y command: tilt the nose down (negative rotation about x) -> rear rotors up
    u, _, info = run_pid([0.0, 1.0, 0.0])
    assert float(u[1] + u[3]) > float(u[0] + u[2])
    assert 0 < float(info.tilt_des) < LI.tilt_max
    # +x command: roll right (rotation about +y) -> left rotors (1, 2) up
    u, _, _ = run_pid([1.0, 0.0, 0.0])
    assert float(u[1] + u[2]) > float(u[0] + u[3])
    # climb: all four up, equally
    u, _, _ = run_pid([0.0, 0.0, 1.0])
    assert float(u[0]) > Q.hover_command(AF, RO) and float(jnp.ptp(u)) < 1e-6


def test_tilt_limit_on_desired_attitude():
    for lim in (math.radians(35.0), math.radians(20.0)):
        _, _, info = run_pid([2.0, -2.0, 0.0], vel=jnp.array([-2.0, 2.0, 0.0]), limits=LI.replace(tilt_max=lim))
        assert float(info.tilt_des) == pytest.approx(lim, abs=1e-5)


def test_mixer_priorities():
    t_hover = 9.81
    mixp = jax.jit(lambda t, tq: C.mix_prioritized(t, tq, AF, RO))
    mix = jax.jit(lambda t, tq: Q.mix(t, tq, AF, RO))
    wrench = jax.jit(lambda u: Q.wrench(u, AF, RO))
    # unsaturated: the prioritized mixer is the plain inverse
    tq = jnp.array([0.02, -0.03, 0.004])
    np.testing.assert_allclose(np.asarray(mixp(jnp.float32(t_hover), tq)),
                               np.asarray(mix(jnp.float32(t_hover), tq)), atol=1e-6)
    # a huge yaw demand with a roll demand: roll kept, yaw trimmed to what fits, u in [0, 1]
    tq = jnp.array([0.3, 0.0, 1.0])
    u = mixp(jnp.float32(t_hover), tq)
    assert float(u.min()) >= 0 and float(u.max()) <= 1
    f, t = wrench(u)
    assert float(t[0]) == pytest.approx(0.3, rel=1e-4)
    assert 0 < float(t[2]) < 1.0
    # roll/pitch beyond authority: scaled, never more than the rotors can give
    u = mixp(jnp.float32(t_hover), jnp.array([5.0, 5.0, 0.0]))
    assert float(u.min()) >= 0 and float(u.max()) <= 1
    _, t = wrench(u)
    assert float(t[0]) == pytest.approx(float(t[1]), rel=1e-4) and float(t[0]) > 0


def test_integrator_anti_windup():
    @jax.jit
    def steps(st, v, n):
        return jax.lax.fori_loop(0, n, lambda i, st: run_pid([0.0, 0.0, 0.0], vel=v, state=st, jit=False)[1], st)

    # a large error (outside the band): the integrator does not move
    st = steps(C.PIDState.zeros(), jnp.array([1.0, 1.0, 1.0]), 50)
    np.testing.assert_allclose(np.asarray(st.vel_int), 0.0)
    # a small steady error inside the band integrates (vel_i e dt a step), then clamps
    st = steps(C.PIDState.zeros(), jnp.array([0.05, -0.05, 0.05]), 100)
    np.testing.assert_allclose(np.asarray(st.vel_int), np.array([-1, 1, -1]) * 0.05 * 0.01 * 100 * np.asarray(GA.vel_i), rtol=1e-4)
    st = steps(st, jnp.array([0.05, -0.05, 0.05]), 10000)
    np.testing.assert_allclose(np.asarray(st.vel_int), [-GA.vel_i_limit, GA.vel_i_limit, -GA.vel_i_limit], rtol=1e-6)
    # the tilt limit freezes the horizontal integrator
    st0 = C.PIDState.zeros().replace(vel_int=jnp.array([0.0, 0.0, 0.0]))
    g = GA.replace(vel_i_band=10.0)
    _, st1, _ = run_pid([2.0, 0.0, 0.0], vel=jnp.array([-2.0, 0.0, 0.0]), state=st0, gains=g)
    assert float(st1.vel_int[0]) == 0.0


def test_gains_are_dynamic_leaves():
    traces = []

    @jax.jit
    def f(gains, limits):
        traces.append(1)
        return run_pid([0.0, 1.0, 0.0], gains=gains, limits=limits, jit=False)[0]

    u1 = f(GA, LI)
    u2 = f(GA.replace(vel_p=(1.0, 1.0, 1.0), att_p=(4.0, 4.0, 2.0)), LI.replace(tilt_max=0.3, v_max=1.5))
    assert len(traces) == 1
    assert not np.allclose(np.asarray(u1), np.asarray(u2))
    assert len(jax.tree.leaves(GA)) >= 10 and len(jax.tree.leaves(LI)) >= 5


def test_observer_update_by_hand():
    """One step of the disturbance observer from hover: the drone fell 0.01 m/s in the 0.01 s
    step where the model predicted no acceleration, so the miss is -1 m/s^2 on z; the
    estimate moves 0.01 / (0.3 + 0.01) of the way there, and the collective (level, so
    thrust = f_z) gains m times it. The prediction for the next step is the commanded
    force's: (thrust z - the nominal drag at v) / m - g z."""
    vel = jnp.array([0.0, 0.0, -0.01])
    cmd = jnp.zeros(3)
    plain = run_pid(cmd, vel=vel)
    obs = C.PIDState.zeros(observer=True)
    u, st, info = run_pid(cmd, vel=vel, state=obs)
    d = -1.0 * 0.01 / (GA.dist_tau + 0.01)
    np.testing.assert_allclose(np.asarray(st.observer.dist), [0.0, 0.0, d], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(float(info.thrust) - float(plain[2].thrust), -AF.mass * d, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(st.observer.vel_prev), np.asarray(vel))
    drag_z = AF.linear_drag[2] * -0.01  # the model's drag force is -drag * v_body
    want = (float(info.thrust) - drag_z) / AF.mass - AF.gravity
    np.testing.assert_allclose(np.asarray(st.observer.accel_model), [0.0, 0.0, want], rtol=1e-5, atol=1e-6)
    assert plain[1].observer is None  # no observer unless the state has one


def test_observer_that_misses_nothing_is_the_cascade():
    """Where the last step went as the model predicted (the velocity changed by exactly the
    predicted acceleration) and the estimate is zero, the cascade with an observer commands
    what it does without one; a wild miss is clamped to dist_limit."""
    vel, quat = jnp.array([0.3, -0.2, 0.1]), jnp.array([0.99, 0.1, -0.05, 0.02])
    quat = quat / jnp.linalg.norm(quat)
    cmd = jnp.array([1.0, 0.5, -0.5])
    predicted = jnp.array([0.5, -0.3, 0.2])
    obs = C.PIDState.zeros(observer=True, vel=vel - predicted * 0.01)
    obs = obs.replace(observer=obs.observer.replace(accel_model=predicted))
    u0 = run_pid(cmd, vel=vel, quat=quat)[0]
    u1, st, _ = run_pid(cmd, vel=vel, quat=quat, state=obs)
    np.testing.assert_allclose(np.asarray(st.observer.dist), 0.0, atol=1e-5)  # float32 rounding of the miss
    np.testing.assert_allclose(np.asarray(u1), np.asarray(u0), atol=1e-6)
    fall = obs.replace(observer=obs.observer.replace(vel_prev=vel + 100.0))  # a miss of about -1e4 m/s^2
    _, st, _ = run_pid(cmd, vel=vel, quat=quat, state=fall, gains=GA.replace(dist_tau=0.0))
    np.testing.assert_allclose(np.asarray(st.observer.dist), -GA.dist_limit)
