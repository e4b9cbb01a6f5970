"""One decision step of flight: K physics substeps of PID -> motors -> wrench -> mjx.step.

    params = flight_params(world)                       # FlightParams (a pytree)
    state = init_drone_state(world, layout, pos)        # DroneState (a pytree)
    state = fly(world, layout, state, command, params)  # one decision (decision_dt)
    position(state), velocity(state), quaternion(state), body_rates(state)

`fly` is pure and jittable; vmap it over drones (state, command) and, if the layouts differ,
over layouts. `world` is static (close over it, or `jax.jit(..., static_argnums=0)`: a World
hashes by identity). K = decision_dt / sim_dt substeps (static, `substeps`), 20 by default.

Per substep (all elementwise, nothing else): read p, q, v (world) and w (body) from
qpos/qvel; `control.pid` -> u; the exact motor lag (`quadrotor.motor_step`) gives the mean
rotor thrusts over the step; `quadrotor.wrench` + `quadrotor.drag` give the body-frame
wrench, which goes into `xfrc_applied` rotated by the orientation predicted at the middle
of the step (MJX holds `xfrc_applied` fixed in the world frame through a step, so rotating
by the orientation at its start would make a body-fixed thrust lag the body's rotation by
half a step: a first-order error); then `mjx.step`.

Physics model. `world.model_for(layout)` of `world.physics_model` (contacts off: collisions
are the environment's, from signed distances), with the drone's mass and inertia, gravity,
timestep and integrator taken from `params`, so airframe parameters are dynamic leaves and
`params.sim_dt` rules even if the World was compiled with another timestep.

Integrator: RK4 by default (`FlightParams.integrator`, overriding whatever the World was
compiled with). Measured against an independent float64 RK4 integration of paper eqs. 5-8
with the same motor lag and drag (tests/test_flight.py: fixed motor commands, 5 random sets,
1 s at sim_dt = 0.01, the drones climbing/sinking up to ~0.7 m and tilting up to ~40 deg):
    MJX RK4, wrench rotated at mid-step (this module)   7e-5 m    5e-6 (quaternion)
    MJX RK4, wrench rotated at the step's start           9e-3 m    3e-5
    MJX Euler (semi-implicit), mid-step wrench            1.9e-2 m  3.3e-3
Euler is first order in dt (a T dt / 2 of position for an acceleration a: 5 mm per m/s^2
after 1 s), 20x the 1e-3 m bound. RK4 costs four forward passes per physics step instead of
one (on CPU, bare mjx.step was 5-6x slower with RK4 than with Euler for this one-body model);
`integrator="Euler"` is there when speed matters more than trajectory accuracy.

After the K substeps `fly` runs `mjx.kinematics`, so `data.xpos`, `xmat`, `geom_xpos` match
the returned qpos (after a bare mjx.step they describe the state before the step).
Accessors read qpos/qvel and assume the drone's free joint is the model's first joint
(true for `scene.compile`).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct
from jaxuav.sim._mjx import mjx

from jaxuav.sim import control as C
from jaxuav.sim import geometry as G
from jaxuav.sim import quadrotor as Q

INTEGRATORS = {"Euler": mjx.IntegratorType.EULER, "RK4": mjx.IntegratorType.RK4,
               "implicitfast": mjx.IntegratorType.IMPLICITFAST}


@struct.dataclass
class FlightParams:
    """Everything `fly` needs besides the world: a pytree whose leaves are dynamic.

    airframe, rotor        `quadrotor.Airframe`, `quadrotor.Rotor` (AirSim defaults)
    gains, limits          `control.Gains`, `control.Limits` (v_max, tilt_max, ...)
    sim_dt, decision_dt    static: physics step and decision period (s); K = their ratio
    integrator             static: MuJoCo integrator, "RK4" (default) or "Euler"
    observer               static: whether the PID runs its disturbance observer
                           (`control.Observer`, time constant `gains.dist_tau`)
    """

    airframe: Q.Airframe = struct.field(default_factory=Q.Airframe)
    rotor: Q.Rotor = struct.field(default_factory=Q.Rotor)
    gains: C.Gains = struct.field(default_factory=C.Gains)
    limits: C.Limits = struct.field(default_factory=C.Limits)
    sim_dt: float = struct.field(pytree_node=False, default=0.01)
    decision_dt: float = struct.field(pytree_node=False, default=0.2)
    integrator: str = struct.field(pytree_node=False, default="RK4")
    observer: bool = struct.field(pytree_node=False, default=False)

    @property
    def v_max(self):
        return self.limits.v_max

    @property
    def tilt_max(self):
        return self.limits.tilt_max

    @property
    def substeps(self) -> int:
        return substeps(self.sim_dt, self.decision_dt)


def flight_params(world=None, **overrides) -> FlightParams:
    """Default FlightParams, with the world's airframe and timestep when `world` is given.

    Keyword overrides replace top-level fields (airframe=..., gains=..., sim_dt=...).
    """
    kw = {}
    if world is not None:
        kw = dict(airframe=world.airframe, sim_dt=float(world.mj_model.opt.timestep))
    kw.update(overrides)
    p = FlightParams(**kw)
    substeps(p.sim_dt, p.decision_dt)  # validate
    if p.integrator not in INTEGRATORS:
        raise ValueError(f"integrator {p.integrator!r}: expected one of {', '.join(INTEGRATORS)}")
    return p


def with_observer(params: FlightParams, tau: float) -> FlightParams:
    """`params` with the PID's disturbance observer at time constant `tau` (s), or without
    one for tau = 0 (the cascade as it was before the observer, operation for operation)."""
    if not (math.isfinite(tau) and tau >= 0):
        raise ValueError(f"observer time constant {tau}: expected a finite time >= 0 s (0: none)")
    if tau == 0:
        return params.replace(observer=False)
    return params.replace(observer=True, gains=params.gains.replace(dist_tau=float(tau)))


def substeps(sim_dt: float, decision_dt: float) -> int:
    """K = decision_dt / sim_dt physics steps per decision; must be a positive integer."""
    if sim_dt <= 0 or decision_dt <= 0:
        raise ValueError(f"sim_dt {sim_dt} and decision_dt {decision_dt} must be > 0")
    k = round(decision_dt / sim_dt)
    if k < 1 or abs(k * sim_dt - decision_dt) > 1e-9 * max(1.0, decision_dt):
        raise ValueError(f"decision_dt {decision_dt} is not a whole multiple of sim_dt {sim_dt}")
    return int(k)


@struct.dataclass
class Plant:
    """The drone as flown where it differs from the model its PID is tuned for
    (`FlightParams`), and the wind: what `sim.randomize` draws per episode. The controller
    reads `FlightParams`, the physics this.

    airframe, rotor   the drone as built (mass, drag; C_T, C_P, motor time constant)
    inertia           [3] its diagonal inertia (Ixx, Iyy, Izz)
    wind              [K, 3] (or [3], held) world-frame force of the wind at each substep of
                      the decision, N; None: still air
    """

    airframe: Q.Airframe
    rotor: Q.Rotor
    inertia: jax.Array
    wind: jax.Array


@struct.dataclass
class DroneState:
    """The flying drone: MJX data, motor states, last motor command, PID integrators.

    data    mjx.Data of the physics model (qpos[0:3] position, qpos[3:7] quaternion w first,
            qvel[0:3] world linear velocity, qvel[3:6] body-frame angular velocity)
    motor   [4] each rotor's lagged thrust as a fraction of F_max (the motor-lag state)
    u       [4] the last motor command in [0, 1]
    pid     control.PIDState
    """

    data: Any
    motor: jax.Array
    u: jax.Array
    pid: C.PIDState


@struct.dataclass
class Substeps:
    """Per-physics-substep record of one decision (leading axis K): pos, vel (world), quat,
    rates (body) after each substep; u (the command during it), motor (lag state after it),
    tilt_des (the PID's desired tilt, rad; NaN under `fly_motors`)."""

    pos: jax.Array
    vel: jax.Array
    quat: jax.Array
    rates: jax.Array
    u: jax.Array
    motor: jax.Array
    tilt_des: jax.Array


# ----------------------------------------------------------------------------- accessors


def position(state: DroneState):
    return state.data.qpos[..., 0:3]


def quaternion(state: DroneState):
    return state.data.qpos[..., 3:7]


def velocity(state: DroneState):
    """World-frame linear velocity."""
    return state.data.qvel[..., 0:3]


def body_rates(state: DroneState):
    """Body-frame angular velocity (rad/s): MuJoCo's free-joint qvel[3:6]."""
    return state.data.qvel[..., 3:6]


def angular_velocity(state: DroneState):
    """World-frame angular velocity."""
    return G.quat_rotate(quaternion(state), body_rates(state))


def euler(state: DroneState):
    """Roll, pitch, yaw (rad), `geometry.quat_to_euler` (paper eq. 4)."""
    return G.quat_to_euler(quaternion(state))


def tilt(state: DroneState):
    """Angle between body z and world z (rad)."""
    return tilt_of(quaternion(state))


def tilt_of(quat):
    return jnp.arccos(jnp.clip(G.cos_tilt(quat), -1.0, 1.0))


def state_vector(state: DroneState):
    """[p (3), v (3), q (4, w first)], the paper's S1 (4.1.1), float32."""
    return jnp.concatenate([position(state), velocity(state), quaternion(state)], axis=-1)


# ----------------------------------------------------------------------------- model


def physics_model(world, layout, params: FlightParams, plant: Plant | None = None):
    """`world.model_for(layout)` with mass, inertia, gravity, timestep, integrator from params
    (mass and inertia from `plant` when given)."""
    m = world.model_for(layout)
    af = params.airframe
    b = world.drone_body
    if plant is None:
        inertia = jnp.stack([jnp.asarray(x, jnp.float32) for x in af.inertia()])
        mass = jnp.asarray(af.mass, jnp.float32)
    else:
        inertia, mass = jnp.asarray(plant.inertia, jnp.float32), jnp.asarray(plant.airframe.mass, jnp.float32)
    opt = m.opt.replace(
        timestep=jnp.asarray(params.sim_dt, m.opt.timestep.dtype),
        gravity=jnp.stack([jnp.float32(0.0), jnp.float32(0.0), -jnp.asarray(af.gravity, jnp.float32)]),
        integrator=INTEGRATORS[params.integrator],
    )
    return m.replace(
        opt=opt,
        body_mass=m.body_mass.at[b].set(mass),
        body_inertia=m.body_inertia.at[b].set(inertia),
        body_subtreemass=m.body_subtreemass.at[b].set(mass).at[0].set(mass),
    )


def init_drone_state(world, layout, pos, quat=None, vel=None, rates=None, params: FlightParams | None = None):
    """A drone at `pos` (world), level (identity quaternion = nose along +y) unless `quat`,
    at rest unless `vel`/`rates`, motors spinning at the hover command, integrators zero.

    Pure and jittable; vmap over pos (and layout) for many drones.
    """
    params = flight_params(world) if params is None else params
    m = physics_model(world, layout, params)
    d = mjx.make_data(m)
    pos = jnp.asarray(pos, jnp.float32)
    quat = jnp.asarray([1.0, 0.0, 0.0, 0.0], jnp.float32) if quat is None else jnp.asarray(quat, jnp.float32)
    vel = jnp.zeros(3, jnp.float32) if vel is None else jnp.asarray(vel, jnp.float32)
    rates = jnp.zeros(3, jnp.float32) if rates is None else jnp.asarray(rates, jnp.float32)
    qpos = d.qpos.at[0:3].set(pos).at[3:7].set(quat / jnp.linalg.norm(quat))
    qvel = d.qvel.at[0:3].set(vel).at[3:6].set(rates)
    d = mjx.kinematics(m, d.replace(qpos=qpos, qvel=qvel))
    hover = jnp.full((4,), Q.hover_command(params.airframe, params.rotor), jnp.float32)
    return DroneState(data=d, motor=hover, u=hover, pid=C.PIDState.zeros(observer=params.observer, vel=vel))


# ----------------------------------------------------------------------------- stepping


def _substep(m, body, params: FlightParams, d, motor, u, plant: Plant | None = None, wind=None):
    """Motor lag, wrench at mid-step orientation, one mjx.step. Returns (data, motor).

    With a `plant`, its airframe and rotor fly instead of `params`' and the world-frame
    `wind` force [3] joins the wrench; without, not a single operation differs."""
    af, rotor, dt = (params.airframe, params.rotor, params.sim_dt) if plant is None else (
        plant.airframe, plant.rotor, params.sim_dt)
    q = d.qpos[3:7]
    v = d.qvel[0:3]
    w = d.qvel[3:6]
    motor_next, motor_mean = Q.motor_step(motor, u, dt, rotor.time_constant)
    force, torque = Q.wrench(motor_mean, af, rotor)
    inertia = jnp.stack([jnp.asarray(x, jnp.float32) for x in af.inertia()]) if plant is None else plant.inertia
    alpha = (torque - jnp.cross(w, inertia * w)) / inertia
    # orientation, angular and linear velocity predicted at the middle of the step
    q_mid = Q.quat_integrate(q, w + alpha * (0.25 * dt), 0.5 * dt)
    w_mid = w + alpha * (0.5 * dt)
    grav = jnp.stack([jnp.float32(0.0), jnp.float32(0.0), -jnp.asarray(af.gravity, jnp.float32)])
    if wind is None:
        v_mid = v + (0.5 * dt) * (G.quat_rotate(q_mid, force) / af.mass + grav)
    else:
        v_mid = v + (0.5 * dt) * ((G.quat_rotate(q_mid, force) + wind) / af.mass + grav)
    f_drag, t_drag = Q.drag(G.quat_rotate_inv(q_mid, v_mid), w_mid, af)
    if wind is not None:
        # The wrench goes in in the body frame, rotated back by the same q_mid.
        f_drag = f_drag + G.quat_rotate_inv(q_mid, wind)
    d = Q.apply_wrench(d, body, force + f_drag, torque + t_drag, q_mid)
    return mjx.step(m, d), motor_next


def _run(world, layout, state: DroneState, params: FlightParams, controller: Callable, record: bool,
         plant: Plant | None = None):
    if (state.pid.observer is not None) != params.observer:
        # The state decides whether the PID runs the observer: one made under other params
        # would fly without it, or with it, silently.
        raise ValueError(f"the drone state {'has' if state.pid.observer is not None else 'has no'} disturbance "
                         f"observer but its FlightParams.observer is {params.observer}: make the state with "
                         "init_drone_state under the params that fly it")
    k = substeps(params.sim_dt, params.decision_dt)
    m = physics_model(world, layout, params, plant)
    body = world.drone_body
    winds = None if plant is None or plant.wind is None else jnp.broadcast_to(
        jnp.asarray(plant.wind, jnp.float32), (k, 3))

    def body_fn(carry, wind):
        d, motor, pid_state = carry
        u, pid_state, tilt_des = controller(d, pid_state)
        d, motor = _substep(m, body, params, d, motor, u, plant, wind)
        out = None
        if record:
            out = Substeps(pos=d.qpos[0:3], vel=d.qvel[0:3], quat=d.qpos[3:7], rates=d.qvel[3:6],
                           u=u, motor=motor, tilt_des=tilt_des)
        return (d, motor, pid_state), (u, out)

    (d, motor, pid_state), (us, trace) = jax.lax.scan(
        body_fn, (state.data, state.motor, state.pid), winds, length=k)
    d = mjx.kinematics(m, d)
    new = DroneState(data=d, motor=motor, u=us[-1], pid=pid_state)
    return (new, trace) if record else new


def _pid_controller(params: FlightParams, command):
    def controller(d, pid_state):
        u, pid_state, info = C.pid(params.gains, params.limits, params.airframe, params.rotor, pid_state,
                                   command, d.qvel[0:3], d.qpos[3:7], d.qvel[3:6], params.sim_dt)
        return u, pid_state, info.tilt_des
    return controller


def fly(world, layout, state: DroneState, command, params: FlightParams, plant: Plant | None = None) -> DroneState:
    """Advance one drone by one decision step (K = decision_dt / sim_dt physics substeps)
    under the velocity command `command` (world frame, m/s; clipped per axis to v_max).
    The PID flies by `params`; the physics by `plant` where given (a randomised drone in
    wind, `sim.randomize`), else by `params` too.

    Pure: jit it, vmap it over drones (state, command) and layouts."""
    command = jnp.asarray(command, jnp.float32)
    return _run(world, layout, state, params, _pid_controller(params, command), record=False, plant=plant)


def fly_substeps(world, layout, state: DroneState, command, params: FlightParams, plant: Plant | None = None):
    """`fly`, also returning the per-substep `Substeps` record (for tests and plots)."""
    command = jnp.asarray(command, jnp.float32)
    return _run(world, layout, state, params, _pid_controller(params, command), record=True, plant=plant)


def at_substep(world, layout, state: DroneState, trace: Substeps, k, params: FlightParams) -> DroneState:
    """The drone as it was after substep `k` of the decision that `trace` records: qpos, qvel,
    motor and u from the trace, kinematics recomputed so that `xpos`/`geom_xpos` match. The PID
    integrators and the other Data fields (`time`, `qacc`, applied forces) stay the decision's
    end (the record has no per-substep copy); the env uses this only for a terminal state,
    whose controller never runs again and whose accessors read qpos/qvel."""
    d = state.data
    qpos = d.qpos.at[0:3].set(trace.pos[k]).at[3:7].set(trace.quat[k])
    qvel = d.qvel.at[0:3].set(trace.vel[k]).at[3:6].set(trace.rates[k])
    d = mjx.kinematics(physics_model(world, layout, params), d.replace(qpos=qpos, qvel=qvel))
    return state.replace(data=d, motor=trace.motor[k], u=trace.u[k])


def fly_motors(world, layout, state: DroneState, u, params: FlightParams, record: bool = False,
               plant: Plant | None = None):
    """One decision step with the PID bypassed: constant motor commands u in [0, 1]^4.

    The integrators are left untouched. With `record`, also returns `Substeps`; with a
    `plant`, that drone flies (see `fly`)."""
    u = jnp.clip(jnp.asarray(u, jnp.float32), 0.0, 1.0)
    nan = jnp.float32(jnp.nan)

    def controller(d, pid_state):
        return u, pid_state, nan

    return _run(world, layout, state, params, controller, record=record, plant=plant)
