"""The PID cascade: velocity command -> motor commands, run at every physics step under jit.

    velocity error --P+I--> desired acceleration (+ gravity, + drag feed-forward)
      -> desired force f_des, tilt-limited -> collective thrust and desired attitude
         (body z along f_des, yaw held so the nose faces +y)
      -> attitude error (quaternion) --P--> body-rate setpoints (rate-limited)
      -> rate error --P+I--> angular acceleration --J, + w x Jw--> body torques
      -> X-mixer (`quadrotor.mix`) -> desaturation -> u clipped to [0, 1]^4

The policy's command is the paper's action (eq. 24), a world-frame velocity. It is clipped
**per axis** to [-v_max, v_max] (the action box [-v_max, v_max]^3 of DESIGN.md), not in norm:
the diagonal (2, 2, 2) stays (2, 2, 2) (3.46 m/s in norm), and (3, -5, 0.5) becomes
(2, -2, 0.5).

Attitude. The desired body z axis b3 is f_des / |f_des|; the desired attitude is
R_x(theta) R_y(phi), whose nose (body +y) has no world-x component: it stays in the vertical
plane through world +y, so the forward camera keeps facing down the corridor at any tilt
(`geometry.body_euler` yaw exactly 0). The collective thrust is f_des,z / b3,z on the
*current* body z (b3,z at least cos 60 deg), so the vertical force is the desired one while
the attitude lags a changing command (ArduPilot's "angle boost"). The projection f_des . b3
instead loses lift in every lag, and with the z integrator outside its band the drone sank:
under fresh horizontal commands every 0.2 s at vz = 0 (tests/test_flight.py, 200 drones,
10 s) it ended 0.52 m low on average (0.93 m at worst); tilt-compensated, 0.012 m (0.052 m).

Tilt limit: the horizontal part of f_des is limited in norm to f_z tan(tilt_max) (35 deg by
default), after f_z is clipped to the collective's range, so the desired tilt never exceeds
the limit; the attitude loop is damped enough that the actual tilt does not overshoot it
(tests/test_flight.py checks both over 1,000 random command sequences: 34.8 deg at most).

Anti-windup: integrators are stored in output units (m/s^2 and rad/s^2) and clamped to
`*_i_limit`; the velocity integrator also freezes on an axis while its output saturates
(horizontal axes while the tilt limit is active, z while f_z or the collective is clipped)
and while the axis' error is outside `vel_i_band` (integrator separation: it trims steady
errors without winding up during a step, which would cost overshoot and a slow tail).

Mixer saturation (`mix_prioritized`): roll/pitch torque first, then the collective (all
four rotors shift together to make room), then yaw with whatever headroom is left.

Yaw has the lowest priority and little authority (tau_max / F_max = 1.3 cm of lever arm):
it is exactly 0 in single-axis steps, but under a fresh full-range random command every
0.2 s (SAC's warm-up) it wanders by up to ~20 deg before the yaw loop brings it back.

Default gains, measured through MJX (RK4, sim_dt 0.01, tests/test_flight.py), 1 m/s steps
from hover: horizontal (vx or vy) 90 % at 0.71 s, overshoot 1.8 %, within 5 % from 0.79 s;
vertical (vz = +-1) 90 % at 0.91 s, overshoot 1.0 %, within 5 % from 1.16 s. The rate
integrator defaults to off (rate_i = 0; the model has no unmodelled torques to trim, and
integrating transient rate errors only adds attitude overshoot); it is clamped like the
velocity integrator when enabled.

Disturbance observer (off by default): the cascade's feed-forward assumes the nominal mass
and still air, and the velocity integrator's band leaves any steady error above 0.1 m/s
untrimmed, so a drone 20% heavier than its PID believes sinks at 0.2 g / vel_p = 0.78 m/s
while commanded to hold altitude, and a constant wind pushes it off its command the same
way. With an `Observer` in the PID state, each step compares the acceleration measured
(the change of velocity over the step) with what the model predicted for the force
commanded on the step before (collective along the body z, minus the nominal drag, over
the nominal mass, plus gravity), low-passes the difference with time constant `dist_tau`
into an acceleration disturbance d (clamped to `dist_limit`), and takes m d off the desired
force: a first-order disturbance observer (the role of PX4's hover-thrust estimator, here
for all three axes). The prediction uses the collective the motors are sent (after the
mixer's priorities and the clip to [0, 1]), so a saturated collective or mixer does not
wind the estimate up; on the nominal drone in still air only the 5 ms motor lag and the
orientation's change within a step differ from the model.

All gains and limits are dynamic pytree leaves; `pid` is elementwise (no matmul).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from flax import struct

from jaxuav.sim import geometry as G
from jaxuav.sim import quadrotor as Q


@struct.dataclass
class Gains:
    """PID gains. Per-axis tuples are (x, y, z) in the world (velocity) or body (attitude, rate).

    vel_p, vel_i    desired acceleration per velocity error (1/s) and its integral (1/s^2)
    vel_i_limit     bound on the velocity integrator's output (m/s^2)
    vel_i_band      the velocity integrator runs on an axis only while |error| < band (m/s)
    att_p           body-rate setpoint per attitude error angle (1/s)
    rate_p, rate_i  angular acceleration per rate error (1/s) and its integral (1/s^2)
    rate_i_limit    bound on the rate integrator's output (rad/s^2)
    dist_tau        the disturbance observer's time constant (s), where the state has one
    dist_limit      bound on the observer's estimate per world axis (m/s^2)
    """

    vel_p: tuple = (2.5, 2.5, 2.5)
    vel_i: tuple = (1.0, 1.0, 1.0)
    vel_i_limit: float = 2.0
    vel_i_band: float = 0.1
    att_p: tuple = (6.0, 6.0, 4.0)
    rate_p: tuple = (24.0, 24.0, 15.0)
    rate_i: tuple = (0.0, 0.0, 0.0)
    rate_i_limit: float = 5.0
    dist_tau: float = 0.3
    dist_limit: float = 5.0


@struct.dataclass
class Limits:
    """Command and actuator limits.

    v_max           per-axis clip of the velocity command (m/s; paper 6.1: 2 m/s)
    tilt_max        maximum desired tilt of body z from vertical (rad; 35 deg)
    thrust_min/max  collective thrust range, as fractions of 4 F_max
    max_rate        body-rate setpoint limits (rad/s), per body axis
    """

    v_max: float = 2.0
    tilt_max: float = math.radians(35.0)
    thrust_min: float = 0.1
    thrust_max: float = 0.9
    max_rate: tuple = (4.0, 4.0, 2.0)


@struct.dataclass
class Observer:
    """The disturbance observer's state (world frame): the velocity at the last step (m/s),
    the acceleration the model predicted for the step since (m/s^2), and the estimate d of
    the acceleration the model misses (m/s^2)."""

    vel_prev: jnp.ndarray
    accel_model: jnp.ndarray
    dist: jnp.ndarray


@struct.dataclass
class PIDState:
    """Integrator states, in output units: vel_int (m/s^2, world), rate_int (rad/s^2, body);
    `observer`: the disturbance observer's `Observer`, or None (no observer: the cascade
    runs without it, not a single operation differs)."""

    vel_int: jnp.ndarray
    rate_int: jnp.ndarray
    observer: Observer | None = None

    @staticmethod
    def zeros(batch_shape=(), observer: bool = False, vel=None):
        """Integrators at zero; with `observer`, one at rest in hover (no prediction, no
        estimate) whose last velocity is `vel` (default zero)."""
        z = jnp.zeros((*batch_shape, 3), jnp.float32)
        obs = None
        if observer:
            v = z if vel is None else jnp.broadcast_to(jnp.asarray(vel, jnp.float32), z.shape)
            obs = Observer(vel_prev=v, accel_model=z, dist=z)
        return PIDState(vel_int=z, rate_int=z, observer=obs)


@struct.dataclass
class ControlInfo:
    """Per-step diagnostics: desired tilt (rad), collective thrust (N), clipped command."""

    tilt_des: jnp.ndarray
    thrust: jnp.ndarray
    command: jnp.ndarray


def clip_command(command, v_max):
    """Per-axis clip of the velocity command to [-v_max, v_max] (see module docstring)."""
    return jnp.clip(command, -v_max, v_max)


def _vec(t):
    return jnp.asarray(t, jnp.float32) if not isinstance(t, tuple) else jnp.stack(
        [jnp.asarray(x, jnp.float32) for x in t])


def attitude_from_z(b3):
    """Unit quaternion (w first) whose body z is b3 (unit, b3_z > 0) and whose nose (body +y)
    has no world-x component: the heading stays +y (`geometry.body_euler` yaw exactly 0).

    R = R_x(theta) R_y(phi): the nose R e2 = (0, cos theta, sin theta) and
    R e3 = (sin phi, -sin theta cos phi, cos theta cos phi); the half-angle cosines and sines
    come from b3 directly (no trig).
    """
    bx, by, bz = b3[..., 0], b3[..., 1], b3[..., 2]
    rho = jnp.sqrt(by * by + bz * bz)  # cos phi
    c_t = bz / rho  # cos theta
    ch_t = jnp.sqrt(0.5 * (1.0 + c_t))
    sh_t = (-by / rho) / (2.0 * ch_t)
    ch_p = jnp.sqrt(0.5 * (1.0 + rho))
    sh_p = bx / (2.0 * ch_p)
    # q_x(theta) * q_y(phi)
    return jnp.stack([ch_t * ch_p, sh_t * ch_p, ch_t * sh_p, sh_t * sh_p], axis=-1)


def mix_prioritized(thrust, torque, airframe: Q.Airframe, rotor: Q.Rotor):
    """X-mixer with saturation priorities: roll/pitch torque, then collective, then yaw.

    Roll/pitch differences are scaled down only if their spread alone exceeds [0, 1]; the
    collective is shifted (all four rotors together) to fit them; the yaw part (whose
    authority is ~75x smaller: tau_max / F_max = 1.3 cm of lever arm) gets whatever headroom
    is left. Without this, a large yaw demand saturates the rotors and starves roll/pitch.
    Returns u in [0, 1]^4.
    """
    zero = jnp.zeros_like(thrust)
    rp = Q.mix(zero, torque.at[..., 2].set(0.0), airframe, rotor)
    yaw = Q.mix(zero, torque * jnp.asarray([0.0, 0.0, 1.0], torque.dtype), airframe, rotor)
    spread = jnp.max(rp, axis=-1, keepdims=True) - jnp.min(rp, axis=-1, keepdims=True)
    rp = rp * jnp.minimum(1.0, 1.0 / jnp.maximum(spread, 1e-12))
    u = (thrust / (4.0 * rotor.max_thrust()))[..., None] + rp
    u = u - jnp.maximum(jnp.max(u, axis=-1, keepdims=True) - 1.0, 0.0)
    u = u + jnp.maximum(-jnp.min(u, axis=-1, keepdims=True), 0.0)
    # largest c in [0, 1] with u + c * yaw inside [0, 1] for every rotor
    room = jnp.where(yaw > 0.0, (1.0 - u) / jnp.maximum(yaw, 1e-12),
                     jnp.where(yaw < 0.0, u / jnp.maximum(-yaw, 1e-12), 1.0))
    c = jnp.clip(jnp.min(room, axis=-1, keepdims=True), 0.0, 1.0)
    return jnp.clip(u + c * yaw, 0.0, 1.0)


def pid(gains: Gains, limits: Limits, airframe: Q.Airframe, rotor: Q.Rotor, state: PIDState,
        command, vel, quat, rates, dt):
    """One step of the cascade. Returns (u in [0, 1]^4, new PIDState, ControlInfo).

    command: velocity command (world, m/s), clipped per axis to v_max; vel: world linear
    velocity; quat: attitude (w first); rates: body-frame angular velocity (MuJoCo's free
    joint qvel[3:6]); dt: the control period (the physics step).
    """
    m = airframe.mass
    g = airframe.gravity
    fmax = rotor.max_thrust()
    t_lo = limits.thrust_min * 4.0 * fmax
    t_hi = limits.thrust_max * 4.0 * fmax

    # --- velocity loop (world frame)
    vc = clip_command(command, limits.v_max)
    e_v = vc - vel
    v_body = G.quat_rotate_inv(quat, vel)
    drag_ff = -G.quat_rotate(quat, -_vec(airframe.linear_drag) * v_body)  # cancels the drag
    f = m * (_vec(gains.vel_p) * e_v + state.vel_int) + drag_ff
    ez = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)
    f = f + ez * (m * g)
    obs = state.observer
    if obs is not None:
        miss = (vel - obs.vel_prev) / dt - obs.accel_model
        keep = gains.dist_tau / (gains.dist_tau + dt)  # the first-order filter's pole
        dist = jnp.clip(keep * obs.dist + (1.0 - keep) * miss, -gains.dist_limit, gains.dist_limit)
        f = f - m * dist

    # --- tilt limit: clip f_z to the collective's range, then the horizontal part in norm
    fz = jnp.clip(f[..., 2], t_lo, t_hi)
    fh = f[..., :2]
    fh_norm = jnp.sqrt(jnp.sum(fh * fh, axis=-1))
    fh_max = fz * jnp.tan(limits.tilt_max)
    tilt_limited = fh_norm > fh_max
    scale = jnp.where(tilt_limited, fh_max / jnp.maximum(fh_norm, 1e-12), 1.0)
    f_des = jnp.concatenate([fh * scale[..., None], fz[..., None]], axis=-1)
    f_norm = jnp.sqrt(jnp.sum(f_des * f_des, axis=-1, keepdims=True))
    b3_des = f_des / f_norm

    # --- collective thrust: the desired vertical force on the current body z
    thrust_raw = f_des[..., 2] / jnp.maximum(G.cos_tilt(quat), 0.5)
    thrust = jnp.clip(thrust_raw, t_lo, t_hi)

    # velocity integrator with conditional integration (anti-windup) and a clamp
    z_sat = (f[..., 2] != fz) | (thrust_raw != thrust)
    frozen = jnp.stack([tilt_limited, tilt_limited, z_sat], axis=-1) | (jnp.abs(e_v) >= gains.vel_i_band)
    vel_int = state.vel_int + jnp.where(frozen, 0.0, _vec(gains.vel_i) * e_v * dt)
    vel_int = jnp.clip(vel_int, -gains.vel_i_limit, gains.vel_i_limit)

    # --- attitude loop: quaternion error in the body frame -> rate setpoints
    q_des = attitude_from_z(b3_des)
    q_err = G.quat_mul(G.quat_conj(quat), q_des)
    sign = jnp.where(q_err[..., :1] < 0.0, -1.0, 1.0)
    e_att = 2.0 * sign * q_err[..., 1:]
    max_rate = _vec(limits.max_rate)
    w_sp = jnp.clip(_vec(gains.att_p) * e_att, -max_rate, max_rate)

    # --- rate loop -> torques (J alpha + w x J w)
    e_w = w_sp - rates
    rate_int = jnp.clip(state.rate_int + _vec(gains.rate_i) * e_w * dt, -gains.rate_i_limit, gains.rate_i_limit)
    alpha = _vec(gains.rate_p) * e_w + rate_int
    inertia = _vec(airframe.inertia())
    torque = inertia * alpha + jnp.cross(rates, inertia * rates)

    u = mix_prioritized(thrust, torque, airframe, rotor)

    if obs is not None:
        # What the model expects the commanded force to do over the next step: the collective
        # the motors are sent after the mixer's priorities and clipping, not the one asked
        # for, so that a saturated mixer is not read as a disturbance.
        collective = jnp.sum(u, axis=-1) * fmax
        b3 = G.quat_rotate(quat, jnp.broadcast_to(ez, vel.shape))
        accel_model = (collective[..., None] * b3 - drag_ff) / m - ez * g
        obs = Observer(vel_prev=vel, accel_model=accel_model, dist=dist)

    tilt_des = jnp.arccos(jnp.clip(b3_des[..., 2], -1.0, 1.0))
    new = PIDState(vel_int=vel_int, rate_int=rate_int, observer=obs)
    return u, new, ControlInfo(tilt_des=tilt_des, thrust=thrust, command=vc)
