"""Airframe, rotor model (paper eqs. 1-2), motor lag, wrench and mixer, MuJoCo conventions."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxuav.sim import geometry as G
from jaxuav.sim import quadrotor as Q


def test_rotor_constants_match_eqs_1_2():
    r = Q.Rotor()
    n = 6396.667 / 60.0
    assert r.max_speed() == pytest.approx(n)
    f = 0.109919 * 1.225 * n * n * 0.2286 ** 4
    t = 0.040164 * 1.225 * n * n * 0.2286 ** 5 / (2 * math.pi)
    assert r.max_thrust() == pytest.approx(f, rel=1e-12)
    assert r.max_thrust() == pytest.approx(4.179, abs=2e-3)
    assert r.max_torque() == pytest.approx(t, rel=1e-12)
    assert r.max_torque() == pytest.approx(0.0556, abs=2e-4)
    af = Q.Airframe()
    assert Q.hover_command(af, r) == pytest.approx(1.0 * 9.81 / (4 * f), rel=1e-12)
    assert 0.5 < Q.hover_command(af, r) < 0.65


def test_inertia_box_plus_motors():
    af = Q.Airframe()
    ixx, iyy, izz = af.inertia()
    r2 = (0.2275 / math.sqrt(2)) ** 2
    assert ixx == pytest.approx(0.78 / 12 * (0.18 ** 2 + 0.04 ** 2) + 0.22 * r2)
    assert iyy == pytest.approx(0.78 / 12 * (0.11 ** 2 + 0.04 ** 2) + 0.22 * r2)
    assert izz == pytest.approx(0.78 / 12 * (0.11 ** 2 + 0.18 ** 2) + 0.22 * 2 * r2)
    # it is a pure function of dynamic leaves: works on traced values
    out = jax.jit(lambda a: jnp.stack(a.inertia()))(af)
    np.testing.assert_allclose(np.asarray(out), [ixx, iyy, izz], rtol=1e-6)


def test_rotor_geometry_x_and_spins():
    af = Q.Airframe()
    pos = np.asarray(Q.rotor_positions(af))
    np.testing.assert_allclose(np.linalg.norm(pos, axis=-1), 0.2275, rtol=1e-6)
    # 0 front-right, 1 rear-left, 2 front-left, 3 rear-right; diagonal pairs spin alike
    assert (pos[0] > 0).all() and (pos[1] < 0).all()
    assert pos[2][0] < 0 < pos[2][1] and pos[3][1] < 0 < pos[3][0]
    assert Q.ROTOR_SPIN[0] == Q.ROTOR_SPIN[1] == -Q.ROTOR_SPIN[2] == -Q.ROTOR_SPIN[3]


def test_wrench_signs_and_values():
    af, r = Q.Airframe(), Q.Rotor()
    fmax, tmax = r.max_thrust(), r.max_torque()
    a = 0.2275 / math.sqrt(2)
    f, t = Q.wrench(jnp.full(4, 0.5), af, r)
    np.testing.assert_allclose(np.asarray(f), [0, 0, 2 * fmax], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(t), 0, atol=1e-7)
    # front rotors (0, 2) up: +x torque (nose up); right rotors (0, 3) up: -y torque (right up)
    _, t = Q.wrench(jnp.array([1.0, 0.0, 1.0, 0.0]), af, r)
    np.testing.assert_allclose(np.asarray(t), [2 * a * fmax, 0, 0], atol=1e-6)
    _, t = Q.wrench(jnp.array([1.0, 0.0, 0.0, 1.0]), af, r)
    np.testing.assert_allclose(np.asarray(t), [0, -2 * a * fmax, 0], atol=1e-6)
    # CCW rotors (0, 1) faster: reaction torque on the body is clockwise (-z)
    _, t = Q.wrench(jnp.array([1.0, 1.0, 0.0, 0.0]), af, r)
    np.testing.assert_allclose(np.asarray(t), [0, 0, -2 * tmax], atol=1e-6)


def test_mixer_inverts_wrench():
    af, r = Q.Airframe(), Q.Rotor()
    u = jax.random.uniform(jax.random.PRNGKey(0), (64, 4))
    f, t = Q.wrench(u, af, r)
    np.testing.assert_allclose(np.asarray(Q.mix(f[:, 2], t, af, r)), np.asarray(u), atol=2e-6)


def test_motor_lag_exact():
    tau, dt = 0.005, 0.01
    m0, c = jnp.float32(0.2), jnp.float32(0.9)
    end, mean = Q.motor_step(m0, c, dt, tau)
    assert float(end) == pytest.approx(0.9 + (0.2 - 0.9) * math.exp(-2.0), rel=1e-6)
    # mean of the exponential over the step, by quadrature
    s = np.linspace(0, dt, 100001)
    ref = np.trapezoid(0.9 + (0.2 - 0.9) * np.exp(-s / tau), s) / dt
    assert float(mean) == pytest.approx(ref, rel=1e-6)
    # a steady motor stays put; many steps converge to the command
    assert float(Q.motor_step(c, c, dt, tau)[1]) == pytest.approx(0.9)


def test_drag_opposes_motion():
    af = Q.Airframe()
    f, t = Q.drag(jnp.array([1.0, 2.0, -1.0]), jnp.array([0.5, 0.0, 0.0]), af)
    np.testing.assert_allclose(np.asarray(f), [-af.linear_drag[0], -2 * af.linear_drag[1], af.linear_drag[2]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(t), 0.0)
    # the documented secant of AirSim's quadratic face drag at 1 m/s
    assert af.linear_drag[2] == pytest.approx(0.5 * 1.225 * 1.3 / 4 * 4 * math.pi * 0.2286 ** 2)


def test_quat_integrate_matches_exponential():
    q = G.axis_angle_quat(jnp.array([0.0, 1.0, 0.0]), 0.3)
    w = jnp.array([0.0, 0.0, 2.0])  # body z
    q1 = Q.quat_integrate(q, w, 0.1)
    ref = G.quat_mul(q, G.axis_angle_quat(jnp.array([0.0, 0.0, 1.0]), 0.2))
    np.testing.assert_allclose(np.asarray(q1), np.asarray(ref), atol=1e-6)
    np.testing.assert_allclose(np.asarray(Q.quat_integrate(q, jnp.zeros(3), 0.1)), np.asarray(q), atol=1e-7)


FREE_XML = """<mujoco><option gravity="0 0 0" timestep="0.001"/><worldbody><body><freejoint/>
<inertial pos="0 0 0" mass="1" diaginertia="0.01 0.02 0.03"/></body></worldbody></mujoco>"""


def test_mujoco_free_joint_conventions():
    """qvel[3:6] is the body-frame angular velocity; xfrc_applied is world frame at the CoM."""
    m = mujoco.MjModel.from_xml_string(FREE_XML)
    d = mujoco.MjData(m)
    q0 = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0])  # body z -> world -y
    d.qpos[3:7] = q0
    d.qvel[3:6] = [0, 0, 1.0]
    mujoco.mj_step(m, d)
    dq = G.quat_mul(jnp.asarray(G.quat_conj(jnp.asarray(q0))), jnp.asarray(d.qpos[3:7]))
    w_world = np.asarray(G.quat_rotate(jnp.asarray(q0), 2 * np.asarray(dq)[1:] / m.opt.timestep))
    np.testing.assert_allclose(w_world, [0, -1, 0], atol=1e-3)


def test_apply_wrench_world_frame():
    """A body-frame thrust through `apply_wrench` accelerates along the tilted body z in C MuJoCo."""
    from mujoco import mjx

    m = mujoco.MjModel.from_xml_string(FREE_XML)
    quat = G.axis_angle_quat(jnp.array([1.0, 0.0, 0.0]), -0.4)  # tilt body z towards +y
    mx = mjx.put_model(m)
    dx = mjx.make_data(mx)
    dx = Q.apply_wrench(dx, 1, jnp.array([0.0, 0.0, 2.0]), jnp.array([0.0, 0.0, 0.003]), quat)
    d = mujoco.MjData(m)
    d.qpos[3:7] = np.asarray(quat)
    d.xfrc_applied[:] = np.asarray(dx.xfrc_applied)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qacc[:3], [0, 2 * math.sin(0.4), 2 * math.cos(0.4)], atol=1e-5)
    np.testing.assert_allclose(d.qacc[3:], [0, 0, 0.1], atol=1e-5)  # body z torque / Izz
